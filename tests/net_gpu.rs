//! The face-mesh network's WGSL twin (`Kernels::run_net` on `GpuKernels`) against the CPU
//! interpreter, on lavapipe: every operator kind alone on random tensors (so a broken kernel is
//! named), then the shipped network on real crops. Skips where lavapipe is missing, fails
//! there under `FACECALL_REQUIRE_ALL=1`.

mod require;

use std::sync::{Arc, OnceLock};

use facecall::analysis::landmark_net::{crop, FaceMeshNet, Roi, VERTICES};
use facecall::capture::open_source;
use facecall::gpu::cpu::net::Graph;
use facecall::gpu::cpu::CpuKernels;
use facecall::gpu::{GpuContext, GpuKernels, Kernels, Rect};

fn gpu() -> Option<&'static GpuKernels> {
    static GPU: OnceLock<Option<GpuKernels>> = OnceLock::new();
    GPU.get_or_init(|| {
        let ctx = match GpuContext::new(true) {
            Ok(c) => Arc::new(c),
            Err(e) => {
                require::missing(&format!("no software adapter ({e})"));
                return None;
            }
        };
        Some(GpuKernels::new(ctx).expect("pipelines compile on lavapipe"))
    })
    .as_ref()
}

// ---------------------------------------------------------------------------------------------
// One-operator graphs, written as `.fcnet` files the way `tools/face_landmark_to_fcnet.py` does.

/// f16 bits of a value with at most 10 significant bits and a normal exponent (the test's
/// weights are multiples of 1/64 in [-0.5, 0.5]).
fn f16_bits(v: f32) -> u16 {
    if v == 0.0 {
        return 0;
    }
    let sign = if v < 0.0 { 0x8000 } else { 0 };
    let a = v.abs();
    let e = a.log2().floor() as i32;
    let mant = ((a / 2f32.powi(e) - 1.0) * 1024.0).round() as u16;
    sign | (((e + 15) as u16) << 10) | mant
}

struct Rng(u32);

impl Rng {
    fn next(&mut self) -> u32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 17;
        self.0 ^= self.0 << 5;
        self.0
    }

    /// Activations: uniform in [-1, 1).
    fn values(&mut self, n: usize) -> Vec<f32> {
        (0..n)
            .map(|_| (self.next() >> 8) as f32 / (1 << 23) as f32 - 1.0)
            .collect()
    }

    /// Weights: multiples of 1/64 in [-0.5, 0.5), exact in f16.
    fn weights(&mut self, n: usize) -> Vec<f32> {
        (0..n)
            .map(|_| (self.next() % 64) as f32 / 64.0 - 0.5)
            .collect()
    }
}

/// A graph under construction: tensors (shape, weights) and operators as JSON.
#[derive(Default)]
struct Builder {
    tensors: Vec<serde_json::Value>,
    ops: Vec<serde_json::Value>,
    blob: Vec<u16>,
}

impl Builder {
    fn activation(&mut self, h: usize, w: usize, c: usize) -> usize {
        self.tensors
            .push(serde_json::json!({ "shape": [1, h, w, c] }));
        self.tensors.len() - 1
    }

    fn weights(&mut self, shape: &[usize], values: &[f32]) -> usize {
        let off = self.blob.len();
        self.blob.extend(values.iter().map(|&v| f16_bits(v)));
        self.tensors.push(serde_json::json!({
            "shape": shape,
            "data": [off, values.len()],
        }));
        self.tensors.len() - 1
    }

    fn op(&mut self, op: serde_json::Value) {
        self.ops.push(op);
    }

    fn build(&self, input: usize, outputs: &[usize]) -> Graph {
        let header = serde_json::json!({
            "input": input,
            "outputs": outputs,
            "tensors": self.tensors,
            "ops": self.ops,
        })
        .to_string();
        let mut f = b"FCNET001".to_vec();
        f.extend((header.len() as u32).to_le_bytes());
        f.extend(header.as_bytes());
        for h in &self.blob {
            f.extend(h.to_le_bytes());
        }
        Graph::parse(&f).expect("the test graph parses")
    }
}

/// TFLite's output size for one axis.
fn out_size(n: usize, k: usize, stride: usize, same: bool) -> usize {
    if same {
        n.div_ceil(stride)
    } else {
        (n - k) / stride + 1
    }
}

