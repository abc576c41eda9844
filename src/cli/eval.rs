//! `facecall eval`: `analyze` over every shared clip, scored against its reference landmarks.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use facecall::analysis::eval;
use facecall::capture;
use facecall::pipeline::analyze::{analyze_source, AnalyzeOptions};

use super::common::{AnalysisArgs, Backend, ModelSpec};

#[derive(Args)]
pub struct EvalArgs {
    /// The shared data folder.
    #[arg(long, default_value = "../shared/data")]
    data: PathBuf,
    /// Only clips whose name contains this.
    #[arg(long)]
    only: Option<String>,
    /// Keep each clip's JSON lines in this folder.
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    analysis: AnalysisArgs,
    /// Also enroll each clip's person from its first frames, adapt the model to every
    /// frame and score the mesh's landmark vertices ("mesh_points") the same way.
    #[arg(long)]
    mesh: bool,
    #[command(flatten)]
    backend: Backend,
}

impl EvalArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let EvalArgs {
            data,
            only,
            out,
            analysis,
            mesh,
            backend,
        } = self;
        let k = backend.kernels()?;
        let clips = data.join("clips");
        let mut names: Vec<String> = std::fs::read_dir(&clips)
            .with_context(|| format!("{}", clips.display()))?
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                e.file_name()
                    .to_str()
                    .and_then(|n| n.strip_suffix(".y4m"))
                    .map(str::to_string)
            })
            .filter(|n| only.as_ref().is_none_or(|o| n.contains(o.as_str())))
            .collect();
        names.sort();
        if let Some(o) = &out {
            std::fs::create_dir_all(o)?;
        }
        println!("backend: {}", k.name());
        print_score_header();
        let mut landmarks = Vec::new();
        let mut mesh_landmarks = Vec::new();
        for n in names {
            let reference = data.join("landmarks").join(format!("{n}.ref.jsonl"));
            if !reference.exists() {
                eprintln!("{n}: no reference landmarks, skipped");
                continue;
            }
            let json = out
                .as_ref()
                .map(|o| o.join(format!("{n}.jsonl")))
                .unwrap_or_else(|| {
                    std::env::temp_dir()
                        .join(format!("facecall-eval-{n}-{}.jsonl", std::process::id()))
                });
            let clip = clips
                .join(format!("{n}.y4m"))
                .to_string_lossy()
                .into_owned();
            let model = if mesh {
                Some(ModelSpec::Auto.resolve(k.as_ref(), &clip, &format!("  {n}"))?)
            } else {
                None
            };
            let mut src = capture::open_source(&clip)?;
            let opts = AnalyzeOptions {
                json: Some(json.clone()),
                no_prior: analysis.no_prior,
                raw_points: analysis.raw_points,
                thesis_stages: analysis.thesis_stages,
                model,
                ..Default::default()
            };
            let s = analyze_source(k.as_ref(), src.as_mut(), &opts)?;
            let (ours, refs) = (eval::read_jsonl(&json)?, eval::read_jsonl(&reference)?);
            let score = eval::score(&ours, &refs);
            print_score(&n, &score);
            landmarks.push((n.clone(), eval::score_landmarks(&ours, &refs)));
            if mesh {
                let as_points = eval::with_points_from(&ours, "mesh_points");
                mesh_landmarks.push((n.clone(), eval::score_landmarks(&as_points, &refs)));
            }
            eprintln!(
                "  {n}: {:.1} fps",
                s.records.len() as f64 / s.seconds.max(1e-9)
            );
            if out.is_none() {
                let _ = std::fs::remove_file(&json);
            }
        }
        print_landmarks("landmarks (NME)", &landmarks);
        if mesh {
            print_landmarks("mesh_points (NME)", &mesh_landmarks);
        }
        Ok(())
    }
}

pub fn print_score(name: &str, s: &eval::ClipScore) {
    let w = |k: &str| s.windows_ok.get(k).copied().unwrap_or(0.0) * 100.0;
    println!(
        "{:<22} {:>6} {:>6} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1}",
        name,
        s.frames,
        s.face_frames,
        s.face_recall * 100.0,
        s.nonface_correct * 100.0,
        s.head_ok * 100.0,
        w("eye_l"),
        w("eye_r"),
        w("nose"),
        w("mouth"),
        s.motion_head_ok * 100.0
    );
}

pub fn print_score_header() {
    println!(
        "{:<22} {:>6} {:>6} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7}",
        "clip",
        "frames",
        "faces",
        "face%",
        "noface%",
        "head%",
        "eye_l%",
        "eye_r%",
        "nose%",
        "mouth%",
        "mhead%"
    );
}

/// The landmark table: NME per group, over all group points, jitter against the reference's,
/// and the mean over the single-face clips (the bars of the templates issue).
fn print_landmarks(title: &str, rows: &[(String, eval::LandmarkScore)]) {
    print!("\n{:<22} {:>7}", title, "frames");
    for (g, _) in eval::LANDMARK_GROUPS.iter() {
        print!(" {:>10}", g);
    }
    println!(
        " {:>7} {:>7} {:>8} {:>7}",
        "all", "px", "reported", "jitter×"
    );
    let single: Vec<_> = rows
        .iter()
        .filter(|(n, _)| !n.starts_with("mother_daughter") && !n.starts_with("men_"))
        .collect();
    for (n, s) in rows {
        print!("{:<22} {:>3}/{:<3}", n, s.scored_frames, s.ref_frames);
        for (g, _) in eval::LANDMARK_GROUPS.iter() {
            print!(" {:>10.4}", s.nme.get(*g).copied().unwrap_or(f64::NAN));
        }
        println!(
            " {:>7.4} {:>7.2} {:>8.4} {:>7.2}",
            s.nme_all,
            s.px_all,
            s.nme_reported,
            s.jitter / s.jitter_ref.max(1e-12)
        );
    }
    if single.is_empty() {
        return;
    }
    let avg = |f: &dyn Fn(&eval::LandmarkScore) -> f64| {
        let v: Vec<f64> = single
            .iter()
            .map(|(_, s)| f(s))
            .filter(|x| x.is_finite())
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    print!("{:<22} {:>7}", "mean, single-face", "");
    for (g, _) in eval::LANDMARK_GROUPS.iter() {
        print!(
            " {:>10.4}",
            avg(&|s| s.nme.get(*g).copied().unwrap_or(f64::NAN))
        );
    }
    println!(
        " {:>7.4} {:>7.2} {:>8.4} {:>7.2}",
        avg(&|s| s.nme_all),
        avg(&|s| s.px_all),
        avg(&|s| s.nme_reported),
        avg(&|s| s.jitter / s.jitter_ref.max(1e-12))
    );
}
