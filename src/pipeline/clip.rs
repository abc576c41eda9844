//! A whole clip through the frame path, for `encode`, `bench-codec` and `encode --loopback`:
//! one pass of analysis (`Tracker`), then the coder over the same frames read again.

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use glam::Vec2;

use super::face::FaceTracker;
use super::sender::Tracker;
use crate::capture::FrameSource;
use crate::codec::encoder::{prepare, Analysis, Encoded, EncoderConfig};
use crate::codec::reference;
use crate::gpu::kernels::Kernels;
use crate::model::FaceModel;

/// Reads `src` once through a [`Tracker`].
pub fn analyse(
    k: &dyn Kernels,
    src: &mut dyn FrameSource,
    model: FaceModel,
    max_frames: Option<usize>,
    reference_from: usize,
    progress: bool,
) -> Result<Analysis> {
    let info = src.info().clone();
    let mut tracker = Tracker::new(k, &info, model)?;
    tracker.set_reference_from(reference_from);
    let mut last = Instant::now();
    while max_frames.is_none_or(|m| tracker.frames() < m) {
        let Some(frame) = src.next_frame()? else {
            break;
        };
        if frame.width != info.width || frame.height != info.height {
            bail!(
                "{}: frame {} is {}x{}, the stream {}x{}",
                info.description,
                tracker.frames(),
                frame.width,
                frame.height,
                info.width,
                info.height
            );
        }
        tracker.track(k, &frame.rgba)?;
        if progress && last.elapsed() > Duration::from_secs(1) {
            last = Instant::now();
            let n = tracker.frames();
            let fps = n as f64 / tracker.start.elapsed().as_secs_f64();
            match info.frames {
                Some(t) => eprintln!("encode: analysed {n}/{t} frames, {fps:.1} fps"),
                None => eprintln!("encode: analysed {n} frames, {fps:.1} fps"),
            }
        }
    }
    tracker.take_analysis()
}

/// Codes an analysed clip, reading its frames a second time from `src` (from the start).
pub fn encode(
    k: &dyn Kernels,
    an: &Analysis,
    src: &mut dyn FrameSource,
    cfg: &EncoderConfig,
    progress: bool,
) -> Result<Encoded> {
    let mut coder = prepare(an, cfg)?;
    let (w, h) = (an.info.width, an.info.height);
    let mut frames = Vec::with_capacity(an.frames);
    let start = Instant::now();
    let mut last = Instant::now();
    for i in 0..an.frames {
        let frame = src
            .next_frame()?
            .with_context(|| format!("the clip ends at frame {i} on its second reading"))?;
        if frame.width != w || frame.height != h {
            bail!("frame {i} changed size between the two readings");
        }
        if progress && last.elapsed() > Duration::from_secs(1) {
            last = Instant::now();
            eprintln!(
                "encode: coded {i}/{} frames, {:.1} fps",
                an.frames,
                i as f64 / start.elapsed().as_secs_f64()
            );
        }
        frames.push(coder.code(k, i, &frame.rgba, an.meshes[i].as_deref())?);
    }
    let report = coder.finish(&frames);
    Ok(Encoded {
        setup: coder.setup_packet,
        frames,
        report,
    })
}

/// Reads up to `max_frames` of `src` through the analysis alone and returns the most typical
/// face frame (None: no frame with all 68 points).
pub fn typical_frame(
    k: &dyn Kernels,
    src: &mut dyn FrameSource,
    max_frames: Option<usize>,
) -> Result<Option<usize>> {
    let info = src.info().clone();
    let mut face = FaceTracker::new(&info)?;
    let (mut shapes, mut index) = (Vec::new(), Vec::new());
    let mut i = 0usize;
    while max_frames.is_none_or(|m| i < m) {
        let Some(frame) = src.next_frame()? else {
            break;
        };
        if frame.width != info.width || frame.height != info.height {
            bail!("{}: frame {i} changes size", info.description);
        }
        let a = face.process(k, &frame.rgba, i as u64).analysis;
        if let Some(l) = &a.landmarks {
            if l.points.len() == 68 {
                shapes.push(l.points.values().map(|p| Vec2::new(p.0, p.1)).collect());
                index.push(i);
            }
        }
        i += 1;
    }
    Ok(reference::most_typical(&shapes).map(|j| index[j]))
}

/// Where `encode` lets the reference start: 0, or (with `typical`) the most typical face
/// frame of the clip's first `frames`, said on stderr.
pub fn reference_from(
    k: &dyn Kernels,
    spec: &str,
    typical: bool,
    frames: Option<usize>,
) -> Result<usize> {
    if !typical {
        return Ok(0);
    }
    let mut src = crate::capture::open_source(spec)?;
    let i = typical_frame(k, src.as_mut(), frames)?;
    match i {
        Some(i) => eprintln!("encode: reference frame {i} (the clip's most typical face)"),
        None => eprintln!("encode: no frame with all 68 points; the reference is the first face"),
    }
    Ok(i.unwrap_or(0))
}