/// Appends a conv (`depthwise` or regular) from tensor `x` of (h, w, ci); its output tensor.
#[allow(clippy::too_many_arguments)]
fn conv(
    b: &mut Builder,
    r: &mut Rng,
    x: usize,
    (h, w, ci): (usize, usize, usize),
    co: usize,
    k: usize,
    stride: usize,
    same: bool,
    depthwise: bool,
) -> (usize, (usize, usize, usize)) {
    let (oh, ow) = (out_size(h, k, stride, same), out_size(w, k, stride, same));
    let (wshape, co) = if depthwise {
        ([1, k, k, ci], ci)
    } else {
        ([co, k, k, ci], co)
    };
    let wt = b.weights(&wshape, &r.weights(wshape.iter().product()));
    let bias = b.weights(&[co], &r.weights(co));
    let y = b.activation(oh, ow, co);
    let kind = if depthwise { "dwconv" } else { "conv" };
    b.op(serde_json::json!({
        "op": kind, "inputs": [x, wt, bias], "output": y, "stride": stride, "same": same,
    }));
    (y, (oh, ow, co))
}

/// Runs `g` on both routes on a random input; the largest difference over every output.
fn compare(what: &str, g: &Graph, r: &mut Rng) -> f32 {
    let k = gpu().expect("checked by the caller");
    let input = r.values(g.input_shape().len());
    let want = CpuKernels.run_net(g, &input).expect("CPU runs");
    let got = k.run_net(g, &input).expect("GPU runs");
    assert_eq!(
        k.fallback_count(),
        0,
        "{what}: the GPU fell back to the CPU"
    );
    assert_eq!(got.len(), want.len(), "{what}: output count");
    let mut worst = 0f32;
    for (o, (a, b)) in got.iter().zip(&want).enumerate() {
        assert_eq!(a.len(), b.len(), "{what}: output {o} length");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            let d = (x - y).abs();
            assert!(
                d <= 1e-4 * (1.0 + y.abs()),
                "{what}: output {o}[{i}] GPU {x} vs CPU {y}"
            );
            worst = worst.max(d);
        }
    }
    eprintln!("{what}: largest difference {worst:.2e}");
    worst
}

