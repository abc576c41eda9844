// Depthwise 2-D convolution of the face-mesh network (NHWC, batch 1): each channel convolved
// with its own k x k kernel, zero padding as the TFLite op says. Twin:
// `cpu::net::kernels::dwconv`. Weights are [ky][kx][c].
//
// One invocation computes 4 channels x 4 neighbouring columns of one row, dispatched as
// (channel quad, column quad, row) so nothing divides: a software adapter pays per
// invocation (lavapipe ran one output an invocation 15x slower than this), and each tap's
// four weights serve four columns.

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

// Four channels of one pixel from `at` on (channels past c repeat the last; they are not
// stored). One function a binding: WGSL passes no storage pointers.
fn channels(ch0: u32) -> vec4<u32> {
    return min(vec4<u32>(ch0) + vec4<u32>(0u, 1u, 2u, 3u), vec4<u32>(p.c - 1u));
}

fn load_x(at: u32, ch: vec4<u32>) -> vec4<f32> {
    return vec4<f32>(x[at + ch.x], x[at + ch.y], x[at + ch.z], x[at + ch.w]);
}

fn load_w(at: u32, ch: vec4<u32>) -> vec4<f32> {
    return vec4<f32>(w[at + ch.x], w[at + ch.y], w[at + ch.z], w[at + ch.w]);
}

@compute @workgroup_size(8, 8, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let ch0 = gid.x * 4u;
    let ox0 = gid.y * 4u;
    let oy = gid.z;
    if ch0 >= p.c || ox0 >= p.out_w || oy >= p.out_h {
        return;
    }
    let ch = channels(ch0);
    let b = vec4<f32>(bias[ch.x], bias[ch.y], bias[ch.z], bias[ch.w]);
    var acc = array<vec4<f32>, 4>(b, b, b, b);
    for (var ky = 0u; ky < p.k; ky++) {
        let iy = i32(oy * p.stride + ky) - i32(p.pad_y);
        if iy < 0 || iy >= i32(p.in_h) {
            continue;
        }
        let row = u32(iy) * p.in_w;
        for (var kx = 0u; kx < p.k; kx++) {
            let wt = load_w((ky * p.k + kx) * p.c, ch);
            for (var i = 0u; i < 4u; i++) {
                let ix = i32((ox0 + i) * p.stride + kx) - i32(p.pad_x);
                let inside = ix >= 0 && ix < i32(p.in_w);
                let v = load_x((row + u32(clamp(ix, 0, i32(p.in_w) - 1))) * p.c, ch);
                acc[i] += select(vec4<f32>(0.0), v * wt, inside);
            }
        }
    }
    for (var i = 0u; i < 4u; i++) {
        let ox = ox0 + i;
        if ox >= p.out_w {
            break;
        }
        let at = (oy * p.out_w + ox) * p.c;
        for (var j = 0u; j < 4u; j++) {
            if ch0 + j < p.c {
                y[at + ch0 + j] = acc[i][j];
            }
        }
    }
}
