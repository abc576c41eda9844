//! The face model (thesis ch. 2, 4): the generic mesh and its feature map, the .fcm file, the
//! global pose, the local adaptation on a rendered face with known deformation (Experiment
//! II), enrollment from video, and the renderer against its CPU twin.

mod require;

mod common;

use std::collections::BTreeMap;

use common::textured_generic;

use facecall::gpu::cpu::CpuKernels;
use facecall::model::adapt::{global, Adapter, EomOrder, Pose, Targets};
use facecall::model::synth::{deform, luma, Expression};
use facecall::model::{FaceMesh, FaceModel, Region};
use facecall::render::{rasterize, MeshDraw};
use glam::{Vec2, Vec3};
use image::{Rgba, RgbaImage};

#[test]
fn generic_mesh_is_refined_where_the_thesis_needs_density() {
    let m = FaceMesh::generic();
    let counts: Vec<_> = Region::TABLE
        .iter()
        .map(|&r| (r.label(), m.region_count(r)))
        .collect();
    println!(
        "{} vertices, {} triangles, {counts:?}",
        m.len(),
        m.triangles.len()
    );
    // The thesis's model: ~190 vertices an eye, ~310 the mouth.
    assert!(m.region_count(Region::EyeLeft) >= 150, "{counts:?}");
    assert!(m.region_count(Region::EyeRight) >= 150, "{counts:?}");
    assert!(m.region_count(Region::Mouth) >= 250, "{counts:?}");
    assert!(m
        .triangles
        .iter()
        .all(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2]));
    assert!(m.oval.len() >= 36);
    // Refinement keeps the surface: every new vertex is the midpoint of the edge it split.
    for (&(a, b), &v) in &m.splits {
        let mid = (m.positions[a as usize] + m.positions[b as usize]) * 0.5;
        assert!(m.positions[v as usize].distance(mid) < 1e-5);
    }
}

#[test]
fn feature_map_follows_the_ibug_layout() {
    let m = FaceMesh::generic();
    let p = |i: usize| m.positions[m.landmarks[i] as usize];
    // Image left to right (model x grows to the image's right), y up.
    assert!(p(36).x < p(39).x && p(39).x < p(42).x && p(42).x < p(45).x);
    assert!(p(17).x < p(21).x && p(22).x < p(26).x);
    assert!(p(48).x < p(51).x && p(51).x < p(54).x);
    assert!(p(19).y > p(37).y, "brows above the eyes");
    assert!(p(37).y > p(41).y, "upper lid above the lower");
    assert!(
        p(33).y < p(39).y && p(51).y < p(33).y,
        "nose between eyes and mouth"
    );
    assert!(p(62).y > p(66).y, "inner upper lip above the inner lower");
    assert!(
        (0..68).all(|i| p(8).y <= p(i).y),
        "the chin point is lowest"
    );
    // Every contour's iBUG points lie on it, in order, ends first and last.
    for c in &m.contours {
        let at: Vec<usize> = c
            .ibug
            .iter()
            .map(|&i| {
                c.vertices
                    .iter()
                    .position(|&v| v == m.landmarks[i])
                    .unwrap_or_else(|| panic!("{}: iBUG {i} not on it", c.name))
            })
            .collect();
        assert!(at.windows(2).all(|w| w[0] < w[1]), "{}: order", c.name);
        assert_eq!(at[0], 0, "{}", c.name);
        assert_eq!(*at.last().unwrap(), c.vertices.len() - 1, "{}", c.name);
    }
    // The fiducial map: mirror pairs symmetric, left before right, brows above eyes above the
    // nose wings above the mouth, the hair line on top.
    use facecall::model::mesh::FIDUCIAL_TO_MEDIAPIPE as F;
    assert_eq!(F.len(), facecall::analysis::templates::FIDUCIALS.len());
    let f = |i: usize| m.positions[F[i] as usize];
    for (a, b) in [
        (0, 5),
        (1, 4),
        (2, 3),
        (6, 9),
        (7, 8),
        (10, 12),
        (11, 13),
        (14, 17),
        (15, 16),
        (18, 19),
        (22, 26),
        (23, 25),
    ] {
        assert!(
            (f(a).x + f(b).x).abs() < 1e-4 && (f(a).y - f(b).y).abs() < 1e-4,
            "{a}/{b} mirror"
        );
        assert!(f(a).x < f(b).x, "{a} left of {b}");
    }
    assert!(f(1).y > f(10).y && f(10).y > f(11).y && f(11).y > f(15).y && f(15).y > f(20).y);
    assert!(f(20).y > f(21).y && (22..27).all(|i| f(i).y > f(1).y));
    // No two neighbours share a colour.
    let colours = m.colouring();
    for &[a, b] in &m.edges {
        assert_ne!(colours[a as usize], colours[b as usize]);
    }
}

