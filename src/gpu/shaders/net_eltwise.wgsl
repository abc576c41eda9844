// The face-mesh network's per-value operators (NHWC, batch 1), one invocation a output value,
// dispatched as (channel, column, row) so no invocation divides. Twins:
// `cpu::net::kernels::prelu`, the graph's add and channel pad (`cpu::net::graph`). Binding 2
// is PReLU's slopes, add's second operand, and unused by the channel pad.

struct Params {
    // Output channels, columns, rows.
    c: u32,
    w: u32,
    h: u32,
    // Input channels (pad_channels).
    c_in: u32,
    // Zero channels before the input's (pad_channels).
    before: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

fn inside(gid: vec3<u32>) -> bool {
    return gid.x < p.c && gid.y < p.w && gid.z < p.h;
}

fn pixel(gid: vec3<u32>) -> u32 {
    return gid.z * p.w + gid.y;
}

// Negative values times their channel's slope.
@compute @workgroup_size(16, 4, 1)
fn prelu(@builtin(global_invocation_id) gid: vec3<u32>) {
    if !inside(gid) {
        return;
    }
    let i = pixel(gid) * p.c + gid.x;
    let v = a[i];
    y[i] = select(v, v * b[gid.x], v < 0.0);
}

@compute @workgroup_size(16, 4, 1)
fn add(@builtin(global_invocation_id) gid: vec3<u32>) {
    if !inside(gid) {
        return;
    }
    let i = pixel(gid) * p.c + gid.x;
    y[i] = a[i] + b[i];
}

// The input's channels at [before, before + c_in) of each pixel, zeros around them.
@compute @workgroup_size(16, 4, 1)
fn pad_channels(@builtin(global_invocation_id) gid: vec3<u32>) {
    if !inside(gid) {
        return;
    }
    let ch = gid.x;
    let px = pixel(gid);
    var v = 0.0;
    if ch >= p.before && ch < p.before + p.c_in {
        v = a[px * p.c_in + ch - p.before];
    }
    y[px * p.c + ch] = v;
}
