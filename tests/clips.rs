//! Regression tests on the real clips of ../shared/data (skipped, with a reason, where absent):
//! the localization bars, and background compensation of a synthetic pan/tilt with known angles.

mod require;

use facecall::analysis::camera::{
    estimate_rotation, mean_residual_motion, simulate_rotation, CameraIntrinsics,
};
use facecall::analysis::eval::{read_jsonl, score, score_landmarks, LandmarkScore};
use facecall::analysis::LandmarkSource;
use facecall::capture::open_source;
use facecall::gpu::cpu::frame_diff::compensate;
use facecall::gpu::cpu::CpuKernels;
use facecall::gpu::{Kernels, Plane};
use facecall::pipeline::analyze::{analyze_source, AnalyzeOptions};
use std::path::PathBuf;

fn data() -> Option<PathBuf> {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    if d.join("clips").is_dir() {
        Some(d)
    } else {
        require::missing("../shared/data is absent");
        None
    }
}

fn luma_frames(path: &std::path::Path, n: usize) -> Vec<Plane> {
    let mut src = open_source(&path.to_string_lossy()).expect("clip opens");
    let mut out = Vec::new();
    while out.len() < n {
        let Some(f) = src.next_frame().expect("frame decodes") else {
            break;
        };
        out.push(CpuKernels.color_planes(&f.rgba, f.width, f.height).y);
    }
    out
}

/// With the thesis's stages (§3.2–3.3), whose windows the localization bars score.
fn run_clip(d: &std::path::Path, clip: &str, frames: u64) -> facecall::analysis::eval::ClipScore {
    run_clip_with(d, clip, frames, None, LandmarkSource::Net, true).0
}

/// The analysis of a clip's first frames (with `model`, the mesh adapted too): the window
/// scores, the template points' landmark score and the mesh points' (with a model).
fn run_clip_with(
    d: &std::path::Path,
    clip: &str,
    frames: u64,
    model: Option<facecall::model::FaceModel>,
    tracker: LandmarkSource,
    thesis_stages: bool,
) -> (
    facecall::analysis::eval::ClipScore,
    LandmarkScore,
    Option<LandmarkScore>,
) {
    let meshed = model.is_some();
    // Tests of this file run in parallel and may analyse the same clip: one file each.
    static RUN: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = RUN.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let json = std::env::temp_dir().join(format!(
        "facecall-test-{clip}-{}-{n}.jsonl",
        std::process::id()
    ));
    let mut src =
        open_source(&d.join(format!("clips/{clip}.y4m")).to_string_lossy()).expect("clip opens");
    let opts = AnalyzeOptions {
        json: Some(json.clone()),
        max_frames: Some(frames),
        model,
        tracker: Some(tracker),
        thesis_stages,
        ..Default::default()
    };
    analyze_source(&CpuKernels, src.as_mut(), &opts).expect("analysis runs");
    let ours = read_jsonl(&json).expect("our output reads back");
    let _ = std::fs::remove_file(&json);
    let mut reference =
        read_jsonl(&d.join(format!("landmarks/{clip}.ref.jsonl"))).expect("reference reads");
    reference.retain(|f, _| *f < frames);
    let mesh = meshed.then(|| {
        let pts = facecall::analysis::eval::with_points_from(&ours, "mesh_points");
        score_landmarks(&pts, &reference)
    });
    (
        score(&ours, &reference),
        score_landmarks(&ours, &reference),
        mesh,
    )
}

#[test]
fn adapted_mesh_keeps_the_template_accuracy_on_real_clips() {
    let Some(d) = data() else { return };
    // Issue 4's bar: the mesh's landmark vertices no more than 0.005 NME above the template
    // points they were adapted to, with the person's model enrolled from the clip's first frames.
    for (clip, frames) in [("cap12_400x300", 40), ("d9_512x480", 30)] {
        let mut src = open_source(&d.join(format!("clips/{clip}.y4m")).to_string_lossy())
            .expect("clip opens");
        let e = facecall::model::enroll::video::enroll_video(&CpuKernels, src.as_mut(), 10)
            .expect("the person enrolls from the first frames");
        let (_, templates, mesh) =
            run_clip_with(&d, clip, frames, Some(e.model), LandmarkSource::Net, false);
        let mesh = mesh.expect("mesh scored");
        eprintln!(
            "{clip}: templates NME {:.4}, mesh points {:.4} ({} of {} frames)",
            templates.nme_all, mesh.nme_all, mesh.scored_frames, mesh.ref_frames
        );
        assert!(mesh.scored_frames as f64 >= 0.95 * mesh.ref_frames as f64);
        assert!(
            mesh.nme_all <= templates.nme_all + 0.005,
            "{clip}: mesh NME {:.4} vs templates {:.4}",
            mesh.nme_all,
            templates.nme_all
        );
    }
}

