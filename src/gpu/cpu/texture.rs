//! Texture normalization (thesis §5.3, eqs. 5.1–5.4) and active-texture blending (§5.5,
//! eqs. 5.10–5.11): the CPU twins of `shaders/warp.wgsl` and `shaders/blend.wgsl`.
//!
//! Normalization: a texel of a normalized texture of interest is a fixed point of the
//! first-frame mesh, given once as a triangle and barycentric weights. The per-triangle affine
//! map T = P'·P⁻¹ of eq. 5.3 sends a point with barycentric weights w in the first-frame
//! triangle to the point with the same weights in frame k's triangle, so the texel's source in
//! frame k is Σ wᵢ·vᵢ(k): one table serves every frame, and only the vertices change.

use bytemuck::{Pod, Zeroable};

/// One texel of a normalized texture: a triangle of the mesh and the texel's barycentric
/// weights in it (weights may be negative or sum past the triangle for texels the mesh does
/// not cover: the nearest triangle's affine map is extended).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct WarpSample {
    pub v: [u32; 3],
    pub w: [f32; 3],
}

/// BT.601 full range, as `color::color_planes`.
#[inline]
pub fn rgb_to_yuv(r: f32, g: f32, b: f32) -> [f32; 3] {
    [
        0.299 * r + 0.587 * g + 0.114 * b,
        128.0 - 0.168736 * r - 0.331264 * g + 0.5 * b,
        128.0 + 0.5 * r - 0.418688 * g - 0.081312 * b,
    ]
}

/// The inverse of [`rgb_to_yuv`].
#[inline]
pub fn yuv_to_rgb(y: f32, u: f32, v: f32) -> [f32; 3] {
    let (u, v) = (u - 128.0, v - 128.0);
    [
        y + 1.402 * v,
        y - 0.344136 * u - 0.714136 * v,
        y + 1.772 * u,
    ]
}

/// Bilinear RGB of an RGBA8 image at (x, y), pixel centres at integers, clamp-to-edge.
#[inline]
pub fn sample_rgb(rgba: &[u8], width: u32, height: u32, x: f32, y: f32) -> [f32; 3] {
    let (w, h) = (width as i32, height as i32);
    let x = x.clamp(0.0, (w - 1) as f32);
    let y = y.clamp(0.0, (h - 1) as f32);
    // Non-negative after the clamp, so truncation is the floor (and, unlike `floor` on
    // baseline x86-64, no libm call: this is the warp's inner loop).
    let (x0, y0) = (x as i32, y as i32);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let px = |xx: i32, yy: i32, c: usize| rgba[((yy * w + xx) * 4) as usize + c] as f32;
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let top = px(x0, y0, c) * (1.0 - fx) + px(x1, y0, c) * fx;
        let bottom = px(x0, y1, c) * (1.0 - fx) + px(x1, y1, c) * fx;
        *o = top * (1.0 - fy) + bottom * fy;
    }
    out
}

/// Y, U, V (BT.601 full range) of every sample of the table, taken bilinearly from frame k
/// (`rgba`, `width` x `height`) at Σ wᵢ·vertices[vᵢ]. A sample naming a vertex out of range
/// gives (0, 128, 128); an empty frame gives that for every sample.
pub fn warp_texture(
    rgba: &[u8],
    width: u32,
    height: u32,
    vertices: &[[f32; 2]],
    samples: &[WarpSample],
) -> Vec<[f32; 3]> {
    let blank = [0.0, 128.0, 128.0];
    if width == 0 || height == 0 || rgba.len() < (width as usize) * (height as usize) * 4 {
        return vec![blank; samples.len()];
    }
    samples
        .iter()
        .map(|s| {
            let mut p = [0.0f32; 2];
            for k in 0..3 {
                let Some(v) = vertices.get(s.v[k] as usize) else {
                    return blank;
                };
                p[0] += s.w[k] * v[0];
                p[1] += s.w[k] * v[1];
            }
            let [r, g, b] = sample_rgb(rgba, width, height, p[0], p[1]);
            rgb_to_yuv(r, g, b)
        })
        .collect()
}

