//! Enrollment from the app: the person looks at the camera and holds still while the first
//! frames are analysed (`model::enroll::video`, what `facecall enroll --video` runs); the model
//! is kept as `person.fcm` in the platform's data directory and reused by later sessions.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{Context, Result};
use crossbeam_channel as cb;

use super::{Compute, Event, Events, Latest, Source};
use crate::analysis::overlay::{Marks, Seen};
use crate::capture::FrameSource;
use crate::model::FaceModel;

/// Frames the enrollment looks at (about three seconds of a webcam).
pub const ENROLL_FRAMES: usize = 40;

/// Where the person's model is kept: `person.fcm` in the platform's data directory (None
/// where the platform has no home directory).
pub fn model_path() -> Option<PathBuf> {
    directories::ProjectDirs::from("org", "facecall", "facecall")
        .map(|d| d.data_dir().join("person.fcm"))
}

/// The kept model: Ok(None) when there is none yet, Err (saying what is wrong) when the
/// file is there but unusable.
pub fn load_person(path: &Path) -> Result<Option<FaceModel>> {
    if !path.exists() {
        return Ok(None);
    }
    FaceModel::load(path).map(Some)
}

/// Writes the model next to `path` and renames it over, so a crash never leaves half a file.
pub fn save_person(model: &FaceModel, path: &Path) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let tmp = path.with_extension("fcm.tmp");
    model.save(&tmp)?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

/// A running enrollment.
pub struct Enrollment {
    pub seen: Latest<Seen>,
    pub events: cb::Receiver<Event>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Enrollment {
    pub fn start(source: Source, compute: Compute, out: PathBuf) -> Result<Self> {
        let (events, rx) = Events::channel();
        let seen = Latest::default();
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (seen, stop) = (seen.clone(), stop.clone());
            super::spawn("enroll", events, move |ev| {
                run(&source, &compute, &out, &seen, &stop, ev)
            })?
        };
        Ok(Self {
            seen,
            events: rx,
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for Enrollment {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Stops the enrollment's reading early when the person cancels.
struct Cancellable<'a> {
    inner: Box<dyn FrameSource>,
    stop: &'a AtomicBool,
}

impl FrameSource for Cancellable<'_> {
    fn info(&self) -> &crate::capture::SourceInfo {
        self.inner.info()
    }
    fn next_frame(
        &mut self,
    ) -> Result<Option<crate::capture::Frame>, crate::capture::CaptureError> {
        if self.stop.load(Ordering::Relaxed) {
            return Ok(None);
        }
        self.inner.next_frame()
    }
    fn is_live(&self) -> bool {
        self.inner.is_live()
    }
}

fn run(
    source: &Source,
    compute: &Compute,
    out: &Path,
    seen: &Latest<Seen>,
    stop: &AtomicBool,
    ev: &Events,
) -> Result<()> {
    let k = compute.kernels()?;
    let (src, _) = source.open()?;
    let mut src = Cancellable { inner: src, stop };
    ev.send(Event::Note(
        "look at the camera and hold still: a few seconds".into(),
    ));
    let mut n = 0usize;
    let e = crate::model::enroll::video::enroll_video_watched(
        k.as_ref(),
        &mut src,
        ENROLL_FRAMES,
        &mut |f, a| {
            n += 1;
            if let Some(img) = image::RgbaImage::from_raw(f.width, f.height, f.rgba.clone()) {
                seen.put(Seen {
                    index: f.pts,
                    image: Arc::new(img),
                    marks: Marks::of(a),
                    mesh: None,
                });
            }
            if n.is_multiple_of(5) {
                ev.send(Event::Note(format!(
                    "hold still: frame {n} of {ENROLL_FRAMES}"
                )));
            }
        },
    );
    if stop.load(Ordering::Relaxed) {
        ev.send(Event::Ended("enrollment cancelled".into()));
        return Ok(());
    }
    let e = e?;
    save_person(&e.model, out)?;
    ev.send(Event::Enrolled(out.to_path_buf()));
    Ok(())
}
