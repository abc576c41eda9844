// Active textures put back on the first-frame texture (thesis §5.5, eqs. 5.10–5.11). Twin:
// gpu/cpu/texture.rs `blend_patches`.
//
// Both passes run over the patches' reach box only (twin: `reach_box`; the host puts the box
// back into the base), indexing `blended`, `band_flag` and `out` by box pixel.
// `blend_main`, one invocation per pixel: every (valid) patch in order whose rectangle holds
// the pixel gives b = (1 − w)·f₁ + w·f_k, f_k the patch sampled bilinearly at the pixel's
// texel coordinates and w eq. 5.11's weight (1 in the central area, a Gaussian of the distance
// to it in the transition band). Touched pixels get the blended RGB rounded as the twin,
// floor(x + ½) clamped to 0..255 (WGSL's `round` is half-to-even); alpha and untouched pixels
// keep the base. The band flag marks pixels inside some patch's transition band. With
// `spread` > 0 a pixel outside every patch adds the change (patch − base) at the nearest texel
// centre of each patch within 3·spread texels, weighted by a Gaussian of the distance, the weights
// normalised where they sum past 1 (twin: `spread_change`).
// `smooth_band`, one invocation per pixel: the 3×3 mean (clamp-to-edge) of the blended image
// on band pixels, a copy elsewhere (dispatched only with gaussian && smooth_border).

struct Params {
    width: u32,
    height: u32,
    patches: u32,
    gaussian: u32,
    sigma: f32,
    c: f32,
    band: f32,
    spread: f32,
    // The box: its first column and row, its width and height.
    bx: u32,
    by: u32,
    bw: u32,
    bh: u32,
}