/// A decoded active texture to put back on the first-frame texture: its grid (`size` texels,
/// RGB, row-major) spans the image rectangle `rect` = [x0, y0, x1, y1) edge to edge, texel (i, j)
/// centred at x0 + (i + ½)·(x1 − x0)/gw.
#[derive(Clone, Debug, PartialEq)]
pub struct Patch {
    pub rect: [f32; 4],
    pub size: [u32; 2],
    pub rgb: Vec<[f32; 3]>,
}

/// How a patch meets the texture around it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BlendParams {
    /// Eq. 5.11's transition (the thesis); false pastes the patch whole (the ablation's
    /// "update, no blending").
    pub gaussian: bool,
    /// σ and c of eq. 5.11, in texels (the thesis: 1, 0).
    pub sigma: f32,
    pub c: f32,
    /// Width of the transition band inside the patch's edge, texels.
    pub band: f32,
    /// The 3×3 low-pass over the transition band (with `gaussian`).
    pub smooth_border: bool,
    /// σ, in texels, of the change spread outside the patches (0: none, the thesis). A pixel
    /// outside every patch within 3σ of one gets that patch's change at its nearest edge texel
    /// (patch − base there), weighted by a Gaussian of the distance: the hard edge a patch
    /// leaves where the face's change runs on past its rectangle fades out instead.
    pub spread: f32,
}

impl Default for BlendParams {
    fn default() -> Self {
        Self {
            gaussian: true,
            sigma: 1.0,
            c: 0.0,
            band: 3.0,
            smooth_border: true,
            spread: 0.0,
        }
    }
}

impl BlendParams {
    /// The codec's default: eq. 5.11 (σ = 1, c = 0) over a 1.5-texel band inside the edge,
    /// no 3×3 low-pass, and the edge's change spread outside with σ = 1 texel. The patch and
    /// its surround meet halfway instead of the patch fading out over 3 texels: on franck,
    /// cap12 and single_face (every area a candidate) it beat a hard paste on all three, where
    /// the thesis's band lost up to 0.38 dB (see the codec issue's note).
    pub fn seam() -> Self {
        Self {
            gaussian: true,
            sigma: 1.0,
            c: 0.0,
            band: 1.5,
            smooth_border: false,
            spread: 1.0,
        }
    }
}

/// Texel coordinates of pixel (x, y) in `p`, or None outside its rectangle.
#[inline]
pub fn patch_coords(p: &Patch, x: f32, y: f32) -> Option<(f32, f32)> {
    let [x0, y0, x1, y1] = p.rect;
    if !(x >= x0 && x < x1 && y >= y0 && y < y1) {
        return None;
    }
    let u = (x - x0) / (x1 - x0) * p.size[0] as f32 - 0.5;
    let v = (y - y0) / (y1 - y0) * p.size[1] as f32 - 0.5;
    Some((u, v))
}

/// Eq. 5.11: 1 in the central area, a Gaussian of the distance to it in the band.
#[inline]
pub fn blend_weight(p: &Patch, u: f32, v: f32, params: &BlendParams) -> (f32, bool) {
    if !params.gaussian {
        return (1.0, false);
    }
    let (gw, gh) = (p.size[0] as f32, p.size[1] as f32);
    let m = params.band - 0.5;
    let dx = (m - u).max(u - (gw - 1.0 - m)).max(0.0);
    let dy = (m - v).max(v - (gh - 1.0 - m)).max(0.0);
    let d2 = dx * dx + dy * dy;
    if d2 == 0.0 {
        return (1.0, false);
    }
    let s = params.sigma.max(1e-3);
    // r = sqrt(2πσ) cancels the Gaussian's normalisation: w = exp(-d²/2σ²) + c.
    (
        ((-d2 / (2.0 * s * s)).exp() + params.c).clamp(0.0, 1.0),
        true,
    )
}

