// A regular 2-D convolution of the face-mesh network (NHWC, batch 1), with the graph's fused
// epilogue: + residual, then PReLU, each when its flag is set. Twin: `cpu::net::kernels::
// conv_acc` with `add_bias` and `prelu` (the CPU sums bias + residual first, then the taps:
// only the rounding differs).
//
// Register tiling: one invocation computes PX = 4 output pixels x 8 output channels, so each
// weight vec4 it loads serves four pixels and each input value eight channels. The 1x1
// stride-1 convolutions (95 % of the network's work) read their input directly, four input
// channels at a time; every other kernel size or stride goes through the tap loop.
//
// Weights are [tap][in][out_pad] with out_pad the output channels rounded up to 8 (zeros
// past out_c), bias and slopes padded the same way, so the vec4 loads need no tests.

struct Params {
    in_h: u32,
    in_w: u32,
    in_c: u32,
    out_h: u32,
    out_w: u32,
    out_c: u32,
    k: u32,
    stride: u32,
    pad_y: u32,
    pad_x: u32,
    // bit 0: add the residual, bit 1: PReLU.
    flags: u32,
    // out_pad / 8.
    oc_blocks: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> alpha: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> res: array<f32>;
@group(0) @binding(6) var<storage, read_write> y: array<f32>;

const PX: u32 = 4u;

fn store(m: u32, c0: u32, v_in: vec4<f32>, ab: u32) {
    var v = v_in;
    if (p.flags & 2u) != 0u {
        let a = alpha[ab];
        v = select(v, v * a, v < vec4<f32>(0.0));
    }
    for (var j = 0u; j < 4u; j++) {
        let c = c0 + j;
        if c < p.out_c {
            y[m * p.out_c + c] = v[j];
        }
    }
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = gid.x + gid.y * groups.x * 64u;
    // Neighbouring invocations take neighbouring channel blocks of the same pixels: their
    // weight loads are contiguous, their input loads the same addresses.
    let ob = idx % p.oc_blocks;
    let pb = idx / p.oc_blocks;
    let pixels = p.out_h * p.out_w;
    let m0 = pb * PX;
    if m0 >= pixels {
        return;
    }
    let row = p.oc_blocks * 2u;
    let wb = ob * 2u;
    var ms: array<u32, 4>;
    var acc: array<vec4<f32>, 8>;
    for (var i = 0u; i < PX; i++) {
        // Past the last pixel the tile repeats it; those lanes are not stored.
        ms[i] = min(m0 + i, pixels - 1u);
        acc[2u * i] = bias[wb];
        acc[2u * i + 1u] = bias[wb + 1u];
    }
    let cin = p.in_c;
    if p.k == 1u && p.stride == 1u && p.pad_y == 0u && p.pad_x == 0u && p.in_h == p.out_h && p.in_w == p.out_w {
        var ic = 0u;
        for (; ic + 4u <= cin; ic += 4u) {
            let wr = ic * row + wb;
            let w00 = w[wr];
            let w01 = w[wr + 1u];
            let w10 = w[wr + row];
            let w11 = w[wr + row + 1u];
            let w20 = w[wr + 2u * row];
            let w21 = w[wr + 2u * row + 1u];
            let w30 = w[wr + 3u * row];
            let w31 = w[wr + 3u * row + 1u];
            for (var i = 0u; i < PX; i++) {
                let base = ms[i] * cin + ic;
                let v = vec4<f32>(x[base], x[base + 1u], x[base + 2u], x[base + 3u]);
                acc[2u * i] += v.x * w00 + v.y * w10 + v.z * w20 + v.w * w30;
                acc[2u * i + 1u] += v.x * w01 + v.y * w11 + v.z * w21 + v.w * w31;
            }
        }
        for (; ic < cin; ic++) {
            let wr = ic * row + wb;
            let w0 = w[wr];
            let w1 = w[wr + 1u];
            for (var i = 0u; i < PX; i++) {
                let v = x[ms[i] * cin + ic];
                acc[2u * i] += v * w0;
                acc[2u * i + 1u] += v * w1;
            }
        }
    } else {
        // Each pixel's top-left tap; divided once, not once a tap.
        var y0: array<i32, 4>;
        var x0: array<i32, 4>;
        for (var i = 0u; i < PX; i++) {
            let oy = ms[i] / p.out_w;
            y0[i] = i32(oy * p.stride) - i32(p.pad_y);
            x0[i] = i32((ms[i] - oy * p.out_w) * p.stride) - i32(p.pad_x);
        }
        for (var ky = 0u; ky < p.k; ky++) {
            for (var kx = 0u; kx < p.k; kx++) {
                // Each pixel's input offset for this tap, or -1 in the zero padding.
                var base: array<i32, 4>;
                for (var i = 0u; i < PX; i++) {
                    let iy = y0[i] + i32(ky);
                    let ix = x0[i] + i32(kx);
                    let inside = iy >= 0 && iy < i32(p.in_h) && ix >= 0 && ix < i32(p.in_w);
                    base[i] = select(-1, (iy * i32(p.in_w) + ix) * i32(cin), inside);
                }
                let tap = (ky * p.k + kx) * cin;
                for (var ic = 0u; ic < cin; ic++) {
                    let wr = (tap + ic) * row + wb;
                    let w0 = w[wr];
                    let w1 = w[wr + 1u];
                    for (var i = 0u; i < PX; i++) {
                        let b = base[i];
                        let v = select(0.0, x[u32(max(b, 0)) + ic], b >= 0);
                        acc[2u * i] += v * w0;
                        acc[2u * i + 1u] += v * w1;
                    }
                }
            }
        }
    }
    let c0 = ob * 8u;
    for (var i = 0u; i < PX; i++) {
        let m = m0 + i;
        if m >= pixels {
            break;
        }
        var lo = acc[2u * i];
        var hi = acc[2u * i + 1u];
        if (p.flags & 1u) != 0u {
            // The residual has the output's shape; channels past out_c stay unread.
            let r = m * p.out_c + c0;
            for (var j = 0u; j < 4u; j++) {
                if c0 + j < p.out_c {
                    lo[j] += res[r + j];
                }
                if c0 + 4u + j < p.out_c {
                    hi[j] += res[r + 4u + j];
                }
            }
        }
        store(m, c0, lo, wb);
        store(m, c0 + 4u, hi, wb + 1u);
    }
}
