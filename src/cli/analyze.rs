//! `facecall analyze`: the face of every frame as JSON lines, debug panels, timings.

use std::path::PathBuf;
use std::sync::atomic::Ordering;

use clap::Args;
use facecall::analysis::head::CameraMode;
use facecall::capture::{self, LiveSource};
use facecall::pipeline::analyze::{analyze_source, AnalyzeOptions};

use super::common::{input_or_sample, AnalysisArgs, Backend, ModelSpec};

#[derive(Args)]
pub struct AnalyzeArgs {
    /// A .y4m file, a directory or glob of PNG/JPEG frames, or "camera[:N]"; default: the
    /// sample clip in assets/.
    input: Option<String>,
    /// Write one JSON object per frame here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write one PNG of overlays per frame here.
    #[arg(long)]
    debug_dir: Option<PathBuf>,
    /// Stop after this many frames.
    #[arg(long)]
    frames: Option<u64>,
    /// Focal length in pixels (default: a 60° webcam, 0.866 × width).
    #[arg(long)]
    focal: Option<f32>,
    /// Initial camera inclination θ in radians (eqs. 3.5–3.6).
    #[arg(long)]
    theta: Option<f32>,
    /// Camera motion: "estimate" (default), "still", or "known:ALPHA,GAMMA" (radians a frame).
    #[arg(long, value_parser = parse_camera)]
    camera: Option<CameraMode>,
    #[command(flatten)]
    analysis: AnalysisArgs,
    /// Adapt this face model to every face frame and add "mesh" and "mesh_points" to the
    /// JSON: a .fcm from `enroll`, "generic", or "auto" (enroll from the input's first
    /// frames).
    #[arg(long)]
    model: Option<ModelSpec>,
    #[command(flatten)]
    backend: Backend,
}

impl AnalyzeArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let k = self.backend.kernels()?;
        let input = input_or_sample(self.input, "analyze: no input given, running on")?;
        let model = match &self.model {
            Some(m) => Some(m.resolve(k.as_ref(), &input, "analyze")?),
            None => None,
        };
        let renderer = match (&model, &self.debug_dir) {
            (Some(_), Some(_)) => self.backend.renderer(),
            _ => None,
        };
        let src = capture::open_source(&input)?;
        // Files: every frame is analysed. Cameras: through the drop-oldest capture thread.
        let mut dropped = None;
        let mut src: Box<dyn capture::FrameSource> = if src.is_live() {
            let live = LiveSource::new(src);
            dropped = Some(live.dropped_counter());
            Box::new(live)
        } else {
            src
        };
        let opts = AnalyzeOptions {
            json: self.json,
            thesis_stages: self.analysis.thesis_stages || self.debug_dir.is_some(),
            debug_dir: self.debug_dir,
            max_frames: self.frames,
            focal: self.focal,
            theta: self.theta,
            camera: self.camera,
            no_prior: self.analysis.no_prior,
            raw_points: self.analysis.raw_points,
            tracker: None,
            progress: true,
            model,
            renderer,
        };
        let s = analyze_source(k.as_ref(), src.as_mut(), &opts)?;
        if let Some(d) = dropped {
            eprintln!(
                "analyze: {} camera frames dropped while the analysis was busy",
                d.load(Ordering::Relaxed)
            );
        }
        let faces = s.records.iter().filter(|r| r.face).count();
        eprintln!(
            "analyze: {} frames in {:.1} s ({:.1} fps) on {}; face in {} frames",
            s.records.len(),
            s.seconds,
            s.records.len() as f64 / s.seconds.max(1e-9),
            k.name(),
            faces
        );
        eprintln!("analyze: mean per frame: {}", s.mean_times);
        if let Some(r) = k.routing().filter(|r| !r.is_empty()) {
            eprintln!("analyze: kernel routing:\n{r}");
        }
        Ok(())
    }
}

fn parse_camera(s: &str) -> Result<CameraMode, String> {
    match s {
        "estimate" => Ok(CameraMode::Estimate),
        "still" => Ok(CameraMode::Still),
        _ => {
            let bad = || format!("{s}: expected estimate, still or known:ALPHA,GAMMA");
            let (a, g) = s
                .strip_prefix("known:")
                .and_then(|r| r.split_once(','))
                .ok_or_else(bad)?;
            let num = |v: &str| v.trim().parse::<f32>().map_err(|_| bad());
            Ok(CameraMode::Known {
                alpha: num(a)?,
                gamma: num(g)?,
            })
        }
    }
}