#[test]
fn each_operator_matches_its_cpu_kernel() {
    if gpu().is_none() {
        return;
    }
    let mut r = Rng(0x9e37_79b9);
    // Regular convolutions: the network's 3x3/2 SAME stem, its 1x1 blocks, its 3x3/3 VALID
    // heads, and odd sizes, channel counts off the shader's 4-input / 8-output tiles, a 5x5.
    // (h, w, in, out, k, stride, same)
    for (h, w, ci, co, k, s, same) in [
        (13, 11, 3, 16, 3, 2, true),
        (9, 9, 16, 32, 1, 1, false),
        (7, 5, 6, 5, 1, 1, true),
        (3, 3, 32, 1404, 3, 3, false),
        (3, 3, 32, 1, 3, 3, false),
        (10, 7, 5, 9, 5, 2, true),
        (8, 8, 4, 12, 3, 1, true),
        (6, 6, 8, 8, 1, 2, false),
    ] {
        let mut b = Builder::default();
        let x = b.activation(h, w, ci);
        let (y, _) = conv(&mut b, &mut r, x, (h, w, ci), co, k, s, same, false);
        let g = b.build(x, &[y]);
        compare(
            &format!("conv {h}x{w}x{ci} -> {co}, {k}x{k}/{s} same={same}"),
            &g,
            &mut r,
        );
    }
    // Depthwise: the network's 3x3/1 and 3x3/2 SAME, a VALID 3x3 and a 5x5, odd channels.
    for (h, w, c, k, s, same) in [
        (12, 12, 16, 3, 1, true),
        (11, 9, 32, 3, 2, true),
        (7, 6, 5, 3, 1, false),
        (9, 9, 3, 5, 2, true),
    ] {
        let mut b = Builder::default();
        let x = b.activation(h, w, c);
        let (y, _) = conv(&mut b, &mut r, x, (h, w, c), c, k, s, same, true);
        let g = b.build(x, &[y]);
        compare(
            &format!("dwconv {h}x{w}x{c}, {k}x{k}/{s} same={same}"),
            &g,
            &mut r,
        );
    }
    // PReLU alone (after a depthwise conv, which the graph does not fuse it into).
    {
        let mut b = Builder::default();
        let x = b.activation(6, 5, 12);
        let (d, _) = conv(&mut b, &mut r, x, (6, 5, 12), 12, 3, 1, true, true);
        let alpha = b.weights(&[1, 1, 12], &r.weights(12));
        let y = b.activation(6, 5, 12);
        b.op(serde_json::json!({ "op": "prelu", "inputs": [d, alpha], "output": y }));
        compare("prelu", &b.build(x, &[y]), &mut r);
    }
    // Add alone, and of a tensor with itself.
    {
        let mut b = Builder::default();
        let x = b.activation(5, 7, 6);
        let (d, _) = conv(&mut b, &mut r, x, (5, 7, 6), 6, 3, 1, true, true);
        let y = b.activation(5, 7, 6);
        b.op(serde_json::json!({ "op": "add", "inputs": [d, x], "output": y }));
        let z = b.activation(5, 7, 6);
        b.op(serde_json::json!({ "op": "add", "inputs": [y, y], "output": z }));
        compare("add", &b.build(x, &[z]), &mut r);
    }
    // Max pool: the network's 2x2/2, a 3x3/2 over an odd size.
    for (h, w, c, k, s) in [(8, 8, 16, 2, 2), (9, 7, 5, 3, 2)] {
        let mut b = Builder::default();
        let x = b.activation(h, w, c);
        let (oh, ow) = (out_size(h, k, s, false), out_size(w, k, s, false));
        let y = b.activation(oh, ow, c);
        b.op(serde_json::json!({
            "op": "maxpool", "inputs": [x], "output": y, "stride": s, "size": k, "same": false,
        }));
        compare(
            &format!("maxpool {h}x{w}x{c}, {k}x{k}/{s}"),
            &b.build(x, &[y]),
            &mut r,
        );
    }
    // Channel pad: the network's (zeros after), and zeros on both sides.
    for (before, after) in [(0, 16), (3, 5)] {
        let mut b = Builder::default();
        let x = b.activation(4, 6, 16);
        let y = b.activation(4, 6, 16 + before + after);
        b.op(serde_json::json!({
            "op": "pad", "inputs": [x], "output": y,
            "pads": [[0, 0], [0, 0], [0, 0], [before, after]],
        }));
        compare(
            &format!("pad channels +{before}/+{after}"),
            &b.build(x, &[y]),
            &mut r,
        );
    }
    // The fused chains: conv -> add(residual) -> PReLU, conv -> PReLU, conv -> add; the
    // widening block (max pool + channel pad as the residual); two outputs.
    {
        let mut b = Builder::default();
        let x = b.activation(10, 10, 8);
        let (d, _) = conv(&mut b, &mut r, x, (10, 10, 8), 8, 3, 1, true, true);
        let (c1, _) = conv(&mut b, &mut r, d, (10, 10, 8), 8, 1, 1, false, false);
        let s1 = b.activation(10, 10, 8);
        b.op(serde_json::json!({ "op": "add", "inputs": [c1, x], "output": s1 }));
        let a1 = b.weights(&[1, 1, 8], &r.weights(8));
        let p1 = b.activation(10, 10, 8);
        b.op(serde_json::json!({ "op": "prelu", "inputs": [s1, a1], "output": p1 }));
        // Widening: depthwise /2 then 1x1 to 16, residual max pool + pad.
        let (d2, _) = conv(&mut b, &mut r, p1, (10, 10, 8), 8, 3, 2, true, true);
        let (c2, _) = conv(&mut b, &mut r, d2, (5, 5, 8), 16, 1, 1, false, false);
        let mp = b.activation(5, 5, 8);
        b.op(serde_json::json!({
            "op": "maxpool", "inputs": [p1], "output": mp, "stride": 2, "size": 2, "same": false,
        }));
        let pd = b.activation(5, 5, 16);
        b.op(serde_json::json!({
            "op": "pad", "inputs": [mp], "output": pd,
            "pads": [[0, 0], [0, 0], [0, 0], [0, 8]],
        }));
        let s2 = b.activation(5, 5, 16);
        b.op(serde_json::json!({ "op": "add", "inputs": [c2, pd], "output": s2 }));
        // conv -> PReLU, and a plain conv -> add as a second output.
        let (c3, _) = conv(&mut b, &mut r, s2, (5, 5, 16), 16, 1, 1, false, false);
        let a3 = b.weights(&[1, 1, 16], &r.weights(16));
        let p3 = b.activation(5, 5, 16);
        b.op(serde_json::json!({ "op": "prelu", "inputs": [c3, a3], "output": p3 }));
        let (c4, _) = conv(&mut b, &mut r, p3, (5, 5, 16), 16, 1, 1, false, false);
        let s4 = b.activation(5, 5, 16);
        b.op(serde_json::json!({ "op": "add", "inputs": [s2, c4], "output": s4 }));
        let (head, _) = conv(&mut b, &mut r, p3, (5, 5, 16), 3, 5, 5, false, false);
        compare("fused blocks", &b.build(x, &[s4, head]), &mut r);
    }
}

// ---------------------------------------------------------------------------------------------
// The shipped network on real crops.

