//! Head tracking and localization on drawn faces with known answers, and camera-rotation
//! compensation with known angles.

mod common;

use common::{draw_face, FaceSpec};
use facecall::analysis::camera::{
    estimate_rotation, mean_residual_motion, simulate_rotation, CameraIntrinsics,
};
use facecall::analysis::head::HeadConfig;
use facecall::analysis::locate::LocateConfig;
use facecall::analysis::Analyzer;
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
    assert!(r.loc.starts_with("blobs"), "{r:?}");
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
    assert!(r.symmetry > 0.5, "symmetry {}", r.symmetry);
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
