// Depthwise 2-D convolution of the face-mesh network (NHWC, batch 1): each channel convolved
// with its own k x k kernel, zero padding as the TFLite op says. Twin:
// `cpu::net::kernels::dwconv`. One invocation a output value: neighbouring invocations read
// neighbouring channels of one pixel, so every load is contiguous across the workgroup.
// Weights are [ky][kx][c].

struct Params {
    in_h: u32,
    in_w: u32,
    c: u32,
    out_h: u32,
    out_w: u32,
    k: u32,
    stride: u32,
    pad_y: u32,
    pad_x: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = gid.x + gid.y * groups.x * 64u;
    if idx >= p.out_h * p.out_w * p.c {
        return;
    }
    let ch = idx % p.c;
    let m = idx / p.c;
    let oy = m / p.out_w;
    let ox = m % p.out_w;
    var acc = bias[ch];
    for (var ky = 0u; ky < p.k; ky++) {
        let iy = i32(oy * p.stride + ky) - i32(p.pad_y);
        if iy < 0 || iy >= i32(p.in_h) {
            continue;
        }
        for (var kx = 0u; kx < p.k; kx++) {
            let ix = i32(ox * p.stride + kx) - i32(p.pad_x);
            if ix < 0 || ix >= i32(p.in_w) {
                continue;
            }
            let v = x[(u32(iy) * p.in_w + u32(ix)) * p.c + ch];
            acc = fma(v, w[(ky * p.k + kx) * p.c + ch], acc);
        }
    }
    y[idx] = acc;
}
