//! Camera source through nokhwa (V4L2 on Linux, AVFoundation, Media Foundation).
//!
//! `nokhwa::Camera` is not `Send` (unless nokhwa's `camera-sync-impl` feature is on, which
//! merely asserts it), while every [`FrameSource`] must be. So the camera lives on a worker
//! thread of its own and [`CameraSource`] talks to it over channels: one request, one frame.
//! That also contains panics inside nokhwa or its backends (its `Drop` unwraps, v4l unwraps
//! on odd device names): they end the worker, and the source reports a disconnect.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::thread::JoinHandle;

use crossbeam_channel::{bounded, Receiver, Sender};
use nokhwa::pixel_format::RgbAFormat;
use nokhwa::utils::{
    ApiBackend, CameraFormat, CameraIndex, FrameFormat, RequestedFormat, RequestedFormatType,
};
use nokhwa::Camera;

use super::{CaptureError, Frame, FrameSource, SourceInfo};

/// A glitchy MJPEG frame is common on USB cameras; only this many undecodable frames in a
/// row count as the camera being gone.
const MAX_BAD_FRAMES: u32 = 10;

fn query() -> Result<Vec<(u32, String)>, String> {
    let found = catch_unwind(|| nokhwa::query(ApiBackend::Auto))
        .map_err(|_| "camera enumeration panicked".to_string())?
        .map_err(|e| e.to_string())?;
    Ok(found
        .into_iter()
        .filter_map(|c| match c.index() {
            CameraIndex::Index(i) => Some((*i, c.human_name())),
            CameraIndex::String(_) => None,
        })
        .collect())
}

/// The cameras the platform reports, as (index, human name); empty where there are none or
/// enumeration fails.
pub fn list_cameras() -> Vec<(u32, String)> {
    query().unwrap_or_default()
}

type Reply = Result<Frame, CaptureError>;

/// A live camera. Frames are decoded to RGBA by nokhwa; `pts` counts delivered frames.
pub struct CameraSource {
    info: SourceInfo,
    /// Dropping it tells the worker to close the camera and end.
    requests: Option<Sender<()>>,
    replies: Receiver<Reply>,
    worker: Option<JoinHandle<()>>,
    next_pts: u64,
}

impl CameraSource {
    /// Opens camera `index`, or the first one the platform lists. Asks for 640x480 first,
    /// then 1280x720 (YUYV or MJPEG), and otherwise takes the camera's fastest mode.
    pub fn open(index: Option<u32>) -> Result<Self, CaptureError> {
        let cams = query().map_err(|e| CaptureError::NoCamera(format!(" ({e})")))?;
        if cams.is_empty() {
            return Err(CaptureError::NoCamera(String::new()));
        }
        let (idx, name) = match index {
            None => cams[0].clone(),
            Some(i) => match cams.iter().find(|(j, _)| *j == i) {
                Some(c) => c.clone(),
                None => {
                    let list: Vec<String> =
                        cams.iter().map(|(j, n)| format!("{j} \"{n}\"")).collect();
                    return Err(CaptureError::NoCamera(format!(
                        " with index {i} (available: {})",
                        list.join(", ")
                    )));
                }
            },
        };
        let (init_tx, init_rx) = bounded::<Result<SourceInfo, CaptureError>>(1);
        let (req_tx, req_rx) = bounded::<()>(1);
        let (rep_tx, rep_rx) = bounded::<Reply>(1);
        let worker = std::thread::Builder::new()
            .name(format!("camera-{idx}"))
            .spawn(move || worker(idx, name, init_tx, req_rx, rep_tx))
            .map_err(|e| CaptureError::Camera(format!("cannot start camera thread: {e}")))?;
        let info = match init_rx.recv() {
            Ok(Ok(info)) => info,
            Ok(Err(e)) => {
                let _ = worker.join();
                return Err(e);
            }
            Err(_) => {
                let _ = worker.join();
                return Err(CaptureError::Camera(format!(
                    "camera {idx}: driver panicked while opening"
                )));
            }
        };
        Ok(CameraSource {
            info,
            requests: Some(req_tx),
            replies: rep_rx,
            worker: Some(worker),
            next_pts: 0,
        })
    }
}