/// Bilinear RGB of a patch at texel coordinates (u, v), clamp-to-edge.
#[inline]
pub fn patch_sample(p: &Patch, u: f32, v: f32) -> [f32; 3] {
    let (gw, gh) = (p.size[0] as i32, p.size[1] as i32);
    let u = u.clamp(0.0, (gw - 1) as f32);
    let v = v.clamp(0.0, (gh - 1) as f32);
    let (i0, j0) = (u.floor() as i32, v.floor() as i32);
    let (i1, j1) = ((i0 + 1).min(gw - 1), (j0 + 1).min(gh - 1));
    let (fu, fv) = (u - i0 as f32, v - j0 as f32);
    let t = |i: i32, j: i32| p.rgb[(j * gw + i) as usize];
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let top = t(i0, j0)[c] * (1.0 - fu) + t(i1, j0)[c] * fu;
        let bottom = t(i0, j1)[c] * (1.0 - fu) + t(i1, j1)[c] * fu;
        *o = top * (1.0 - fv) + bottom * fv;
    }
    out
}

/// Whether [`blend_patches`] uses `p`: a non-empty grid with exactly one texel per cell.
#[inline]
pub fn patch_is_valid(p: &Patch) -> bool {
    p.size[0] > 0 && p.size[1] > 0 && p.rgb.len() as u64 == p.size[0] as u64 * p.size[1] as u64
}

/// A blended value to an 8-bit level: floor(x + ½) clamped to 0..=255, the rounding
/// `blend.wgsl` does (WGSL's `round` is half-to-even, Rust's half-away-from-zero).
#[inline]
pub fn level(x: f32) -> u8 {
    (x + 0.5).floor().clamp(0.0, 255.0) as u8
}

/// The pixel columns and rows a blend may touch: the patches' rectangles, grown by the
/// spread's reach (3σ texels) on each side, within the image.
pub fn reach_box(
    patches: &[&Patch],
    width: u32,
    height: u32,
    params: &BlendParams,
) -> (std::ops::Range<u32>, std::ops::Range<u32>) {
    if patches.is_empty() {
        return (0..0, 0..0);
    }
    let reach = if params.spread > 0.0 {
        3.0 * params.spread
    } else {
        0.0
    };
    let mut b = [
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    ];
    for p in patches {
        let [x0, y0, x1, y1] = p.rect;
        let gx = reach * (x1 - x0).abs() / p.size[0] as f32 + 1.0;
        let gy = reach * (y1 - y0).abs() / p.size[1] as f32 + 1.0;
        b = [
            b[0].min(x0 - gx),
            b[1].min(y0 - gy),
            b[2].max(x1 + gx),
            b[3].max(y1 + gy),
        ];
    }
    // An infinite edge (a hostile rectangle) reaches the image border; a NaN one touches nothing.
    let lo = |v: f32| {
        if v.is_finite() {
            v.floor().max(0.0) as u32
        } else {
            0
        }
    };
    let hi = |v: f32, n: u32| {
        if v.is_finite() {
            (v.ceil().max(0.0) as u32).min(n)
        } else {
            n
        }
    };
    (
        lo(b[0]).min(width)..hi(b[2], width),
        lo(b[1]).min(height)..hi(b[3], height),
    )
}

/// The change to add at pixel (x, y), outside every patch, from the patches within 3σ
/// (`params.spread`, in each patch's texels, as eq. 5.11's σ): each gives its change at the
/// nearest texel centre q of its grid, patch(q) − base(q), weighted by exp(−d²/2σ²), d the
/// pixel's distance to q in texels; weights summing past 1 are normalised. None: no patch near,
/// or no spread.
pub fn spread_change(
    base: &[u8],
    width: u32,
    height: u32,
    patches: &[&Patch],
    x: u32,
    y: u32,
    params: &BlendParams,
) -> Option<[f32; 3]> {
    let s = params.spread;
    if s.is_nan() || s <= 0.0 {
        return None;
    }
    let (x, y) = (x as f32, y as f32);
    let reach = 3.0 * s;
    let mut acc = [0.0f32; 3];
    let mut wsum = 0.0f32;
    for p in patches {
        let [x0, y0, x1, y1] = p.rect;
        let (gw, gh) = (p.size[0] as f32, p.size[1] as f32);
        let u = (x - x0) / (x1 - x0) * gw - 0.5;
        let v = (y - y0) / (y1 - y0) * gh - 0.5;
        // max/min, not clamp: a rectangle from a hostile stream must not panic.
        let uc = u.max(0.0).min(gw - 1.0);
        let vc = v.max(0.0).min(gh - 1.0);
        let d2 = (u - uc) * (u - uc) + (v - vc) * (v - vc);
        if d2.is_nan() || d2 > reach * reach {
            continue;
        }
        let g = (-d2 / (2.0 * s * s)).exp();
        let f = patch_sample(p, uc, vc);
        let qx = x0 + (uc + 0.5) / gw * (x1 - x0);
        let qy = y0 + (vc + 0.5) / gh * (y1 - y0);
        let b = sample_rgb(base, width, height, qx, qy);
        for c in 0..3 {
            acc[c] += g * (f[c] - b[c]);
        }
        wsum += g;
    }
    if wsum == 0.0 {
        return None;
    }
    let norm = wsum.max(1.0);
    Some(acc.map(|a| a / norm))
}

