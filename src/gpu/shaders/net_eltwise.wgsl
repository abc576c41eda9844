// The face-mesh network's per-value operators (NHWC, batch 1), one invocation a output value.
// Twins: `cpu::net::kernels::prelu`, the graph's add and channel pad (`cpu::net::graph`).
// Binding 2 is PReLU's slopes, add's second operand, and unused by the channel pad.

struct Params {
    // Output values.
    n: u32,
    // Output channels.
    c: u32,
    // Input channels (pad_channels).
    c_in: u32,
    // Zero channels before the input's (pad_channels).
    before: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

fn index(gid: vec3<u32>, groups: vec3<u32>) -> u32 {
    return gid.x + gid.y * groups.x * 64u;
}

// Negative values times their channel's slope.
@compute @workgroup_size(64)
fn prelu(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = index(gid, groups);
    if i >= p.n {
        return;
    }
    let v = a[i];
    y[i] = select(v, v * b[i % p.c], v < 0.0);
}

@compute @workgroup_size(64)
fn add(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = index(gid, groups);
    if i >= p.n {
        return;
    }
    y[i] = a[i] + b[i];
}

// The input's channels at [before, before + c_in) of each pixel, zeros around them.
@compute @workgroup_size(64)
fn pad_channels(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = index(gid, groups);
    if i >= p.n {
        return;
    }
    let ch = i % p.c;
    let px = i / p.c;
    var v = 0.0;
    if ch >= p.before && ch < p.before + p.c_in {
        v = a[px * p.c_in + ch - p.before];
    }
    y[i] = v;
}