#[test]
fn template_landmarks_regress_on_real_clips() {
    let Some(d) = data() else { return };
    // Where the templates work (webcams, a close-up with glasses, a news reader): NME (error
    // over the reference eye-corner distance) and jitter against the reference tracks, each
    // bound ~30 % above what `facecall eval --tracker templates` measured when this test was
    // written.
    landmarks_within(
        &d,
        LandmarkSource::Templates,
        &[
            ("cap12_400x300", 60, 0.075, 0.055, 1.0),
            ("d9_512x480", 45, 0.075, 0.045, 1.2),
            ("single_face_640x360", 40, 0.085, 0.06, 2.5),
            ("akiyo_cif", 40, 0.12, 0.09, 2.0),
        ],
    );
}

#[test]
fn net_landmarks_regress_on_real_clips() {
    let Some(d) = data() else { return };
    // The face-mesh net (the default): bounds ~30-50 % above `facecall eval` (whole clips)
    // when this test was written; QCIF carphone is the net's weakest clip (0.080).
    landmarks_within(
        &d,
        LandmarkSource::Net,
        &[
            ("cap12_400x300", 60, 0.03, 0.028, 0.5),
            ("d9_512x480", 45, 0.025, 0.025, 0.5),
            ("akiyo_cif", 40, 0.04, 0.035, 0.7),
            ("carphone_qcif", 60, 0.11, 0.11, 0.5),
        ],
    );
}

