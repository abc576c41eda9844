//! `facecall synth`: the thesis's Experiment II, known deformations rendered and adapted.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use facecall::capture;
use facecall::model::adapt::EomOrder;

use super::common::{open_clip, Backend};

#[derive(Args)]
pub struct SynthArgs {
    /// The clip whose first frames give the face (default: the sample clip).
    #[arg(long)]
    video: Option<String>,
    #[arg(long, default_value_t = 120)]
    frames: usize,
    /// Write the rendered sequence (synthetic.y4m), the true vertices (truth.jsonl) and
    /// the adaptation (adapted.jsonl) here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// EOM order: the thesis's (the default with --cpu) or the GPU's parallel sweeps over a
    /// graph colouring (the default otherwise).
    #[arg(long, value_enum)]
    eom: Option<Eom>,
    /// Enlarge the frame (and the face) this many times.
    #[arg(long, default_value_t = 2)]
    scale: u32,
    /// The DM's stopping |v| and |a| (the thesis: 60).
    #[arg(long)]
    dm_threshold: Option<f32>,
    /// Stiffness of the nodes' ties to the rigid head (0: the thesis's mesh).
    #[arg(long)]
    anchor: Option<f32>,
    /// Stiffness added to the nose's nodes' ties (0: the thesis's mesh).
    #[arg(long)]
    nose_anchor: Option<f32>,
    /// Also run the whole pipeline on the rendered frames (templates find the features,
    /// nothing known) and print its errors over every vertex.
    #[arg(long)]
    templates: bool,
    #[command(flatten)]
    backend: Backend,
}

/// `--eom`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Eom {
    /// The thesis's order, one node after another.
    Sequential,
    /// Parallel sweeps over a graph colouring.
    #[value(alias = "colored")]
    Coloured,
}