// A patch's rectangle [x0, y0, x1, y1), grid size and first texel in `texels`.
struct Header {
    x0: f32,
    y0: f32,
    x1: f32,
    y1: f32,
    gw: u32,
    gh: u32,
    offset: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> prm: Params;
// RGBA8 packed one pixel per word, r in the least significant byte.
@group(0) @binding(1) var<storage, read> base: array<u32>;
@group(0) @binding(2) var<storage, read> headers: array<Header>;
// Every patch's RGB texels, row-major, concatenated: texel t at 3t, 3t + 1, 3t + 2.
@group(0) @binding(3) var<storage, read> texels: array<f32>;
@group(0) @binding(4) var<storage, read_write> blended: array<u32>;
@group(0) @binding(5) var<storage, read_write> band_flag: array<u32>;
@group(0) @binding(6) var<storage, read_write> out: array<u32>;

fn unpack(px: u32) -> vec3<f32> {
    return vec3<f32>(f32(px & 0xffu), f32((px >> 8u) & 0xffu), f32((px >> 16u) & 0xffu));
}

fn level(x: f32) -> u32 {
    return u32(clamp(floor(x + 0.5), 0.0, 255.0));
}

fn pack(rgb: vec3<f32>, alpha_of: u32) -> u32 {
    return level(rgb.x) | (level(rgb.y) << 8u) | (level(rgb.z) << 16u) | (alpha_of & 0xff000000u);
}

fn texel(h: Header, i: i32, j: i32) -> vec3<f32> {
    let t = (h.offset + u32(j * i32(h.gw) + i)) * 3u;
    return vec3<f32>(texels[t], texels[t + 1u], texels[t + 2u]);
}

// Bilinear RGB of a patch at texel coordinates (u, v), clamp-to-edge.
fn patch_sample(h: Header, us: f32, vs: f32) -> vec3<f32> {
    let gw = i32(h.gw);
    let gh = i32(h.gh);
    let u = clamp(us, 0.0, f32(gw - 1));
    let v = clamp(vs, 0.0, f32(gh - 1));
    let i0 = i32(floor(u));
    let j0 = i32(floor(v));
    let i1 = min(i0 + 1, gw - 1);
    let j1 = min(j0 + 1, gh - 1);
    let fu = u - f32(i0);
    let fv = v - f32(j0);
    let top = texel(h, i0, j0) * (1.0 - fu) + texel(h, i1, j0) * fu;
    let bottom = texel(h, i0, j1) * (1.0 - fu) + texel(h, i1, j1) * fu;
    return top * (1.0 - fv) + bottom * fv;
}

// Bilinear RGB of the base at (x, y), pixel centres at integers, clamp-to-edge.
fn base_sample(xs: f32, ys: f32) -> vec3<f32> {
    let w = i32(prm.width);
    let h = i32(prm.height);
    let x = clamp(xs, 0.0, f32(w - 1));
    let y = clamp(ys, 0.0, f32(h - 1));
    let x0 = i32(floor(x));
    let y0 = i32(floor(y));
    let x1 = min(x0 + 1, w - 1);
    let y1 = min(y0 + 1, h - 1);
    let fx = x - f32(x0);
    let fy = y - f32(y0);
    let top = unpack(base[u32(y0 * w + x0)]) * (1.0 - fx) + unpack(base[u32(y0 * w + x1)]) * fx;
    let bottom = unpack(base[u32(y1 * w + x0)]) * (1.0 - fx) + unpack(base[u32(y1 * w + x1)]) * fx;
    return top * (1.0 - fy) + bottom * fy;
}

// The change spread to a pixel outside every patch (distances in each patch's texels); w = 0
// when no patch is near.
fn spread_change(x: f32, y: f32) -> vec4<f32> {
    let s = prm.spread;
    let reach = 3.0 * s;
    var acc = vec3<f32>(0.0, 0.0, 0.0);
    var wsum = 0.0;
    for (var k = 0u; k < prm.patches; k = k + 1u) {
        let h = headers[k];
        let gw = f32(h.gw);
        let gh = f32(h.gh);
        let u = (x - h.x0) / (h.x1 - h.x0) * gw - 0.5;
        let v = (y - h.y0) / (h.y1 - h.y0) * gh - 0.5;
        let uc = min(max(u, 0.0), gw - 1.0);
        let vc = min(max(v, 0.0), gh - 1.0);
        let d2 = (u - uc) * (u - uc) + (v - vc) * (v - vc);
        if (!(d2 <= reach * reach)) {
            continue;
        }
        let g = exp(-d2 / (2.0 * s * s));
        let qx = h.x0 + (uc + 0.5) / gw * (h.x1 - h.x0);
        let qy = h.y0 + (vc + 0.5) / gh * (h.y1 - h.y0);
        acc = acc + g * (patch_sample(h, uc, vc) - base_sample(qx, qy));
        wsum = wsum + g;
    }
    return vec4<f32>(acc / max(wsum, 1.0), wsum);
}

@compute @workgroup_size(16, 16)
fn blend_main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= prm.bw || gid.y >= prm.bh) {
        return;
    }
    let gx = prm.bx + gid.x;
    let gy = prm.by + gid.y;
    let i = gid.y * prm.bw + gid.x;
    let b = base[gy * prm.width + gx];
    var px = unpack(b);
    let x = f32(gx);
    let y = f32(gy);
    var touched = false;
    var in_band = false;
    for (var k = 0u; k < prm.patches; k = k + 1u) {
        let h = headers[k];
        if (!(x >= h.x0 && x < h.x1 && y >= h.y0 && y < h.y1)) {
            continue;
        }
        let gw = f32(h.gw);
        let gh = f32(h.gh);
        let u = (x - h.x0) / (h.x1 - h.x0) * gw - 0.5;
        let v = (y - h.y0) / (h.y1 - h.y0) * gh - 0.5;
        // Eq. 5.11.
        var w = 1.0;
        if (prm.gaussian != 0u) {
            let m = prm.band - 0.5;
            let dx = max(max(m - u, u - (gw - 1.0 - m)), 0.0);
            let dy = max(max(m - v, v - (gh - 1.0 - m)), 0.0);
            let d2 = dx * dx + dy * dy;
            if (d2 != 0.0) {
                let s = max(prm.sigma, 1e-3);
                w = clamp(exp(-d2 / (2.0 * s * s)) + prm.c, 0.0, 1.0);
                in_band = true;
            }
        }
        // Eq. 5.10.
        let f = patch_sample(h, u, v);
        px = (1.0 - w) * px + w * f;
        touched = true;
    }
    var o = b;
    if (touched) {
        o = pack(px, b);
    } else if (prm.spread > 0.0) {
        let d = spread_change(x, y);
        if (d.w > 0.0) {
            o = pack(px + d.xyz, b);
        }
    }
    blended[i] = o;
    band_flag[i] = u32(in_band);
}

@compute @workgroup_size(16, 16)
fn smooth_band(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= prm.bw || gid.y >= prm.bh) {
        return;
    }
    let i = gid.y * prm.bw + gid.x;
    let b = blended[i];
    if (band_flag[i] == 0u) {
        out[i] = b;
        return;
    }
    let w = i32(prm.width);
    let h = i32(prm.height);
    let x = i32(prm.bx + gid.x);
    let y = i32(prm.by + gid.y);
    var s = vec3<f32>(0.0, 0.0, 0.0);
    for (var dy = -1; dy <= 1; dy = dy + 1) {
        for (var dx = -1; dx <= 1; dx = dx + 1) {
            let xx = clamp(x + dx, 0, w - 1);
            let yy = clamp(y + dy, 0, h - 1);
            // Outside the box nothing was blended: the base.
            let lx = xx - i32(prm.bx);
            let ly = yy - i32(prm.by);
            if (lx >= 0 && ly >= 0 && lx < i32(prm.bw) && ly < i32(prm.bh)) {
                s = s + unpack(blended[u32(ly * i32(prm.bw) + lx)]);
            } else {
                s = s + unpack(base[u32(yy * w + xx)]);
            }
        }
    }
    out[i] = pack(s / 9.0, b);
}
