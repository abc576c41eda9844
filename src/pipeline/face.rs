//! The face's state, one camera frame at a time: the analysis (tracked crop → the net's
//! points, or the thesis's templates) and, where a model is given, its adaptation to those
//! points from the last frame's mesh. Everything that needs a frame's face — `analyze`,
//! `encode`, the call's sender, the preview, enrollment's typical frame — goes through here.

use std::time::Instant;

use anyhow::{bail, Result};

use crate::analysis::{Analyzer, FrameAnalysis};
use crate::capture::SourceInfo;
use crate::gpu::Kernels;
use crate::model::adapt::{AdaptedMesh, Adapter, EomOrder, Targets};
use crate::model::FaceModel;

/// One frame's face: what the analysis found, and the model adapted to it (None: no model,
/// or no face).
pub struct FaceFrame {
    pub analysis: FrameAnalysis,
    pub adapted: Option<AdaptedMesh>,
}

/// Milliseconds the last frame spent in each half.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FaceTimes {
    pub analysis: f32,
    pub adaptation: f32,
}

pub struct FaceTracker {
    analyzer: Analyzer,
    adapter: Option<Adapter>,
    prev: Option<AdaptedMesh>,
    last_ms: FaceTimes,
}

/// The EOM's order for these kernels: the thesis's sequential sweep on the CPU, the
/// graph-coloured parallel one where the relaxation runs on a GPU.
pub fn eom_order_for(k: &dyn Kernels) -> EomOrder {
    if k.name() == "cpu" {
        EomOrder::Sequential
    } else {
        EomOrder::Coloured
    }
}

impl FaceTracker {
    /// The default analysis for frames like `info`'s (its size and frame rate).
    pub fn new(info: &SourceInfo) -> Result<Self> {
        if info.width == 0 || info.height == 0 {
            bail!("{}: zero-size frames", info.description);
        }
        let mut analyzer = Analyzer::new(info.width, info.height);
        if let Some(fps) = frame_rate(info) {
            analyzer.set_frame_rate(fps);
        }
        Ok(Self::with_analyzer(analyzer))
    }

    /// An analysis configured by the caller (`analyze`'s camera and locator options).
    pub fn with_analyzer(analyzer: Analyzer) -> Self {
        Self {
            analyzer,
            adapter: None,
            prev: None,
            last_ms: FaceTimes::default(),
        }
    }

    /// Adapts `model` to every face from now on.
    pub fn with_model(mut self, k: &dyn Kernels, model: FaceModel) -> Self {
        self.adapter = Some(Adapter::new(model, eom_order_for(k)));
        self
    }

    pub fn model(&self) -> Option<&FaceModel> {
        self.adapter.as_ref().map(|a| &a.model)
    }

    pub fn last_ms(&self) -> FaceTimes {
        self.last_ms
    }

    /// Frame `index`'s face (RGBA of the tracker's size; the caller checks it).
    pub fn process(&mut self, k: &dyn Kernels, rgba: &[u8], index: u64) -> FaceFrame {
        let t0 = Instant::now();
        let analysis = self.analyzer.process(k, rgba, index);
        self.last_ms.analysis = t0.elapsed().as_secs_f32() * 1e3;
        let t1 = Instant::now();
        let adapted = match (&self.adapter, &analysis.landmarks) {
            (Some(ad), Some(l)) => ad.track(
                k,
                &analysis.planes.y,
                Targets::Points(&l.points),
                self.prev.as_ref(),
            ),
            _ => None,
        };
        self.prev = adapted.clone();
        self.last_ms.adaptation = t1.elapsed().as_secs_f32() * 1e3;
        FaceFrame { analysis, adapted }
    }
}

/// Frames a second, where the source says.
pub fn frame_rate(info: &SourceInfo) -> Option<f32> {
    (info.fps_num > 0 && info.fps_den > 0).then(|| info.fps_num as f32 / info.fps_den as f32)
}