impl SynthArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let SynthArgs {
            video,
            frames,
            out,
            eom,
            scale,
            dm_threshold,
            anchor,
            nose_anchor,
            templates,
            backend,
        } = self;
        use facecall::model::adapt::Adapter;
        use facecall::model::synth::{evaluate, Synthesizer};
        use std::io::Write;
        let k = backend.kernels()?;
        let order = match eom {
            Some(Eom::Sequential) => EomOrder::Sequential,
            Some(Eom::Coloured) => EomOrder::Coloured,
            None => facecall::pipeline::face::eom_order_for(k.as_ref()),
        };
        let mut src = open_clip(video)?;
        let e = facecall::model::enroll::video::enroll_video(k.as_ref(), src.as_mut(), 10)?;
        let renderer = backend.renderer();
        if !(1..=4).contains(&scale) {
            anyhow::bail!("--scale: 1 to 4");
        }
        let base = base_pose(k.as_ref(), &e, order, scale)?;
        let background = image::imageops::resize(
            &e.frame,
            e.frame.width() * scale,
            e.frame.height() * scale,
            image::imageops::FilterType::Triangle,
        );
        let synth = Synthesizer {
            model: &e.model,
            base,
            background,
            frames,
            renderer: renderer.as_deref(),
        };
        let mut adapter = Adapter::new(e.model.clone(), order);
        if let Some(t) = dm_threshold {
            adapter.dm.v_threshold = t;
            adapter.dm.a_threshold = t;
        }
        if let Some(a) = anchor {
            adapter.anchor = a;
        }
        if let Some(a) = nose_anchor {
            adapter.nose_anchor = a;
        }
        let mut writers = match &out {
            Some(dir) => {
                std::fs::create_dir_all(dir)?;
                let (w, h) = synth.background.dimensions();
                Some((
                    capture::Y4mWriter::create(dir.join("synthetic.y4m"), w, h, 25, 1)?,
                    std::io::BufWriter::new(std::fs::File::create(dir.join("truth.jsonl"))?),
                    std::io::BufWriter::new(std::fs::File::create(dir.join("adapted.jsonl"))?),
                ))
            }
            None => None,
        };
        let (errors, stats) = evaluate(k.as_ref(), &synth, &adapter, |t, f, a| {
            if let Some((y4m, truth, adapted)) = writers.as_mut() {
                y4m.write_frame(&capture::Frame {
                    width: f.image.width(),
                    height: f.image.height(),
                    pts: t as u64,
                    rgba: f.image.as_raw().clone(),
                })?;
                let v: Vec<[f32; 3]> = f.truth.iter().map(|p| p.to_array()).collect();
                serde_json::to_writer(
                    &mut *truth,
                    &serde_json::json!({"frame": t, "vertices": v}),
                )?;
                truth.write_all(b"\n")?;
                if let Some(a) = a {
                    let v: Vec<[f32; 3]> = a.vertices.iter().map(|p| p.to_array()).collect();
                    serde_json::to_writer(
                        &mut *adapted,
                        &serde_json::json!({"frame": t, "pose": a.pose, "vertices": v, "stats": a.stats}),
                    )?;
                    adapted.write_all(b"\n")?;
                }
            }
            Ok(())
        })?;
        if let Some((y4m, mut truth, mut adapted)) = writers {
            y4m.finish()?;
            truth.flush()?;
            adapted.flush()?;
        }
        println!(
            "synthetic sequence: {frames} frames of {} (model from frame {}), {} on {}",
            src.info().description,
            e.frame_index,
            match order {
                EomOrder::Sequential => "EOM sequential (thesis order)",
                EomOrder::Coloured => "EOM graph-coloured",
            },
            k.name()
        );
        print_errors(&errors);
        let n = stats.len().max(1) as f32;
        let mean = |f: &dyn Fn(&facecall::model::adapt::AdaptStats) -> f32| {
            stats.iter().map(f).sum::<f32>() / n
        };
        println!(
        "per frame: DM {:.0} steps {:.1} ms, EOM {:.0} rounds {:.0} moves {:.1} ms; energy global {:.0} -> coarse {:.0} -> fine {:.0}",
        mean(&|s| s.dm_steps as f32),
        mean(&|s| s.dm_ms),
        mean(&|s| s.eom_rounds as f32),
        mean(&|s| s.eom_moves as f32),
        mean(&|s| s.eom_ms),
        mean(&|s| s.energy[0]),
        mean(&|s| s.energy[1]),
        mean(&|s| s.energy[2]),
    );
        if templates {
            let (errors, found) =
                facecall::model::synth::evaluate_with_templates(k.as_ref(), &synth, &adapter);
            println!(
            "\nwhole pipeline (templates on the rendered frames, nothing known): {found} of {frames} frames adapted; error over every vertex"
        );
            print_errors(&errors);
        }
        Ok(())
    }
}

/// The pose that maps the normalised model onto the enrollment frame, enlarged `scale` times.
fn base_pose(
    k: &dyn facecall::gpu::Kernels,
    e: &facecall::model::enroll::video::VideoEnrollment,
    order: EomOrder,
    scale: u32,
) -> anyhow::Result<facecall::model::adapt::global::Pose> {
    let a = facecall::model::adapt::Adapter::new(e.model.clone(), order);
    let mut base = a
        .adapt(
            k,
            &facecall::model::synth::luma(&e.frame),
            facecall::model::adapt::Targets::Points(&e.points),
        )
        .context("the enrolled model does not fit its own frame")?
        .pose;
    let s = scale as f32;
    // Pixel centres at integers: x' = s x + (s - 1) / 2.
    let off = 0.5 * (s - 1.0);
    base.tx = base.tx * s + off;
    base.ty = base.ty * s + off;
    base.sx *= s;
    base.sy *= s;
    base.sz *= s;
    Ok(base)
}

fn print_errors(errors: &facecall::model::synth::RegionErrors) {
    println!(
        "{:<14} {:>10} {:>10} {:>10}",
        "region", "coarse px", "fine px", "vertex-frames"
    );
    for (label, c, f, n) in errors.table() {
        println!("{label:<14} {c:>10.4} {f:>10.4} {n:>10}");
    }
}
