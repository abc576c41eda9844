// Region-growing candidate mask: weighted chessboard distance in YUV (thesis eq. 3.9).
// Twin: gpu/cpu/grow.rs. Only subtraction, abs, one multiply per term and max: every step
// is exactly rounded in f32 with nothing to fuse, so the mask is bit-identical to the twin's.

struct Params {
    width: u32,
    height: u32,
    has_roi: u32,
    _pad0: u32,
    seed: vec4<f32>,
    // xyz: the per-component weights, w: the threshold.
    weights_thr: vec4<f32>,
}

@group(0) @binding(0) var<uniform> prm: Params;
// Three planes back to back: y, u, v.
@group(0) @binding(1) var<storage, read> yuv: array<f32>;
// 0/1 per pixel; a placeholder (never read) when has_roi == 0.
@group(0) @binding(2) var<storage, read> roi: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<u32>;

@compute @workgroup_size(16, 16)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= prm.width || gid.y >= prm.height) {
        return;
    }
    let n = prm.width * prm.height;
    let i = gid.y * prm.width + gid.x;
    var inside = true;
    if (prm.has_roi != 0u) {
        inside = roi[i] != 0u;
    }
    let w = prm.weights_thr;
    let d0 = w.x * abs(yuv[i] - prm.seed.x);
    let d1 = w.y * abs(yuv[n + i] - prm.seed.y);
    let d2 = w.z * abs(yuv[2u * n + i] - prm.seed.z);
    let d = max(max(d0, d1), d2);
    out[i] = select(0u, 1u, inside && d <= w.w);
}