/// Eq. 5.10 for every pixel of `base` (RGBA8) under each patch, in order: b = (1 − w)·f₁ +
/// w·f_k, f₁ the texture so far and f_k the patch; then, with `smooth_border`, the 3×3 mean of
/// the blended image (clamp-to-edge) on the pixels of a transition band. Alpha is kept.
/// Patches whose texel count does not match their size, or of zero size, are skipped.
pub fn blend_patches(
    base: &[u8],
    width: u32,
    height: u32,
    patches: &[Patch],
    params: &BlendParams,
) -> Vec<u8> {
    let n = (width as usize) * (height as usize);
    let mut out = base.to_vec();
    if base.len() != n * 4 {
        return out;
    }
    let valid: Vec<&Patch> = patches.iter().filter(|p| patch_is_valid(p)).collect();
    let mut band = vec![false; n];
    // Only pixels within the patches' reach can change: the face, not the whole frame.
    let (xs, ys) = reach_box(&valid, width, height, params);
    for y in ys {
        for x in xs.clone() {
            let i = (y * width + x) as usize;
            let mut px = [
                base[i * 4] as f32,
                base[i * 4 + 1] as f32,
                base[i * 4 + 2] as f32,
            ];
            let mut touched = false;
            for p in &valid {
                let Some((u, v)) = patch_coords(p, x as f32, y as f32) else {
                    continue;
                };
                let (w, in_band) = blend_weight(p, u, v, params);
                let f = patch_sample(p, u, v);
                for c in 0..3 {
                    px[c] = (1.0 - w) * px[c] + w * f[c];
                }
                band[i] |= in_band;
                touched = true;
            }
            if touched {
                for c in 0..3 {
                    out[i * 4 + c] = level(px[c]);
                }
            } else if let Some(d) = spread_change(base, width, height, &valid, x, y, params) {
                for c in 0..3 {
                    out[i * 4 + c] = level(px[c] + d[c]);
                }
            }
        }
    }
    if !(params.gaussian && params.smooth_border) {
        return out;
    }
    let blended = out.clone();
    let (w, h) = (width as i32, height as i32);
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            if !band[i] {
                continue;
            }
            for c in 0..3 {
                let mut s = 0.0f32;
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let xx = (x + dx).clamp(0, w - 1);
                        let yy = (y + dy).clamp(0, h - 1);
                        s += blended[((yy * w + xx) * 4) as usize + c] as f32;
                    }
                }
                out[i * 4 + c] = level(s / 9.0);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yuv_round_trips() {
        for rgb in [[0.0, 0.0, 0.0], [255.0, 10.0, 99.0], [12.0, 200.0, 255.0]] {
            let [y, u, v] = rgb_to_yuv(rgb[0], rgb[1], rgb[2]);
            let back = yuv_to_rgb(y, u, v);
            for c in 0..3 {
                assert!((back[c] - rgb[c]).abs() < 0.05, "{rgb:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn a_hard_paste_replaces_the_rectangle_exactly() {
        let (w, h) = (8u32, 6u32);
        let base = vec![50u8; (w * h * 4) as usize];
        let patch = Patch {
            rect: [2.0 - 0.5, 1.0 - 0.5, 6.0 - 0.5, 4.0 - 0.5],
            size: [4, 3],
            rgb: vec![[200.0, 100.0, 10.0]; 12],
        };
        let hard = BlendParams {
            gaussian: false,
            ..Default::default()
        };
        let out = blend_patches(&base, w, h, &[patch], &hard);
        for y in 0..h {
            for x in 0..w {
                let i = ((y * w + x) * 4) as usize;
                let inside = (2..6).contains(&x) && (1..4).contains(&y);
                let want = if inside { [200, 100, 10] } else { [50, 50, 50] };
                assert_eq!(&out[i..i + 3], &want, "pixel {x},{y}");
            }
        }
    }

    #[test]
    fn the_gaussian_band_fades_to_the_first_frame_at_the_edge() {
        let (w, h) = (40u32, 40u32);
        let base = vec![0u8; (w * h * 4) as usize];
        let patch = Patch {
            rect: [-0.5, -0.5, 39.5, 39.5],
            size: [40, 40],
            rgb: vec![[255.0; 3]; 1600],
        };
        let p = BlendParams {
            smooth_border: false,
            ..Default::default()
        };
        let out = blend_patches(&base, w, h, &[patch], &p);
        let at = |x: u32, y: u32| out[((y * w + x) * 4) as usize];
        assert_eq!(at(20, 20), 255, "centre keeps the patch");
        assert!(at(0, 20) < 20, "edge keeps the first frame");
        assert!(at(1, 20) > 0 && at(1, 20) < at(2, 20) && at(2, 20) < 255);
    }

    #[test]
    fn the_spread_carries_the_edge_change_outward_and_fades() {
        let (w, h) = (60u32, 20u32);
        let base = vec![100u8; (w * h * 4) as usize];
        // A patch over x in [10, 30) that is base + 40 everywhere.
        let patch = || Patch {
            rect: [10.0, 0.0, 30.0, 20.0],
            size: [20, 20],
            rgb: vec![[140.0; 3]; 400],
        };
        let p = BlendParams {
            gaussian: false,
            smooth_border: false,
            spread: 4.0,
            ..Default::default()
        };
        let out = blend_patches(&base, w, h, &[patch()], &p);
        let at = |x: u32| out[((10 * w + x) * 4) as usize] as f32;
        assert_eq!(at(20), 140.0, "inside keeps the patch");
        // x = 30 is 0.5 px from the last texel centre (29.5), x = 34 is 4.5 px.
        for x in [30u32, 34, 38, 41] {
            let d = x as f32 - 29.5;
            let want = 100.0 + 40.0 * (-d * d / 32.0).exp();
            assert!((at(x) - want).abs() <= 0.5, "x {x}: {} want {want}", at(x));
        }
        assert_eq!(at(45), 100.0, "past 3σ the base is untouched");
        // The other side: x = 9 is 1.5 texels from the first texel centre (10.5).
        let want = 100.0 + 40.0 * (-2.25f32 / 32.0).exp();
        assert!((at(9) - want).abs() <= 0.5, "x 9: {} want {want}", at(9));
        let hard = BlendParams { spread: 0.0, ..p };
        let plain = blend_patches(&base, w, h, &[patch()], &hard);
        assert_eq!(
            plain[((10 * w + 31) * 4) as usize],
            100,
            "no spread, no change outside"
        );
    }

    /// Why the seam blend is the default: where the face's change runs on past a patch's
    /// rectangle and the patch carries it with some coding noise, meeting at the edge from both
    /// sides leaves less error than the hard paste, and the thesis's 3-texel fade more.
    #[test]
    fn the_seam_blend_beats_a_hard_paste_on_a_change_that_runs_past_the_patch() {
        let (w, h) = (64u32, 48u32);
        let base: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let v = (90 + (i % w) + (i / w) / 2) as u8;
                [v, v, v, 255]
            })
            .collect();
        // The truth: the base plus a broad bump centred on the patch.
        let change =
            |x: f32, y: f32| 30.0 * (-((x - 32.0).powi(2) + (y - 24.0).powi(2)) / 300.0).exp();
        let truth =
            |x: u32, y: u32| base[((y * w + x) * 4) as usize] as f32 + change(x as f32, y as f32);
        let (x0, y0) = (20.0, 14.0);
        let mut noise = 0x2545f491u32;
        let rgb: Vec<[f32; 3]> = (0..24 * 20)
            .map(|t| {
                let (i, j) = ((t % 24) as f32, (t / 24) as f32);
                noise = noise.wrapping_mul(1664525).wrapping_add(1013904223);
                let n = ((noise >> 8) as f32 / (1u32 << 24) as f32 - 0.5) * 6.0;
                let (x, y) = (x0 + i + 0.5, y0 + j + 0.5);
                let b = sample_rgb(&base, w, h, x, y)[0];
                [b + change(x, y) + n; 3]
            })
            .collect();
        let patch = Patch {
            rect: [x0, y0, x0 + 24.0, y0 + 20.0],
            size: [24, 20],
            rgb,
        };
        let sse = |params: &BlendParams| -> f64 {
            let out = blend_patches(&base, w, h, std::slice::from_ref(&patch), params);
            let mut e = 0.0;
            for y in 0..h {
                for x in 0..w {
                    let d = out[((y * w + x) * 4) as usize] as f32 - truth(x, y);
                    e += (d * d) as f64;
                }
            }
            e
        };
        let hard = sse(&BlendParams {
            gaussian: false,
            smooth_border: false,
            ..Default::default()
        });
        let seam = sse(&BlendParams::seam());
        let thesis = sse(&BlendParams::default());
        assert!(seam < 0.95 * hard, "seam {seam:.0} against hard {hard:.0}");
        assert!(
            hard < thesis,
            "hard {hard:.0} against the thesis's {thesis:.0}"
        );
    }

    /// Eqs. 5.1–5.4 on a known answer: a pattern drawn in texture space, put into the frame
    /// by a known affine map A, is recovered by warping through a 2-triangle mesh whose
    /// frame-k vertices are A of the first-frame ones (texels just outside the mesh too, by
    /// the extended affine map of their triangle).
    #[test]
    fn the_warp_recovers_an_affinely_mapped_pattern() {
        // Texture grid, texel (i, j) centred at (i + ½, j + ½); first-frame mesh on its corners.
        let (tw, th) = (48.0f32, 40.0f32);
        let first = [[0.0, 0.0], [tw, 0.0], [tw, th], [0.0, th]];
        let triangles = [[0u32, 1, 2], [0, 2, 3]];
        // Frame k: (x, y) = M (s, t) + o, a rotation, scale and shear.
        let m = [[1.1f32, -0.35], [0.3, 1.25]];
        let o = [20.0f32, 12.0];
        let a = |s: f32, t: f32| {
            [
                m[0][0] * s + m[0][1] * t + o[0],
                m[1][0] * s + m[1][1] * t + o[1],
            ]
        };
        let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
        let a_inv = |x: f32, y: f32| {
            let (dx, dy) = (x - o[0], y - o[1]);
            [
                (m[1][1] * dx - m[0][1] * dy) / det,
                (-m[1][0] * dx + m[0][0] * dy) / det,
            ]
        };
        let vertices: Vec<[f32; 2]> = first.iter().map(|q| a(q[0], q[1])).collect();

        // Samples: the grid plus a 2-texel rim outside the mesh, weights from P⁻¹ (eq. 5.3).
        let cross = |p: [f32; 2], q: [f32; 2], r: [f32; 2]| {
            (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])
        };
        let mut samples = Vec::new();
        let mut centres = Vec::new();
        for j in -2..th as i32 + 2 {
            for i in -2..tw as i32 + 2 {
                let c = [i as f32 + 0.5, j as f32 + 0.5];
                let tri = if c[1] * tw <= c[0] * th { 0 } else { 1 };
                let [p0, p1, p2] = triangles[tri].map(|v| first[v as usize]);
                let area = cross(p0, p1, p2);
                let w = [
                    cross(c, p1, p2) / area,
                    cross(p0, c, p2) / area,
                    cross(p0, p1, c) / area,
                ];
                // The affine map T = P'·P⁻¹ of the triangle takes c to A(c): Σ wᵢ·vᵢ(k).
                let v = triangles[tri].map(|v| vertices[v as usize]);
                let mapped: [f32; 2] =
                    std::array::from_fn(|d| (0..3).map(|k| w[k] * v[k][d]).sum::<f32>());
                let want = a(c[0], c[1]);
                assert!(
                    (mapped[0] - want[0]).abs() < 1e-3 && (mapped[1] - want[1]).abs() < 1e-3,
                    "T(c) {mapped:?} vs A(c) {want:?}"
                );
                samples.push(WarpSample {
                    v: triangles[tri],
                    w,
                });
                centres.push(c);
            }
        }

        let (iw, ih) = (90u32, 90u32);
        let draw = |pattern: &dyn Fn(f32, f32) -> [f32; 3]| -> Vec<u8> {
            let mut img = vec![255u8; (iw * ih * 4) as usize];
            for y in 0..ih {
                for x in 0..iw {
                    let [s, t] = a_inv(x as f32, y as f32);
                    let rgb = pattern(s, t);
                    let i = ((y * iw + x) * 4) as usize;
                    for c in 0..3 {
                        img[i + c] = rgb[c].round().clamp(0.0, 255.0) as u8;
                    }
                }
            }
            img
        };

        // A linear pattern: bilinear sampling is exact on it, up to the 8-bit quantization
        // (≤ ½ a level in each of r, g, b, so ≤ ½ in Y, U and V).
        let linear = |s: f32, t: f32| {
            [
                30.0 + 2.5 * s + 1.5 * t,
                200.0 - 1.2 * s + 0.8 * t,
                100.0 + 1.0 * s - 1.5 * t,
            ]
        };
        let img = draw(&linear);
        let got = warp_texture(&img, iw, ih, &vertices, &samples);
        assert_eq!(got.len(), samples.len());
        let mut worst = 0.0f32;
        for (g, c) in got.iter().zip(&centres) {
            let [r, gg, b] = linear(c[0], c[1]);
            let want = rgb_to_yuv(r, gg, b);
            for k in 0..3 {
                worst = worst.max((g[k] - want[k]).abs());
            }
        }
        assert!(worst <= 0.5 + 1e-3, "linear pattern off by {worst}");

        // A checkerboard of 8-texel cells: texels at least 2.5 texels inside a cell see only
        // that cell's colour through the bilinear footprint, so they come back exactly.
        let (ca, cb) = ([40.0, 90.0, 200.0], [210.0, 160.0, 30.0]);
        let checker = |s: f32, t: f32| {
            if ((s / 8.0).floor() + (t / 8.0).floor()) as i32 % 2 == 0 {
                ca
            } else {
                cb
            }
        };
        let img = draw(&checker);
        let got = warp_texture(&img, iw, ih, &vertices, &samples);
        let mut checked = 0;
        for (g, c) in got.iter().zip(&centres) {
            let inner = |v: f32| (2.5..=5.5).contains(&v.rem_euclid(8.0));
            if !(inner(c[0]) && inner(c[1])) {
                continue;
            }
            let [r, gg, b] = checker(c[0], c[1]);
            let want = rgb_to_yuv(r, gg, b);
            for k in 0..3 {
                assert!(
                    (g[k] - want[k]).abs() < 1e-3,
                    "texel {c:?}: {g:?} vs {want:?}"
                );
            }
            checked += 1;
        }
        assert!(checked > 100, "{checked} checker texels");

        // A vertex id out of range gives the blank sample; an empty frame blanks them all.
        let bad = [WarpSample {
            v: [0, 1, 4],
            w: [0.2, 0.3, 0.5],
        }];
        assert_eq!(
            warp_texture(&img, iw, ih, &vertices, &bad),
            vec![[0.0, 128.0, 128.0]]
        );
        assert_eq!(
            warp_texture(&[], 0, 0, &vertices, &samples[..2]),
            vec![[0.0, 128.0, 128.0]; 2]
        );
    }
}