/// Crops as tracking takes them on real frames: each frame's crop from the previous frame's
/// points (the CPU fit), starting from the sample clip's known head box, or from the middle
/// of the first shared clip (`../shared/data`, where it exists).
fn real_crops() -> Vec<Vec<f32>> {
    let root = env!("CARGO_MANIFEST_DIR");
    let sample = format!("{root}/assets/sample_cap12.y4m");
    let mut clips = vec![(
        sample,
        Some(Roi::from_box(&Rect::new(170, 110, 260, 210), 0.0)),
    )];
    let shared = std::path::Path::new(root).join("../shared/data/clips");
    let mut extra: Vec<_> = std::fs::read_dir(&shared)
        .map(|d| {
            d.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "y4m"))
                .collect()
        })
        .unwrap_or_default();
    extra.sort();
    if let Some(p) = extra.first() {
        clips.push((p.display().to_string(), None));
    }
    let net = FaceMeshNet::embedded().expect("the shipped network loads");
    let mut crops = Vec::new();
    for (path, start) in clips {
        let mut src = open_source(&path).expect("clip opens");
        let mut roi = start;
        for _ in 0..3 {
            let Some(f) = src.next_frame().expect("reads") else {
                break;
            };
            let r = roi.unwrap_or(Roi {
                cx: f.width as f32 / 2.0,
                cy: f.height as f32 / 2.0,
                size: f.height as f32 * 0.7,
                angle: 0.0,
            });
            crops.push(crop(&f.rgba, f.width, f.height, &r));
            let fit = net
                .fit(&CpuKernels, &f.rgba, f.width, f.height, &r)
                .expect("fits");
            if fit.presence > 0.5 {
                roi = Some(Roi::from_points(&fit.vertices));
            }
        }
    }
    crops
}

#[test]
fn gpu_net_matches_the_interpreter_on_real_crops() {
    let Some(k) = gpu() else {
        return;
    };
    let net = FaceMeshNet::embedded().expect("the shipped network loads");
    let crops = real_crops();
    assert!(crops.len() >= 4, "{} crops", crops.len());
    let mut worst = 0f32;
    for (i, input) in crops.iter().enumerate() {
        let (want, want_logit) = net.infer(&CpuKernels, input).expect("CPU runs");
        let (got, logit) = net.infer(k, input).expect("GPU runs");
        assert_eq!(k.fallback_count(), 0, "the GPU fell back to the CPU");
        assert_eq!(got.len(), 3 * VERTICES);
        // x, y and z of the 468 vertices, all in crop pixels.
        let d = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let presence = |l: f32| 1.0 / (1.0 + (-l).exp());
        eprintln!(
            "crop {i}: largest landmark difference {d:.4} px, logit {logit:.4} vs {want_logit:.4}"
        );
        assert!(d < 0.05, "crop {i}: landmarks differ by {d} crop px");
        assert!(
            (logit - want_logit).abs() < 0.01
                && (presence(logit) - presence(want_logit)).abs() < 1e-3,
            "crop {i}: presence logit GPU {logit} vs CPU {want_logit}"
        );
        worst = worst.max(d);
    }
    eprintln!(
        "{} crops: largest landmark difference {worst:.4} crop px",
        crops.len()
    );
}

/// The routed kernels time the net on both routes and settle on one (on lavapipe, the CPU
/// interpreter's); whichever answers, the result is the interpreter's.
#[test]
fn routed_net_settles_on_the_faster_route() {
    let Some(k) = gpu() else {
        return;
    };
    let Ok(ctx) = GpuContext::new(true) else {
        return;
    };
    let routed =
        facecall::gpu::RoutedKernels::new(GpuKernels::new(Arc::new(ctx)).expect("compiles"));
    let net = FaceMeshNet::embedded().expect("the shipped network loads");
    let input = crop(
        &vec![128u8; 64 * 48 * 4],
        64,
        48,
        &Roi {
            cx: 32.0,
            cy: 24.0,
            size: 40.0,
            angle: 0.0,
        },
    );
    let (want, _) = net.infer(&CpuKernels, &input).expect("CPU runs");
    for _ in 0..2 * facecall::gpu::routed::TRIALS {
        let (got, _) = net.infer(&routed, &input).expect("routed runs");
        let d = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(d < 0.05, "routed result differs by {d} px");
    }
    let trial = routed
        .routing()
        .get("face_mesh_net")
        .cloned()
        .expect("the net was timed");
    assert!(trial.chosen.is_some(), "still measuring after {:?}", trial);
    // lavapipe is a CPU-type adapter: the net is not tried there, and the CPU's time is shown.
    let software = routed.gpu().context().adapter_info.device_type == wgpu::DeviceType::Cpu;
    if software {
        assert!(trial.by_adapter && trial.gpu_ms.is_empty(), "{trial:?}");
        assert_eq!(trial.chosen, Some(facecall::gpu::routed::Route::Cpu));
        assert_eq!(
            trial.cpu_ms.len(),
            facecall::gpu::routed::TRIALS,
            "{trial:?}"
        );
    } else {
        assert_eq!(
            trial.gpu_ms.len(),
            facecall::gpu::routed::TRIALS,
            "{trial:?}"
        );
    }
    eprintln!("{}", routed.describe_routing());
    assert_eq!(routed.gpu().fallback_count(), 0);
    assert_eq!(k.fallback_count(), 0);
}
