//! `analyze`: a whole source through the frame path's face state, as JSON lines (one
//! `FrameRecord` a frame, with the adapted mesh where a model is given), debug overlays and
//! progress.

use super::face::{FaceFrame, FaceTracker};
use crate::analysis::head::CameraMode;
use crate::analysis::{self, overlay, Analyzer, FrameRecord};
use crate::capture::FrameSource;
use crate::gpu::Kernels;
use crate::model::adapt::AdaptedMesh;
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Clone, Debug, Default)]
pub struct AnalyzeOptions {
    pub json: Option<PathBuf>,
    pub debug_dir: Option<PathBuf>,
    pub max_frames: Option<u64>,
    pub focal: Option<f32>,
    pub theta: Option<f32>,
    pub camera: Option<CameraMode>,
    /// Localization without the face-proportion prior (the thesis's method alone).
    pub no_prior: bool,
    /// Points as fitted, without temporal smoothing.
    pub raw_points: bool,
    /// Run the thesis's §3.2–3.3 stages beside the net (`Analyzer::set_thesis_stages`).
    pub thesis_stages: bool,
    /// Where the points come from (None: the process default, the CLI's `--tracker`).
    pub tracker: Option<analysis::LandmarkSource>,
    /// Print progress lines on stderr.
    pub progress: bool,
    /// Adapt this face model to every face frame (thesis ch. 4).
    pub model: Option<crate::model::FaceModel>,
    /// Draws the texture-mapped mesh of the debug overlays (the CPU rasterizer without one).
    pub renderer: Option<std::sync::Arc<crate::render::MeshRenderer>>,
}

pub struct AnalyzeSummary {
    pub records: Vec<FrameRecord>,
    /// Mean time a frame spent in each stage.
    pub mean_times: analysis::StageTimes,
    pub seconds: f64,
}

pub fn analyze_source(
    k: &dyn Kernels,
    src: &mut dyn FrameSource,
    opts: &AnalyzeOptions,
) -> anyhow::Result<AnalyzeSummary> {
    let info = src.info().clone();
    if info.width == 0 || info.height == 0 {
        anyhow::bail!("{}: zero-size frames", info.description);
    }
    let analyzer = {
        let mut cfg = analysis::head::HeadConfig::for_size(info.width, info.height);
        if let Some(f) = opts.focal {
            cfg.intrinsics.f = f;
        }
        if let Some(t) = opts.theta {
            cfg.intrinsics.theta = t;
        }
        if let Some(c) = opts.camera {
            cfg.camera = c;
        }
        let loc = analysis::locate::LocateConfig {
            use_prior: !opts.no_prior,
            ..Default::default()
        };
        let mut a = Analyzer::with_config(cfg, loc, info.width, info.height);
        if info.fps_num > 0 && info.fps_den > 0 {
            a.set_frame_rate(info.fps_num as f32 / info.fps_den as f32);
        }
        if let Some(t) = opts.tracker {
            a.set_landmarks(t);
        }
        a.set_thesis_stages(opts.thesis_stages);
        if opts.raw_points {
            a.set_smoothing(analysis::templates::temporal::OneEuroParams {
                min_cutoff: f32::INFINITY,
                ..Default::default()
            });
        }
        a
    };
    let mut json = match &opts.json {
        Some(p) => Some(std::io::BufWriter::new({
            if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
            }
            std::fs::File::create(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
        })),
        None => None,
    };
    if let Some(d) = &opts.debug_dir {
        std::fs::create_dir_all(d).map_err(|e| anyhow::anyhow!("{}: {e}", d.display()))?;
    }
    let mut face = FaceTracker::with_analyzer(analyzer);
    if let Some(m) = &opts.model {
        face = face.with_model(k, m.clone());
    }
    let start = Instant::now();
    let mut last_report = Instant::now();
    let mut records = Vec::new();
    let mut total_times = analysis::StageTimes::default();
    let total = info.frames.map(|n| opts.max_frames.map_or(n, |m| m.min(n)));
    while opts.max_frames.is_none_or(|m| (records.len() as u64) < m) {
        let Some(frame) = src.next_frame()? else {
            break;
        };
        if frame.width != info.width || frame.height != info.height {
            anyhow::bail!(
                "{}: frame {} is {}x{}, the stream is {}x{}",
                info.description,
                frame.pts,
                frame.width,
                frame.height,
                info.width,
                info.height
            );
        }
        let FaceFrame {
            analysis: mut a,
            adapted,
        } = face.process(k, &frame.rgba, records.len() as u64);
        if let (Some(model), Some(m)) = (face.model(), &adapted) {
            a.record.mesh = Some(mesh_json(m));
            a.record.mesh_points =
                Some(analysis::templates::json::point_map(&m.mesh_points(model)));
            total_times.adapt += m.stats.global_ms + m.stats.dm_ms + m.stats.eom_ms;
        }
        if let Some(j) = json.as_mut() {
            serde_json::to_writer(&mut *j, &a.record)?;
            j.write_all(b"\n")?;
        }
        if let Some(d) = &opts.debug_dir {
            overlay::write(d, &frame.rgba, &a)?;
            if let (Some(model), Some(m)) = (face.model(), &adapted) {
                let frame_img =
                    image::RgbaImage::from_raw(frame.width, frame.height, frame.rgba.clone())
                        .ok_or_else(|| anyhow::anyhow!("frame buffer has the wrong size"))?;
                crate::model::overlay::write_mesh(
                    d,
                    &frame_img,
                    a.record.frame,
                    model,
                    m,
                    opts.renderer.as_deref(),
                )?;
            }
        }
        total_times.add(&a.times);
        records.push(a.record);
        if opts.progress && last_report.elapsed() > Duration::from_secs(1) {
            last_report = Instant::now();
            let fps = records.len() as f64 / start.elapsed().as_secs_f64();
            match total {
                Some(t) => eprintln!("analyze: {}/{} frames, {:.1} fps", records.len(), t, fps),
                None => eprintln!("analyze: {} frames, {:.1} fps", records.len(), fps),
            }
        }
    }
    if let Some(mut j) = json {
        j.flush()?;
    }
    let mean_times = total_times.scaled(1.0 / records.len().max(1) as f32);
    Ok(AnalyzeSummary {
        records,
        mean_times,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The `mesh` field of a frame record.
fn mesh_json(m: &AdaptedMesh) -> serde_json::Value {
    let round = |v: f32| (v * 100.0).round() / 100.0;
    let v: Vec<[f32; 3]> = m
        .vertices
        .iter()
        .map(|p| [round(p.x), round(p.y), round(p.z)])
        .collect();
    serde_json::json!({"pose": m.pose, "vertices": v, "stats": m.stats})
}