#[test]
fn model_file_round_trips_and_rejects_damage() {
    let mut model = FaceModel::generic();
    model.texture = RgbaImage::from_fn(32, 16, |x, y| Rgba([x as u8 * 8, y as u8 * 16, 7, 255]));
    model.source = "test".into();
    let dir = std::env::temp_dir().join(format!("facecall-fcm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.fcm");
    model.save(&path).unwrap();
    let back = FaceModel::load(&path).unwrap();
    assert_eq!(back.positions, model.positions);
    assert_eq!(back.uvs, model.uvs);
    assert_eq!(back.texture, model.texture);
    assert_eq!(back.source, "test");
    let bytes = std::fs::read(&path).unwrap();
    for bad in [
        &bytes[..0],
        &bytes[..10],
        &bytes[..bytes.len() / 2],
        &bytes[..bytes.len() - 1],
        b"FCMODEL1\xff\xff\xff\xff",
        b"not a model at all",
    ] {
        let e = FaceModel::from_bytes(bad).expect_err("damaged file rejected");
        assert!(!format!("{e:#}").contains('\n'), "one-line error: {e:#}");
    }
    let mut flipped = bytes.clone();
    flipped[20] ^= 0x55;
    assert!(FaceModel::from_bytes(&flipped).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn global_pose_is_recovered_from_six_landmarks() {
    let model = FaceModel::generic();
    let truth = Pose {
        angle: 0.08,
        sx: 11.0,
        sy: 12.0,
        sz: 11.5,
        tx: 210.0,
        ty: 160.0,
        centre: [0.0, 2.62, 0.0],
    };
    let lm = |i: usize| model.positions[model.mesh.landmarks[i] as usize];
    let anchor = |f: &dyn Fn(Vec3) -> Vec2| {
        [
            f(lm(36)),
            f(lm(39)),
            f(lm(42)),
            f(lm(45)),
            (f(lm(31)) + f(lm(32))) * 0.5,
            (f(lm(34)) + f(lm(35))) * 0.5,
        ]
    };
    let m = anchor(&|p| p.truncate());
    let i = anchor(&|p| truth.project(p).truncate());
    let pose = global::estimate(&m, &i).expect("pose");
    for p in &model.positions {
        let (a, b) = (pose.project(*p), truth.project(*p));
        assert!(a.truncate().distance(b.truncate()) < 0.3, "{a} vs {b}");
        let back = pose.unproject(a.truncate(), p.z);
        assert!(back.distance(*p) < 1e-3);
    }
    // Degenerate input: coincident points.
    assert!(global::estimate(&m, &[Vec2::ZERO; 6]).is_none());
}

#[test]
fn adaptation_recovers_a_known_deformation() {
    // Thesis Experiment II on a rendered face: 40 frames of the synthetic schedule (a blink,
    // brows up, a smile, the mouth opening, all together, with a little head motion); the
    // fixed vertices are given, the springs place the rest, tracked frame to frame. Both passes
    // lower the spring energy; the fine mesh ends within the thesis's 0.7 px of the true
    // vertices (Table 4.1 "whole face") and well inside the rigid pose's error.
    use facecall::model::synth::{evaluate, Synthesizer};
    let (model, pose, background) = textured_generic();
    let synth = Synthesizer {
        model: &model,
        base: pose,
        background,
        frames: 40,
        renderer: None,
    };
    for order in [EomOrder::Sequential, EomOrder::Coloured] {
        let adapter = Adapter::new(model.clone(), order);
        let mut global = (0f32, 0usize);
        let (errors, stats) = evaluate(&CpuKernels, &synth, &adapter, |_, f, a| {
            let a = a.expect("every frame adapts");
            for i in (0..f.truth.len()).filter(|&i| !adapter.fixed()[i]) {
                global.0 += a.global[i].distance(f.truth[i].truncate());
                global.1 += 1;
                assert!(a.fine[i].is_finite());
            }
            for i in (0..f.truth.len()).filter(|&i| adapter.fixed()[i]) {
                assert!(
                    a.fine[i].distance(f.truth[i].truncate()) < 1e-3,
                    "fixed vertex moved"
                );
            }
            Ok(())
        })
        .expect("runs");
        let table = errors.table();
        let (_, coarse, fine, _) = *table.last().unwrap();
        let g = global.0 / global.1 as f32;
        println!("{order:?}: rigid pose {g:.3} px, coarse {coarse:.3}, fine {fine:.3}");
        for row in &table {
            println!("  {row:?}");
        }
        assert!(stats
            .iter()
            .all(|s| s.energy[1] <= s.energy[0] * 1.0001 && s.energy[2] <= s.energy[1] * 1.0001));
        assert!(fine <= 0.7, "{order:?}: fine error {fine:.3} px");
        assert!(
            fine < 0.6 * g as f64,
            "{order:?}: fine {fine:.3} vs rigid {g:.3}"
        );
        for (label, c, f, _) in &table {
            assert!(
                *f <= *c + 1e-3,
                "{order:?} {label}: fine {f:.3} vs coarse {c:.3}"
            );
        }
    }
}

#[test]
fn a_large_deformation_in_one_frame_is_mostly_recovered() {
    // Every expression at once from the neutral start (no tracking): harder than the thesis's
    // sequence; the springs must still remove most of the rigid pose's error.
    let (model, pose, background) = textured_generic();
    let e = Expression {
        eyes_closed: 0.7,
        brows_up: 0.5,
        smile: 0.6,
        mouth_open: 0.8,
    };
    let truth: Vec<Vec3> = deform(&model, &e)
        .into_iter()
        .map(|p| pose.project(p))
        .collect();
    let img = rasterize(
        &MeshDraw {
            positions: &truth,
            uvs: &model.uvs,
            triangles: &model.mesh.triangles,
        },
        &model.texture,
        &background,
    )
    .image;
    let truth2: Vec<Vec2> = truth.iter().map(|p| p.truncate()).collect();
    let adapter = Adapter::new(model.clone(), EomOrder::Sequential);
    let a = adapter
        .adapt(&CpuKernels, &luma(&img), Targets::Known(&truth2))
        .expect("adapts");
    let free: Vec<usize> = (0..truth2.len()).filter(|&i| !adapter.fixed()[i]).collect();
    let err = |v: &[Vec2]| {
        free.iter().map(|&i| v[i].distance(truth2[i])).sum::<f32>() / free.len() as f32
    };
    let (g, c, f) = (err(&a.global), err(&a.coarse), err(&a.fine));
    println!(
        "one frame: rigid {g:.3} px, coarse {c:.3}, fine {f:.3}; energy {:?}",
        a.stats.energy
    );
    assert!(a.stats.energy[2] < a.stats.energy[0]);
    assert!(f < 0.5 * g, "fine {f:.3} vs rigid {g:.3}");
}

#[test]
fn template_points_become_the_mesh_points() {
    // With template points as targets, the mesh's landmark vertices land exactly on them (so
    // adaptation cannot lose the templates' accuracy), and the vertices between two points of a
    // curve lie between them.
    let (model, pose, background) = textured_generic();
    let truth: Vec<Vec3> = deform(
        &model,
        &Expression {
            smile: 1.0,
            ..Default::default()
        },
    )
    .into_iter()
    .map(|p| pose.project(p))
    .collect();
    let points: BTreeMap<u32, (f32, f32)> = (4..68u32)
        .filter(|i| !(13..17).contains(i) && !(27..31).contains(i))
        .map(|i| {
            let p = truth[model.mesh.landmarks[i as usize] as usize];
            (i, (p.x, p.y))
        })
        .collect();
    let adapter = Adapter::new(model.clone(), EomOrder::Sequential);
    let a = adapter
        .adapt(&CpuKernels, &luma(&background), Targets::Points(&points))
        .expect("adapts");
    let mp = a.mesh_points(&model);
    for (i, p) in &points {
        let q = mp[i];
        assert!(
            (q.0 - p.0).abs() < 1e-3 && (q.1 - p.1).abs() < 1e-3,
            "iBUG {i}"
        );
    }
    // Contour vertices between measured points follow the curve through them: the mean error
    // against the true (smiling) vertex is under a pixel on this ~200 px face.
    let (mut worst, mut sum, mut count) = (0f32, 0f32, 0);
    for c in &model.mesh.contours {
        for &v in &c.vertices {
            let e = a.fine[v as usize].distance(truth[v as usize].truncate());
            worst = worst.max(e);
            sum += e;
            count += 1;
        }
    }
    let mean = sum / count as f32;
    println!("contour vertices from the curves: mean {mean:.2} px, worst {worst:.2} px");
    assert!(mean < 1.0 && worst < 4.0);
}

#[test]
fn renderer_matches_its_cpu_twin() {
    let ctx = match facecall::gpu::GpuContext::new(true) {
        Ok(c) => std::sync::Arc::new(c),
        Err(e) => {
            require::missing(&format!("no software adapter ({e})"));
            return;
        }
    };
    let r = facecall::render::MeshRenderer::new(ctx).expect("render pipeline builds");
    let (model, pose, background) = textured_generic();
    let v: Vec<Vec3> = model.positions.iter().map(|&p| pose.project(p)).collect();
    let draw = MeshDraw {
        positions: &v,
        uvs: &model.uvs,
        triangles: &model.mesh.triangles,
    };
    let gpu = r
        .render(&draw, &model.texture, &background)
        .expect("renders");
    let cpu = rasterize(&draw, &model.texture, &background);
    let (mut covered, mut differ, mut close) = (0, 0, 0);
    for (k, (g, c)) in gpu.coverage.iter().zip(&cpu.coverage).enumerate() {
        covered += *c as usize;
        differ += (g != c) as usize;
        let (x, y) = (k as u32 % 400, k as u32 / 400);
        let (a, b) = (gpu.image.get_pixel(x, y).0, cpu.image.get_pixel(x, y).0);
        close += (0..3).all(|i| a[i].abs_diff(b[i]) <= 3) as usize;
    }
    let n = gpu.coverage.len();
    println!("covered {covered}, coverage differs at {differ}, colour within 3 at {close}/{n}");
    assert!(covered > 20_000, "the face covers the frame's middle");
    assert!(differ * 200 < covered, "coverage edges only");
    assert!(close * 100 >= n * 99);
    // Outside the face the background is untouched.
    assert_eq!(gpu.image.get_pixel(2, 2), background.get_pixel(2, 2));
}

#[test]
fn enrolls_from_the_sample_clip() {
    let clip = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/sample_cap12.y4m");
    let mut src = facecall::capture::open_source(&clip.to_string_lossy()).expect("sample clip");
    let e = facecall::model::enroll::video::enroll_video(&CpuKernels, src.as_mut(), 10)
        .expect("enrolls");
    let g = FaceMesh::generic();
    let d = |p: &[Vec3]| p[g.landmarks[36] as usize].distance(p[g.landmarks[45] as usize]);
    assert!(
        (d(&e.model.positions) - d(&g.positions)).abs() < 1e-3,
        "normalised"
    );
    assert!(e
        .model
        .uvs
        .iter()
        .all(|t| (0.0..=1.0).contains(&t.x) && (0.0..=1.0).contains(&t.y)));
    // Re-adapting the model to its own frame puts its landmark vertices on the points (those
    // the adaptation takes as targets: the upper jaw 0-3 / 13-16 and the nose ridge 27-30 follow
    // the pose).
    let adapter = Adapter::new(e.model.clone(), EomOrder::Sequential);
    let a = adapter
        .adapt(&CpuKernels, &luma(&e.frame), Targets::Points(&e.points))
        .expect("adapts to its own frame");
    let posed = |i: u32| matches!(i, 0..=3 | 13..=16 | 27..=30);
    for (i, p) in e.points.iter().filter(|(&i, _)| !posed(i)) {
        let q = a.mesh_points(&e.model)[i];
        assert!((q.0 - p.0).abs() < 1e-2 && (q.1 - p.1).abs() < 1e-2);
    }
    // A clip with no face: a clear error.
    let dir = std::env::temp_dir().join(format!("facecall-noface-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for i in 0..3 {
        RgbaImage::from_pixel(160, 120, Rgba([40, 40, 40, 255]))
            .save(dir.join(format!("f{i}.png")))
            .unwrap();
    }
    let mut src = facecall::capture::open_source(&dir.to_string_lossy()).expect("folder source");
    let err = facecall::model::enroll::video::enroll_video(&CpuKernels, src.as_mut(), 3)
        .err()
        .expect("no face, no model");
    assert!(format!("{err}").contains("no frontal face"));
    let _ = std::fs::remove_dir_all(&dir);
}