type Bounds<'a> = &'a [(&'a str, u64, f64, f64, f64)];

fn landmarks_within(d: &std::path::Path, tracker: LandmarkSource, bounds: Bounds) {
    for &(clip, frames, all, eyes, jitter) in bounds {
        let (_, lm, _) = run_clip_with(d, clip, frames, None, tracker, false);
        eprintln!("{clip}: {lm:?}");
        assert!(
            lm.scored_frames as f64 >= 0.95 * lm.ref_frames as f64,
            "{clip}: points in {} of {} frames",
            lm.scored_frames,
            lm.ref_frames
        );
        assert!(lm.nme_all <= all, "{clip}: NME {:.4} > {all}", lm.nme_all);
        let e = lm.nme.get("eyes").copied().unwrap_or(f64::NAN);
        assert!(e <= eyes, "{clip}: eye NME {e:.4} > {eyes}");
        let j = lm.jitter / lm.jitter_ref.max(1e-12);
        assert!(
            j <= jitter,
            "{clip}: jitter {j:.2} x the reference's > {jitter}"
        );
    }
}

#[test]
fn localization_bars_hold_on_real_clips() {
    let Some(d) = data() else { return };
    // A still news reader, a face entering an empty room, an expressive talker, a tilting head
    // in a moving car, a webcam in a beige room.
    for (clip, frames) in [
        ("akiyo_cif", 40),
        ("bowing_qcif", 100),
        ("franck_360x288", 40),
        ("carphone_qcif", 120),
        ("cap12_400x300", 30),
    ] {
        let s = run_clip(&d, clip, frames);
        eprintln!("{clip}: {s:?}");
        assert!(
            s.face_recall >= 0.95,
            "{clip}: face found in {:.3} of face frames",
            s.face_recall
        );
        assert!(
            s.nonface_correct >= 0.95,
            "{clip}: no face reported in {:.3} of empty frames",
            s.nonface_correct
        );
        assert!(
            s.head_ok >= 0.95,
            "{clip}: head box holds the points in {:.3}",
            s.head_ok
        );
        for (organ, v) in &s.windows_ok {
            assert!(
                *v >= 0.8,
                "{clip}: {organ} window holds its points in {v:.3}"
            );
        }
    }
}

/// The next frame of a real clip (the speaker's own motion included) seen through a camera
/// that panned and tilted by known angles (eqs. 3.5–3.6).
#[test]
fn synthetic_pan_tilt_of_real_clips_is_compensated() {
    let Some(d) = data() else { return };
    eprintln!("clip                 alpha    gamma   known: |dI| bg   estimated: alpha    gamma  residual px");
    // akiyo's and cap12's cameras are still (background |dI| ≈ 0.1 between frames), so the next
    // frame is used and the speaker's own motion is in the data; the others' cameras move a
    // little by themselves (franck, single_face) or shake (foreman), so their frame is rotated
    // against itself.
    for (clip, next_frame) in [
        ("akiyo_cif", true),
        ("cap12_400x300", true),
        ("franck_360x288", false),
        ("single_face_640x360", false),
        ("foreman_cif", false),
    ] {
        let frames = luma_frames(&d.join(format!("clips/{clip}.y4m")), 2);
        let (prev, next) = (&frames[0], &frames[next_frame as usize]);
        let intr = CameraIntrinsics::default_for(prev.width);
        for (alpha, gamma) in [(0.01f32, -0.006f32), (-0.02, 0.012), (0.004, 0.0)] {
            let truth = intr.motion(prev.width, prev.height, alpha, gamma);
            let cur = simulate_rotation(next, &truth);
            // Known angles: the compensated previous frame against the current one, background
            // only (pixels whose own frame difference is small), away from the entering border.
            let comp = compensate(prev, &truth);
            let undo = simulate_rotation(prev, &truth);
            let (w, h) = (prev.width as usize, prev.height as usize);
            let (mut err, mut n) = (0.0f64, 0usize);
            for y in h / 10..h - h / 10 {
                for x in w / 10..w - w / 10 {
                    let i = y * w + x;
                    if (undo.data[i] - cur.data[i]).abs() < 10.0 {
                        err += (comp.data[i] - cur.data[i]).abs() as f64;
                        n += 1;
                    }
                }
            }
            let known_res = mean_residual_motion(&truth, &truth, prev.width, prev.height);
            let est = estimate_rotation(prev, &cur, &intr);
            let res = mean_residual_motion(&truth, &est, prev.width, prev.height);
            eprintln!(
                "{clip:<20} {alpha:>7.4} {gamma:>8.4}   {:>8.3}          {:>9.5} {:>8.5}  {res:>8.3}",
                err / n.max(1) as f64,
                est.alpha,
                est.gamma
            );
            assert!(known_res == 0.0);
            assert!(
                res <= 0.5,
                "{clip}: estimated angles leave {res} px of residual motion"
            );
        }
    }
}

/// The GPU kernels (lavapipe) and the CPU references give the same head boxes and windows.
#[test]
fn gpu_and_cpu_paths_give_the_same_windows() {
    let Some(d) = data() else { return };
    let ctx = match facecall::gpu::GpuContext::new(true) {
        Ok(c) => c,
        Err(e) => {
            require::missing(&format!("no software adapter ({e})"));
            return;
        }
    };
    let gpu = facecall::gpu::GpuKernels::new(std::sync::Arc::new(ctx)).expect("pipelines build");
    let ctx2 = facecall::gpu::GpuContext::new(true).expect("the adapter found above");
    let routed = facecall::gpu::RoutedKernels::new(
        facecall::gpu::GpuKernels::new(std::sync::Arc::new(ctx2)).expect("pipelines build"),
    );
    for (clip, frames) in [
        ("foreman_cif", 8),
        ("carphone_qcif", 8),
        ("cap12_400x300", 4),
    ] {
        let run = |k: &dyn Kernels| {
            let json = std::env::temp_dir().join(format!(
                "facecall-cmp-{clip}-{}-{}.jsonl",
                k.name().len(),
                std::process::id()
            ));
            let mut src = open_source(&d.join(format!("clips/{clip}.y4m")).to_string_lossy())
                .expect("clip opens");
            let opts = AnalyzeOptions {
                json: Some(json.clone()),
                max_frames: Some(frames),
                thesis_stages: true,
                ..Default::default()
            };
            analyze_source(k, src.as_mut(), &opts).expect("analysis runs");
            let out = read_jsonl(&json).expect("reads back");
            let _ = std::fs::remove_file(&json);
            out
        };
        let (a, b) = (run(&gpu), run(&CpuKernels));
        let c = run(&routed);
        let (diff_r, face_r) = facecall::analysis::eval::compare(&c, &b);
        assert!(
            diff_r <= 1.0 && face_r == 0,
            "{clip}: routed kernels differ by {diff_r} px"
        );
        let (diff, face_diff) = facecall::analysis::eval::compare(&a, &b);
        assert!(
            diff <= 1.0 && face_diff == 0,
            "{clip}: boxes differ by {diff} px, {face_diff} face decisions"
        );
        assert_eq!(gpu.fallback_count(), 0, "the GPU path fell back to the CPU");
    }
}