fn open_camera(idx: u32) -> Result<Camera, String> {
    let modes = [
        (640, 480, FrameFormat::YUYV),
        (640, 480, FrameFormat::MJPEG),
        (1280, 720, FrameFormat::MJPEG),
        (1280, 720, FrameFormat::YUYV),
    ];
    // `Closest` only matches the exact resolution here (nokhwa looks up frame rates at the
    // requested size), which is what a preference list wants: each failure falls through.
    let mut requests: Vec<RequestedFormatType> = modes
        .iter()
        .map(|&(w, h, f)| RequestedFormatType::Closest(CameraFormat::new_from(w, h, f, 30)))
        .collect();
    requests.push(RequestedFormatType::AbsoluteHighestFrameRate);
    let mut last = String::new();
    for r in requests {
        match Camera::new(
            CameraIndex::Index(idx),
            RequestedFormat::new::<RgbAFormat>(r),
        ) {
            Ok(cam) => return Ok(cam),
            Err(e) => last = e.to_string(),
        }
    }
    Err(last)
}

fn worker(
    idx: u32,
    name: String,
    init: Sender<Result<SourceInfo, CaptureError>>,
    requests: Receiver<()>,
    replies: Sender<Reply>,
) {
    let mut cam = match open_camera(idx).and_then(|mut c| {
        c.open_stream().map_err(|e| e.to_string())?;
        Ok(c)
    }) {
        Ok(c) => c,
        Err(e) => {
            let _ = init.send(Err(CaptureError::Camera(format!(
                "cannot open camera {idx} (\"{name}\"): {e}"
            ))));
            return;
        }
    };
    let fmt = cam.camera_format();
    let fps = fmt.frame_rate().max(1);
    let info = SourceInfo {
        width: fmt.width(),
        height: fmt.height(),
        fps_num: fps,
        fps_den: 1,
        frames: None,
        description: format!(
            "camera {idx} \"{name}\": {}x{} {} @ {fps} fps",
            fmt.width(),
            fmt.height(),
            fmt.format()
        ),
    };
    if init.send(Ok(info)).is_err() {
        return;
    }
    for () in requests.iter() {
        let reply = grab(&mut cam);
        let failed = reply.is_err();
        if replies.send(reply).is_err() || failed {
            break;
        }
    }
    // A camera that failed mid-stream may refuse to stop; nokhwa's Drop unwraps that, and
    // this thread is the right place to absorb the panic.
    let _ = catch_unwind(AssertUnwindSafe(move || drop(cam)));
}

fn grab(cam: &mut Camera) -> Reply {
    let mut bad = 0;
    loop {
        let buf = cam
            .frame()
            .map_err(|e| CaptureError::Disconnected(e.to_string()))?;
        match buf.decode_image::<RgbAFormat>() {
            Ok(img) => {
                let (width, height) = img.dimensions();
                return Ok(Frame {
                    width,
                    height,
                    pts: 0,
                    rgba: img.into_raw(),
                });
            }
            Err(e) => {
                bad += 1;
                if bad >= MAX_BAD_FRAMES {
                    return Err(CaptureError::Disconnected(format!(
                        "{bad} undecodable frames in a row: {e}"
                    )));
                }
            }
        }
    }
}

impl FrameSource for CameraSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, CaptureError> {
        let gone = || CaptureError::Disconnected("camera thread has ended".to_string());
        let req = self.requests.as_ref().ok_or_else(gone)?;
        req.send(()).map_err(|_| gone())?;
        let mut frame = self.replies.recv().map_err(|_| gone())??;
        frame.pts = self.next_pts;
        self.next_pts += 1;
        Ok(Some(frame))
    }

    fn is_live(&self) -> bool {
        true
    }
}

impl Drop for CameraSource {
    fn drop(&mut self) {
        // The worker only blocks in `frame()` while a request is outstanding, and
        // `next_frame` always waits for its reply, so here it is idle in `recv` and the join
        // is prompt.
        self.requests = None;
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_camera_is_an_error_not_a_panic() {
        if std::path::Path::new("/dev/video0").exists() {
            eprintln!("skipped: /dev/video0 exists");
            return;
        }
        let e = CameraSource::open(None).err().map(|e| e.to_string());
        assert!(e.is_some_and(|e| e.contains("no camera")));
        assert!(list_cameras().is_empty());
    }
}
