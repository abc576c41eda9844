//! Per-stage time of the analysis (head tracking through the templates' fiducials) at 640×480 on the CPU references and on the GPU kernels
//! (lavapipe here, a real adapter where one exists): `cargo bench --bench stages`.
//! Compare the two columns of one run; absolute times drift on shared machines.

#[path = "../tests/common/mod.rs"]
mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use facecall::analysis::Analyzer;
use facecall::gpu::cpu::CpuKernels;
use facecall::gpu::dispatch::GpuKernels;
use facecall::gpu::{CameraMotion, GrowParams, Kernels, Mask, Rect, RoutedKernels};
use std::sync::Arc;

/// The CPU twins, every kernel on the GPU, and the routed split the CLI uses by default.
fn backends() -> Vec<(&'static str, Box<dyn Kernels>)> {
    let mut v: Vec<(&'static str, Box<dyn Kernels>)> = vec![("cpu", Box::new(CpuKernels))];
    let software = std::env::var("FACECALL_BENCH_HARDWARE").is_err();
    let gpu = || -> Option<GpuKernels> {
        let ctx = facecall::gpu::context::GpuContext::new(software)
            .map_err(|e| eprintln!("no GPU adapter: {e}"))
            .ok()?;
        GpuKernels::new(Arc::new(ctx))
            .map_err(|e| eprintln!("no GPU kernels: {e}"))
            .ok()
    };
    if let Some(g) = gpu() {
        v.push(("gpu", Box::new(g)));
    }
    if let Some(g) = gpu() {
        v.push(("routed", Box::new(RoutedKernels::new(g))));
    }
    v
}

/// The drawn test face at 640×480, centred.
fn drawn_face() -> (u32, u32, Vec<u8>) {
    let (w, h) = (640u32, 480u32);
    let spec = common::FaceSpec {
        cx: 320.0,
        cy: 240.0,
        rx: 95.0,
    };
    (w, h, common::draw_face(w, h, &spec, 1).0)
}

fn stages(c: &mut Criterion) {
    let (w, h, rgba) = drawn_face();
    let spec2 = common::FaceSpec {
        cx: 324.0,
        cy: 241.0,
        rx: 95.0,
    };
    let (rgba2, _) = common::draw_face(w, h, &spec2, 2);
    for (name, k) in backends() {
        let planes = k.color_planes(&rgba, w, h);
        let planes2 = k.color_planes(&rgba2, w, h);
        let cam = CameraMotion {
            f: 550.0,
            theta: 0.0,
            alpha: 0.004,
            gamma: -0.002,
            cx: 319.5,
            cy: 239.5,
        };
        let diff = k.frame_difference(&planes.y, &planes2.y, &cam, 12.0);
        let mut blobs = Mask::new(w, h);
        for (d, &y) in blobs.data.iter_mut().zip(&planes.y.data) {
            *d = (y < 90.0) as u8;
        }
        let mut g = c.benchmark_group(format!("640x480/{name}"));
        g.sample_size(10);
        // Per kernel at 640×480 the routed split is the GPU: only the whole frame differs.
        if name != "routed" {
            g.bench_function("color_planes", |b| b.iter(|| k.color_planes(&rgba, w, h)));
            g.bench_function("gaussian_sigma1", |b| {
                b.iter(|| k.gaussian_blur(&planes.y, 1.0))
            });
            g.bench_function("sobel", |b| b.iter(|| k.sobel_magnitude(&planes.y)));
            g.bench_function("frame_difference", |b| {
                b.iter(|| k.frame_difference(&planes.y, &planes2.y, &cam, 12.0))
            });
            g.bench_function("open_9x9", |b| b.iter(|| k.open(&diff, 9)));
            g.bench_function("median_3x3", |b| b.iter(|| k.median(&planes.y, 3)));
            g.bench_function("label_components", |b| {
                b.iter(|| k.label_components(&blobs, true))
            });
            let gp = GrowParams {
                seed: [200.0, 110.0, 150.0],
                weights: [0.25, 1.0, 1.0],
                threshold: 15.0,
            };
            g.bench_function("grow_mask", |b| b.iter(|| k.grow_mask(&planes, &gp, None)));
            g.bench_function("projections", |b| {
                b.iter(|| k.integral_projections(&planes.y, Rect::new(200, 150, 440, 330)))
            });
            // One Hough of an eye window and one batch of the lid edge epoch: 729 candidates
            // (3^6) of ~160 boundary probes, over a 4-layer 240x280 face crop.
            let radii = facecall::gpu::HoughRadii {
                r_min: 4.0,
                r_step: 0.75,
                count: 10,
            };
            g.bench_function("hough_eye_window", |b| {
                b.iter(|| k.hough_circles(&planes.y, Rect::new(250, 180, 330, 240), radii, 40.0))
            });
            let crop: Vec<facecall::gpu::Plane> = (0..4)
                .map(|_| {
                    facecall::gpu::Plane::from_vec(240, 280, planes.y.data[..240 * 280].to_vec())
                })
                .collect();
            let refs: Vec<&facecall::gpu::Plane> = crop.iter().collect();
            if let Some(fields) = facecall::gpu::FieldStack::from_planes(&refs) {
                let mut batch = facecall::gpu::ProbeBatch::new(2);
                for c in 0..729 {
                    for i in 0..160 {
                        let t = i as f32 / 160.0;
                        batch.push(
                            60.0 + 40.0 * t + (c % 9) as f32 * 0.3,
                            90.0 + 8.0 * (t * std::f32::consts::TAU).sin(),
                            3,
                            (i % 2) as u32,
                        );
                    }
                    batch.end_candidate();
                }
                g.bench_function("score_probes_729x160", |b| {
                    b.iter(|| k.score_probes(&fields, &batch))
                });
            }
        }
        // The drawn face is not found by the cascade, so this runs the full detector search (three
        // passes) and the skin-head path every frame.
        g.bench_function("analyze_frame_drawn", |b| {
            let mut a = Analyzer::new(w, h);
            let mut i = 0u64;
            b.iter(|| {
                i += 1;
                a.process(
                    k.as_ref(),
                    if i.is_multiple_of(2) { &rgba } else { &rgba2 },
                    i,
                )
            })
        });
        // A real webcam clip (640×360) where the detector finds the face and tracks it.
        let clip = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/data/clips/single_face_640x360.y4m");
        if let Ok(mut src) = facecall::capture::open_source(&clip.to_string_lossy()) {
            let frames: Vec<_> = std::iter::from_fn(|| src.next_frame().ok().flatten())
                .take(8)
                .collect();
            if let Some(f0) = frames.first() {
                let (fw, fh) = (f0.width, f0.height);
                g.bench_function("analyze_frame_webcam_640x360", |b| {
                    let mut a = Analyzer::new(fw, fh);
                    let mut i = 0usize;
                    b.iter(|| {
                        i += 1;
                        a.process(k.as_ref(), &frames[i % frames.len()].rgba, i as u64)
                    })
                });
            }
        } else {
            eprintln!("skipping the webcam-clip bench: ../shared/data is absent");
        }
        g.finish();
    }
}

/// The face-mesh network on one 192×192 crop: the CPU interpreter (this thread) and the WGSL
/// twin (lavapipe here, a real adapter with `FACECALL_BENCH_HARDWARE`), so one run gives
/// their ratio; and the crop's resampling.
fn face_mesh_net(c: &mut Criterion) {
    use facecall::analysis::landmark_net::{crop, FaceMeshNet, Roi, INPUT};
    let Ok(net) = FaceMeshNet::embedded() else {
        return;
    };
    let input: Vec<f32> = (0..INPUT * INPUT * 3)
        .map(|i| ((i * 37) % 255) as f32 / 255.0)
        .collect();
    let (w, h, rgba) = drawn_face();
    let roi = Roi {
        cx: 320.0,
        cy: 240.0,
        size: 300.0,
        angle: 0.1,
    };
    let mut g = c.benchmark_group("face_mesh_net");
    g.bench_function("infer", |b| b.iter(|| net.infer(&CpuKernels, &input)));
    let software = std::env::var("FACECALL_BENCH_HARDWARE").is_err();
    match facecall::gpu::context::GpuContext::new(software)
        .map_err(|e| e.to_string())
        .and_then(|ctx| GpuKernels::new(Arc::new(ctx)).map_err(|e| e.to_string()))
    {
        Ok(gpu) => {
            g.bench_function("infer_gpu", |b| b.iter(|| net.infer(&gpu, &input)));
            if gpu.fallback_count() > 0 {
                eprintln!("face_mesh_net/infer_gpu: the GPU fell back to the CPU interpreter");
            }
        }
        Err(e) => eprintln!("skipping face_mesh_net/infer_gpu: {e}"),
    }
    g.bench_function("crop", |b| b.iter(|| crop(&rgba, w, h, &roi)));
    g.finish();
}

criterion_group!(benches, face_mesh_net, stages);
criterion_main!(benches);
