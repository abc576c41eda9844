// Max pooling of the face-mesh network (NHWC, batch 1, VALID windows: the graph refuses SAME
// pooling, so every window lies inside the input). Twin: `cpu::net::kernels::maxpool`. One
// invocation a output value.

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

@compute @workgroup_size(64)
fn maxpool(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = gid.x + gid.y * groups.x * 64u;
    if idx >= p.out_h * p.out_w * p.c {
        return;
    }
    let ch = idx % p.c;
    let m = idx / p.c;
    let oy = m / p.out_w;
    let ox = m % p.out_w;
    var acc = -3.40282347e38;
    var first = true;
    for (var ky = 0u; ky < p.k; ky++) {
        for (var kx = 0u; kx < p.k; kx++) {
            let v = x[((oy * p.stride + ky) * p.in_w + ox * p.stride + kx) * p.c + ch];
            acc = select(max(acc, v), v, first);
            first = false;
        }
    }
    y[idx] = acc;
}
