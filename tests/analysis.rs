//! Head tracking and localization on drawn faces with known answers, and camera-rotation
//! compensation with known angles.

mod common;

use common::{draw_face, FaceSpec};
use facecall::analysis::camera::{
    estimate_rotation, mean_residual_motion, simulate_rotation, CameraIntrinsics,
};
use facecall::analysis::head::HeadConfig;
use facecall::analysis::locate::LocateConfig;
use facecall::analysis::{Analyzer, LandmarkSource};
use facecall::gpu::cpu::frame_diff::compensate;
use facecall::gpu::cpu::CpuKernels;
use facecall::gpu::{Kernels, Plane, Rect};

fn contains(r: &[i32; 4], p: (f32, f32)) -> bool {
    Rect::new(r[0], r[1], r[2], r[3]).contains(p.0, p.1)
}

#[test]
fn drawn_face_gives_head_box_and_organ_windows() {
    // The thesis's blob windows alone are tight; with the proportion prior they are search
    // windows up to twice the eye distance wide.
    drawn_face_case(false, 1.6);
    drawn_face_case(true, 2.0);
}

fn drawn_face_case(use_prior: bool, max_width_in_de: f32) {
    let (w, h) = (320u32, 240u32);
    let k = CpuKernels;
    let loc = LocateConfig {
        use_prior,
        ..LocateConfig::default()
    };
    let mut a = Analyzer::with_config(HeadConfig::for_size(w, h), loc, w, h);
    // The templates' path: the thesis's head tracking and windows decide the face.
    a.set_landmarks(LandmarkSource::Templates);
    let mut last = None;
    for i in 0..12 {
        // The head sways a few pixels, as a speaker does.
        let spec = FaceSpec {
            cx: 160.0 + (i as f32 * 0.7).sin() * 4.0,
            cy: 120.0,
            rx: 48.0,
        };
        let (rgba, truth) = draw_face(w, h, &spec, i);
        let r = a.process(&k, &rgba, i as u64).record;
        last = Some((r, truth));
    }
    let (r, t) = last.unwrap();
    assert!(r.face, "face not found: {r:?}");
    let head = r.head.unwrap();
    for p in [t.eye_l, t.eye_r, t.nose, t.mouth, t.brow_l, t.brow_r] {
        assert!(contains(&head, p), "head box {head:?} misses {p:?}");
    }
    let win = r.windows.clone().unwrap();
    assert!(r.loc.is_some_and(|l| l.starts_with("blobs")), "{r:?}");
    assert!(
        contains(&win.eye_l, t.eye_l) && contains(&win.eye_l, t.brow_l),
        "eye_l {:?} vs {:?}",
        win.eye_l,
        t.eye_l
    );
    assert!(
        contains(&win.eye_r, t.eye_r) && contains(&win.eye_r, t.brow_r),
        "eye_r {:?} vs {:?}",
        win.eye_r,
        t.eye_r
    );
    assert!(
        contains(&win.nose, t.nose),
        "nose {:?} vs {:?}",
        win.nose,
        t.nose
    );
    assert!(
        contains(&win.mouth, t.mouth),
        "mouth {:?} vs {:?}",
        win.mouth,
        t.mouth
    );
    // Windows are organ windows, not the whole face.
    let de = t.eye_r.0 - t.eye_l.0;
    for r in [win.eye_l, win.eye_r, win.nose, win.mouth] {
        assert!(
            ((r[2] - r[0]) as f32) < max_width_in_de * de,
            "window {r:?} too wide (prior {use_prior})"
        );
    }
    let symmetry = r.symmetry.unwrap_or(0.0);
    assert!(symmetry > 0.5, "symmetry {symmetry}");
}

#[test]
fn empty_scene_has_no_face() {
    let (w, h) = (160u32, 120u32);
    let k = CpuKernels;
    let mut a = Analyzer::new(w, h);
    let rgba: Vec<u8> = (0..w * h)
        .flat_map(|i| [100u8, 120, (i % 200) as u8, 255])
        .collect();
    for i in 0..5 {
        let r = a.process(&k, &rgba, i).record;
        assert!(!r.face && r.head.is_none() && r.windows.is_none(), "{r:?}");
    }
}

/// A smooth textured scene, so that sub-pixel warps are meaningful.
fn scene(w: u32, h: u32) -> Plane {
    let mut p = Plane::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let (xf, yf) = (x as f32, y as f32);
            p.data[(y * w + x) as usize] = 128.0
                + 50.0 * (xf * 0.11).sin() * (yf * 0.07).cos()
                + 30.0 * ((xf + 2.0 * yf) * 0.045).sin();
        }
    }
    p
}

#[test]
fn known_pan_tilt_is_compensated_and_estimated() {
    let (w, h) = (320u32, 240u32);
    let prev = scene(w, h);
    let intr = CameraIntrinsics {
        f: 280.0,
        theta: 0.15,
    };
    let truth = intr.motion(w, h, 0.012, -0.008);
    let cur = simulate_rotation(&prev, &truth);
    // Known angles: the compensated previous frame matches away from the entering border.
    let comp = compensate(&prev, &truth);
    let mut err = 0.0f64;
    let mut n = 0;
    for y in 20..h - 20 {
        for x in 20..w - 20 {
            let i = (y * w + x) as usize;
            err += (comp.data[i] - cur.data[i]).abs() as f64;
            n += 1;
        }
    }
    assert!(
        err / (n as f64) < 0.5,
        "compensated residual {:.3}",
        err / n as f64
    );
    assert!(
        CpuKernels
            .frame_difference(&prev, &cur, &truth, 10.0)
            .count()
            == 0
    );
    // Estimated angles leave ≤ 0.5 px mean residual motion.
    let est = estimate_rotation(&prev, &cur, &intr);
    let res = mean_residual_motion(&truth, &est, w, h);
    assert!(
        res <= 0.5,
        "estimated α={} γ={} (truth {} {}), residual {res} px",
        est.alpha,
        est.gamma,
        truth.alpha,
        truth.gamma
    );
    // A still camera estimates (nearly) zero.
    let still = estimate_rotation(&prev, &prev, &intr);
    assert!(mean_residual_motion(&intr.motion(w, h, 0.0, 0.0), &still, w, h) < 0.05);
}

