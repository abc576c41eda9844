// Max pooling of the face-mesh network (NHWC, batch 1, VALID windows: the graph refuses SAME
// pooling, so every window lies inside the input). Twin: `cpu::net::kernels::maxpool`. One
// invocation a output value, dispatched as (channel, column, row) like `net_depthwise.wgsl`.

struct Params {
    in_w: u32,
    c: u32,
    out_h: u32,
    out_w: u32,
    k: u32,
    stride: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(16, 4, 1)
fn maxpool(@builtin(global_invocation_id) gid: vec3<u32>) {
    let ch = gid.x;
    let ox = gid.y;
    let oy = gid.z;
    if ch >= p.c || ox >= p.out_w || oy >= p.out_h {
        return;
    }
    let at = (oy * p.stride * p.in_w + ox * p.stride) * p.c + ch;
    var acc = x[at];
    for (var ky = 0u; ky < p.k; ky++) {
        for (var kx = 0u; kx < p.k; kx++) {
            acc = max(acc, x[at + (ky * p.in_w + kx) * p.c]);
        }
    }
    y[(oy * p.out_w + ox) * p.c + ch] = acc;
}
