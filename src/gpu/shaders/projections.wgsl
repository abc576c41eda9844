// Integral projections over a window (thesis eqs. 3.22-3.23). Twin: gpu/cpu/projections.rs,
// which sums in f64. One invocation per row and per column; each sums sequentially with
// Kahan compensation so an f32 sum over a 1280-pixel line stays within a few ulps of the f64
// reference instead of drifting by O(n eps).

struct Params {
    width: u32,
    height: u32,
    // The window, already clamped to the image and non-empty.
    left: u32,
    top: u32,
    win_width: u32,
    win_height: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
// win_height row sums, then win_width column sums.
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let j = gid.x;
    if (j >= prm.win_height) {
        return;
    }
    let base = (prm.top + j) * prm.width + prm.left;
    var sum = 0.0;
    var comp = 0.0;
    for (var x = 0u; x < prm.win_width; x = x + 1u) {
        let v = src[base + x] - comp;
        let t = sum + v;
        comp = (t - sum) - v;
        sum = t;
    }
    out[j] = sum;
}

@compute @workgroup_size(64)
fn cols(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= prm.win_width) {
        return;
    }
    var sum = 0.0;
    var comp = 0.0;
    for (var y = 0u; y < prm.win_height; y = y + 1u) {
        let v = src[(prm.top + y) * prm.width + prm.left + i] - comp;
        let t = sum + v;
        comp = (t - sum) - v;
        sum = t;
    }
    out[prm.win_height + i] = sum;
}