/// The sample clip's frames (assets/, always present).
fn sample_frames(n: usize) -> Vec<facecall::capture::Frame> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/sample_cap12.y4m");
    let mut src = facecall::capture::open_source(path).expect("sample opens");
    std::iter::from_fn(|| src.next_frame().expect("reads"))
        .take(n)
        .collect()
}

/// Frames a face detector fires on easily and no person is in: stripes, checks and discs that
/// drift, in skin-like colours.
fn patterns(w: u32, h: u32, i: u32) -> Vec<u8> {
    let mut v = Vec::with_capacity((w * h * 4) as usize);
    for y in 0..h {
        for x in 0..w {
            let (xf, yf) = ((x + 3 * i) as f32, y as f32);
            let disc = |cx: f32, cy: f32, r: f32| (xf - cx).powi(2) + (yf - cy).powi(2) < r * r;
            let dark =
                disc(120.0, 100.0, 14.0) || disc(200.0, 100.0, 14.0) || disc(160.0, 170.0, 20.0);
            let check = ((x / 16 + y / 16) % 2) as u8;
            let (r, g, b) = if dark {
                (40, 30, 30)
            } else if (80..240).contains(&x) && (40..220).contains(&y) {
                (210, 160 + 10 * check, 130)
            } else {
                (60 + 120 * check, 90, 200 - 80 * check)
            };
            v.extend([r, g, b, 255]);
        }
    }
    v
}

#[test]
fn the_net_path_runs_only_what_feeds_the_points() {
    let frames = sample_frames(12);
    let (w, h) = (frames[0].width, frames[0].height);
    let k = CpuKernels;
    let mut a = Analyzer::new(w, h);
    let records: Vec<_> = frames
        .iter()
        .enumerate()
        .map(|(i, f)| a.process(&k, &f.rgba, i as u64))
        .collect();
    let faces = records.iter().filter(|r| r.record.face).count();
    assert!(faces >= 11, "face in {faces} of 12 frames");
    let first = records.iter().position(|r| r.record.face).expect("a face");
    assert_eq!(records[first].record.head_source, "detector");
    assert!(records[first + 1..]
        .iter()
        .filter(|r| r.record.face)
        .all(|r| r.record.head_source == "mesh"));
    for r in &records {
        // The thesis stages did not run: their fields are absent, not null.
        let json = serde_json::to_value(&r.record).expect("serialises");
        for field in ["windows", "loc", "symmetry", "motion_head", "camera"] {
            assert!(json.get(field).is_none(), "{field} in {json}");
        }
        assert!(r.head.is_none() && r.loc.is_none());
        assert_eq!(r.times.motion + r.times.skin + r.times.locate, 0.0);
    }
    // The points, the irises and a head box that holds them.
    let r = &records[11].record;
    let head = r.head.expect("head box");
    let pts = &r.points.as_ref().expect("points")["36"];
    let p = (
        pts[0].as_f64().expect("x") as f32,
        pts[1].as_f64().expect("y") as f32,
    );
    assert!(contains(&head, p), "{head:?} misses the eye corner {p:?}");
    assert!(r.iris.is_some(), "no irises");
    // On demand, the thesis stages run beside the net and fill their fields.
    let mut a = Analyzer::new(w, h);
    a.set_thesis_stages(true);
    let last = frames
        .iter()
        .enumerate()
        .map(|(i, f)| a.process(&k, &f.rgba, i as u64))
        .last()
        .expect("frames");
    assert!(last.record.face && last.record.windows.is_some() && last.head.is_some());
    assert!(last.record.camera.is_some() && last.record.loc.is_some());
}

#[test]
fn the_net_decides_there_is_no_face() {
    let k = CpuKernels;
    // Patterns with no one in them: never a face, with or without the thesis stages.
    let (w, h) = (320u32, 240u32);
    for thesis in [false, true] {
        let mut a = Analyzer::new(w, h);
        a.set_thesis_stages(thesis);
        for i in 0..20 {
            let r = a.process(&k, &patterns(w, h, i), i as u64).record;
            assert!(
                !r.face && r.points.is_none(),
                "frame {i} (thesis {thesis}): {r:?}"
            );
        }
    }
    // The person leaves: the face goes with them in the first frame without one.
    let frames = sample_frames(6);
    let (w, h) = (frames[0].width, frames[0].height);
    let mut a = Analyzer::new(w, h);
    for (i, f) in frames.iter().enumerate() {
        a.process(&k, &f.rgba, i as u64);
    }
    let empty: Vec<u8> = (0..w * h)
        .flat_map(|i| [90, 110, (i % 97) as u8 + 60, 255])
        .collect();
    for i in 6..40 {
        let r = a.process(&k, &empty, i).record;
        assert!(!r.face && r.head.is_none(), "frame {i}: {r:?}");
    }
    // And comes back: found again within a quarter of a second (25 fps).
    let back = (0..6).position(|i| a.process(&k, &frames[i].rgba, 40 + i as u64).record.face);
    assert!(
        back.is_some_and(|n| n <= 6),
        "found again after {back:?} frames"
    );
}
