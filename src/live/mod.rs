//! The app's sessions: the loopback preview, a call, an enrollment. Each runs on threads of
//! its own and hands the UI the newest pictures through [`Latest`] slots and what happened
//! through a bounded channel of [`Event`]s, so the UI thread never waits on capture,
//! analysis, coding or the network. Nothing here draws: `ui` reads what these produce.

pub mod call;
pub mod enroll;
pub mod preview;
pub mod room;
pub mod voice_preview;

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use crossbeam_channel as cb;

use crate::capture::{CameraSource, FrameSource, Replay, SourceInfo};

/// A one-picture hand-over: the producer overwrites, the reader takes the newest (a slow
/// reader skips pictures instead of queueing them).
pub struct Latest<T> {
    slot: Arc<Mutex<Option<T>>>,
}

impl<T> Clone for Latest<T> {
    fn clone(&self) -> Self {
        Self {
            slot: self.slot.clone(),
        }
    }
}

impl<T> Default for Latest<T> {
    fn default() -> Self {
        Self {
            slot: Arc::new(Mutex::new(None)),
        }
    }
}

impl<T> Latest<T> {
    pub fn put(&self, v: T) {
        if let Ok(mut s) = self.slot.lock() {
            *s = Some(v);
        }
    }

    pub fn take(&self) -> Option<T> {
        self.slot.lock().ok().and_then(|mut s| s.take())
    }
}

/// Where this side's pictures come from.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Source {
    /// The sample clip in `assets/`, looped.
    Sample,
    /// Camera `index` of [`crate::capture::list_cameras`].
    Camera(u32),
    /// A clip (.y4m, frames), looped.
    File(PathBuf),
}

impl Source {
    pub fn describe(&self) -> String {
        match self {
            Source::Sample => "the sample clip".into(),
            Source::Camera(i) => format!("camera {i}"),
            Source::File(p) => p.display().to_string(),
        }
    }

    /// The speech that goes with a clip (its `NAME.wav`; the sample clip has one): what a
    /// session sends as the voice in place of a microphone, as it sends the clip in place of
    /// a camera.
    pub fn speech_track(&self) -> Option<PathBuf> {
        match self {
            Source::Sample => crate::capture::sample_clip()
                .ok()
                .and_then(|c| crate::audio::wav::speech_track_for(&c)),
            Source::File(p) => crate::audio::wav::speech_track_for(p),
            Source::Camera(_) => None,
        }
    }

    /// The source opened, and the frame size and rate the coder codes at.
    pub fn open(&self) -> Result<(Box<dyn FrameSource>, SourceInfo)> {
        let replay = |p: &std::path::Path| -> Result<(Box<dyn FrameSource>, SourceInfo)> {
            let r = Replay::open(&p.to_string_lossy(), true, 1.0)
                .with_context(|| p.display().to_string())?;
            let info = r.clip_info().clone();
            Ok((Box::new(r), info))
        };
        match self {
            Source::Sample => replay(&crate::capture::sample_clip()?),
            Source::File(p) => replay(p),
            Source::Camera(i) => {
                let c = CameraSource::open(Some(*i))?;
                let info = c.info().clone();
                Ok((Box::new(c), info))
            }
        }
    }
}

/// What a sending side is made of, in a preview or a call.
#[derive(Clone, Debug)]
pub struct SideConfig {
    pub source: Source,
    pub kbps: f32,
    /// Face frames the coder learns from before the first coded frame.
    pub train_frames: usize,
    pub model: crate::model::FaceModel,
    pub compute: Compute,
}

/// A point of the live plots.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Sample {
    /// Seconds since the session started.
    pub t: f64,
    pub kbps_sent: f64,
    pub kbps_received: f64,
    /// Frames a second through this side's pipeline, and shown from the other side.
    pub fps_sent: f64,
    pub fps_received: f64,
    pub analysis_ms: f64,
    pub encode_ms: f64,
    pub decode_ms: f64,
    pub rtt_ms: f64,
    pub loss: f64,
    pub concealed: u64,
    pub dropped: u64,
    /// Face-region PSNR (dB) and SSIM of the decoded frame against the camera's (preview).
    pub psnr: Option<f64>,
    pub ssim: Option<f64>,
    /// The voice: its rate (kbit/s), play-out delay (ms) and the share of its frames
    /// concealed (where there is a voice).
    pub kbps_voice: Option<f64>,
    pub voice_delay_ms: Option<f64>,
    pub voice_concealed: Option<f64>,
    /// In a call: what the rate control gives the picture and the voice (kbit/s).
    pub target_video_kbps: Option<f64>,
    pub target_voice_kbps: Option<f64>,
}

/// What a session tells the UI.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// A status line in words ("learning your face: 12 of 40 frames").
    Note(String),
    /// Something went wrong and the session goes on degraded ("camera disconnected:
    /// showing the sample clip").
    Warning(String),
    Sample(Sample),
    /// A listening call's address and pairing code (what to give the other person).
    Listening {
        addr: std::net::SocketAddr,
        code: String,
    },
    /// The session ended; the line says how.
    Ended(String),
    /// It failed; the line says why. The session is over.
    Failed(String),
    /// An enrollment wrote this model.
    Enrolled(PathBuf),
}

/// The sending half of a session's events: never blocks (a full queue drops the plot point,
/// never an end).
#[derive(Clone)]
pub struct Events(cb::Sender<Event>);

impl Events {
    pub fn channel() -> (Self, cb::Receiver<Event>) {
        let (tx, rx) = cb::bounded(256);
        (Self(tx), rx)
    }

    pub fn send(&self, e: Event) {
        match e {
            Event::Sample(_) => {
                let _ = self.0.try_send(e);
            }
            // An end must arrive: wait for room (the UI drains every frame).
            _ => {
                let _ = self.0.send_timeout(e, std::time::Duration::from_secs(5));
            }
        }
    }
}

/// Runs `f` on a named thread; a panic inside becomes a `Failed` event rather than a silent
/// stop.
pub(crate) fn spawn(
    name: &str,
    events: Events,
    f: impl FnOnce(&Events) -> Result<()> + Send + 'static,
) -> Result<std::thread::JoinHandle<()>> {
    Ok(std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&events)));
            match r {
                Ok(Ok(())) => {}
                Ok(Err(e)) => events.send(Event::Failed(format!("{e:#}"))),
                Err(_) => events.send(Event::Failed("the session's thread panicked".into())),
            }
        })?)
}

/// What a session computes on: the CPU references, or a device shared with the app's window
/// (DESIGN: in the GUI the compute work shares eframe's wgpu device).
#[derive(Clone, Debug)]
pub enum Compute {
    Cpu,
    Shared(Arc<crate::gpu::GpuContext>),
}

impl Compute {
    pub fn kernels(&self) -> Result<Box<dyn crate::gpu::Kernels>> {
        Ok(match self {
            Compute::Cpu => Box::new(crate::gpu::cpu::CpuKernels),
            Compute::Shared(ctx) => Box::new(crate::gpu::RoutedKernels::new(
                crate::gpu::GpuKernels::new(ctx.clone())?,
            )),
        })
    }

    pub fn renderer(&self) -> Option<Arc<crate::render::MeshRenderer>> {
        match self {
            Compute::Cpu => None,
            Compute::Shared(ctx) => crate::render::MeshRenderer::new(ctx.clone())
                .map(Arc::new)
                .ok(),
        }
    }
}
