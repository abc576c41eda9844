//! Objective quality of decoded video against the original, on the luma (Y) plane.
//!
//! Planes are 8-bit, row-major, `width * height` bytes. Three scores per frame:
//!
//! * **PSNR-Y**: `10 log10(255² / MSE)` over the (masked) pixels, capped at [`SCORE_CAP_DB`]
//!   (identical planes give the cap rather than infinity).
//! * **SSIM-Y** (Wang, Bovik, Sheikh & Simoncelli 2004): 11x11 Gaussian window, σ = 1.5,
//!   `C1 = (0.01·255)²`, `C2 = (0.03·255)²`. The SSIM map is computed at *every* pixel; near
//!   the borders the window is clipped to the image and its weights renormalised to sum to 1.
//!   The score is the mean of the map over the (masked) pixels. The local means and
//!   (co)variances come from separable Gaussian filtering of the x, y, x², y², xy planes in
//!   `f32` (a clipped 2-D window is a rectangle, so renormalising each 1-D pass separately is
//!   exact). Samples are centred on 128 before squaring to keep `E[x²] - E[x]²` accurate in
//!   `f32`. One 640x480 frame takes a few milliseconds.
//! * **SNR** as the thesis defines it: `20 log10(mean(reference) / mean(|reference - test|))`
//!   over the (masked) pixels, capped at [`SCORE_CAP_DB`] when the error is zero (and floored
//!   at `-SCORE_CAP_DB` when the reference mean is zero) so that it stays finite.
//!
//! A mask (`width * height` booleans, `true` = counted) restricts every score to a region,
//! e.g. the face from [`polygon_mask`] of [`landmark_face_polygon`]. SSIM windows still read
//! the pixels outside the mask: only the averaging of the map is restricted.

use std::collections::BTreeMap;

/// Cap (and negative floor) for PSNR and SNR in dB, so identical frames give a finite score.
pub const SCORE_CAP_DB: f64 = 100.0;

const C1: f32 = (0.01 * 255.0) * (0.01 * 255.0);
const C2: f32 = (0.03 * 255.0) * (0.03 * 255.0);
const RADIUS: usize = 5;
const TAPS: usize = 2 * RADIUS + 1;
const SIGMA: f64 = 1.5;

/// Quality of one frame (or the mean over frames, see [`Accumulator`]).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct Scores {
    /// PSNR-Y in dB (peak 255).
    pub psnr: f64,
    /// Mean SSIM-Y, in [-1, 1] (1 = identical).
    pub ssim: f64,
    /// Thesis SNR in dB: 20 log10(mean(reference) / mean absolute error).
    pub snr: f64,
}

/// Scores of `test` against `reference` (both luma planes of `width` x `height`), counting
/// only the pixels where `mask` is true (all pixels when `mask` is `None`).
///
/// `None` when a plane or the mask does not have `width * height` entries, the picture is
/// empty, or the mask selects no pixel.
pub fn frame_scores(
    reference: &[u8],
    test: &[u8],
    width: u32,
    height: u32,
    mask: Option<&[bool]>,
) -> Option<Scores> {
    let n = (width as usize).checked_mul(height as usize)?;
    if n == 0 || reference.len() != n || test.len() != n {
        return None;
    }
    if let Some(m) = mask {
        if m.len() != n {
            return None;
        }
    }
    let selected = |i: usize| mask.is_none_or(|m| m[i]);

    let mut count = 0u64;
    let mut sum_ref = 0u64;
    let mut sum_abs = 0u64;
    let mut sum_sq = 0u64;
    for (i, (&r, &t)) in reference.iter().zip(test).enumerate() {
        if !selected(i) {
            continue;
        }
        let d = (r as i32 - t as i32).unsigned_abs() as u64;
        count += 1;
        sum_ref += r as u64;
        sum_abs += d;
        sum_sq += d * d;
    }
    if count == 0 {
        return None;
    }
    let psnr = if sum_sq == 0 {
        SCORE_CAP_DB
    } else {
        let mse = sum_sq as f64 / count as f64;
        (10.0 * (255.0 * 255.0 / mse).log10()).min(SCORE_CAP_DB)
    };
    let snr = if sum_abs == 0 {
        SCORE_CAP_DB
    } else if sum_ref == 0 {
        -SCORE_CAP_DB
    } else {
        // The pixel counts cancel: mean(ref) / mean(|err|) = sum(ref) / sum(|err|).
        (20.0 * (sum_ref as f64 / sum_abs as f64).log10()).clamp(-SCORE_CAP_DB, SCORE_CAP_DB)
    };
    let (ssim_sum, ssim_count) =
        ssim_map_sum(reference, test, width as usize, height as usize, mask);
    debug_assert_eq!(ssim_count, count);
    Some(Scores {
        psnr,
        ssim: ssim_sum / ssim_count.max(1) as f64,
        snr,
    })
}

/// Normalised 11-tap Gaussian (σ = 1.5).
fn gaussian_kernel() -> [f32; TAPS] {
    let mut k = [0f64; TAPS];
    for (i, v) in k.iter_mut().enumerate() {
        let d = i as f64 - RADIUS as f64;
        *v = (-d * d / (2.0 * SIGMA * SIGMA)).exp();
    }
    let s: f64 = k.iter().sum();
    k.map(|v| (v / s) as f32)
}

/// Horizontal Gaussian pass of one row with the window clipped and renormalised at the ends.
fn filter_row(src: &[f32], dst: &mut [f32], k: &[f32; TAPS]) {
    let w = src.len();
    // Interior: full window, written tap by tap so the inner loop vectorises.
    if w > 2 * RADIUS {
        let inner = w - 2 * RADIUS;
        let out = &mut dst[RADIUS..RADIUS + inner];
        out.fill(0.0);
        for (j, &kj) in k.iter().enumerate() {
            for (d, &s) in out.iter_mut().zip(&src[j..j + inner]) {
                *d += kj * s;
            }
        }
    }
    // Borders (or the whole row when it is narrower than the window).
    let left = RADIUS.min(w);
    for i in (0..left).chain(w.saturating_sub(RADIUS).max(left)..w) {
        let lo = i.saturating_sub(RADIUS);
        let hi = (i + RADIUS).min(w - 1);
        let mut acc = 0f32;
        let mut norm = 0f32;
        for (t, &s) in src.iter().enumerate().take(hi + 1).skip(lo) {
            let kw = k[t + RADIUS - i];
            acc += kw * s;
            norm += kw;
        }
        dst[i] = acc / norm;
    }
}

/// Sum of the SSIM map over the selected pixels, and how many were selected.
fn ssim_map_sum(
    reference: &[u8],
    test: &[u8],
    w: usize,
    h: usize,
    mask: Option<&[bool]>,
) -> (f64, u64) {
    let k = gaussian_kernel();
    // Centred samples: the variances are computed from E[x²] - E[x]², which loses fewer bits
    // in f32 when |x| <= 128 than when x <= 255.
    let xs: Vec<f32> = reference.iter().map(|&v| v as f32 - 128.0).collect();
    let ys: Vec<f32> = test.iter().map(|&v| v as f32 - 128.0).collect();

    // Vertically filtered rows of x, y, x², y², xy, then the same after the horizontal pass.
    let mut v: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0f32; w]);
    let mut f: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0f32; w]);
    let mut sum = 0f64;
    let mut count = 0u64;
    for row in 0..h {
        let row_mask = mask.map(|m| &m[row * w..(row + 1) * w]);
        if row_mask.is_some_and(|m| !m.contains(&true)) {
            continue;
        }
        // Vertical pass, window clipped to the rows that exist.
        let lo = row.saturating_sub(RADIUS);
        let hi = (row + RADIUS).min(h - 1);
        let norm: f32 = (lo..=hi).map(|t| k[t + RADIUS - row]).sum();
        for plane in v.iter_mut() {
            plane.fill(0.0);
        }
        let [vx, vy, vxx, vyy, vxy] = &mut v;
        for t in lo..=hi {
            let kw = k[t + RADIUS - row] / norm;
            // Equal-length slices so the loop runs without bounds checks and vectorises.
            let xr = &xs[t * w..(t + 1) * w];
            let yr = &ys[t * w..(t + 1) * w];
            let (vx, vy, vxx, vyy, vxy) = (
                &mut vx[..w],
                &mut vy[..w],
                &mut vxx[..w],
                &mut vyy[..w],
                &mut vxy[..w],
            );
            for i in 0..w {
                let (a, b) = (xr[i], yr[i]);
                vx[i] += kw * a;
                vy[i] += kw * b;
                vxx[i] += kw * (a * a);
                vyy[i] += kw * (b * b);
                vxy[i] += kw * (a * b);
            }
        }
        for (src, dst) in v.iter().zip(f.iter_mut()) {
            filter_row(src, dst, &k);
        }
        let [fx, fy, fxx, fyy, fxy] = &f;
        let (fx, fy, fxx, fyy, fxy) = (&fx[..w], &fy[..w], &fxx[..w], &fyy[..w], &fxy[..w]);
        for i in 0..w {
            if row_mask.is_some_and(|m| !m[i]) {
                continue;
            }
            let (cx, cy) = (fx[i], fy[i]);
            let mux = cx + 128.0;
            let muy = cy + 128.0;
            let sxx = fxx[i] - cx * cx;
            let syy = fyy[i] - cy * cy;
            let sxy = fxy[i] - cx * cy;
            let num = (2.0 * (mux * muy) + C1) * (2.0 * sxy + C2);
            let den = (mux * mux + muy * muy + C1) * (sxx + syy + C2);
            sum += (num / den) as f64;
            count += 1;
        }
    }
    (sum, count)
}

/// Collects per-frame [`Scores`] and gives their mean over frames.
#[derive(Clone, Debug, Default)]
pub struct Accumulator {
    psnr: f64,
    ssim: f64,
    snr: f64,
    count: usize,
}

impl Accumulator {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn push(&mut self, s: Scores) {
        self.psnr += s.psnr;
        self.ssim += s.ssim;
        self.snr += s.snr;
        self.count += 1;
    }

    /// Frames pushed so far.
    pub fn count(&self) -> usize {
        self.count
    }

    /// Arithmetic mean of each score over the frames pushed; `None` before the first push.
    pub fn mean(&self) -> Option<Scores> {
        if self.count == 0 {
            return None;
        }
        let n = self.count as f64;
        Some(Scores {
            psnr: self.psnr / n,
            ssim: self.ssim / n,
            snr: self.snr / n,
        })
    }
}

/// Rasterises a polygon (vertices in pixel coordinates, implicitly closed) into a
/// `width * height` mask. Pixel centres sit at integer coordinates: pixel (x, y) is inside
/// when the point (x, y) is, by the even-odd rule.
///
/// Points exactly on the boundary follow a half-open convention (an edge spans the rows
/// `min(y0, y1) <= y < max(y0, y1)`, a span covers `x_enter <= x < x_exit`), so an
/// axis-aligned square with integer corners and side `s` covers exactly `s²` pixels and
/// polygons sharing an edge never both claim a pixel.
pub fn polygon_mask(polygon: &[(f32, f32)], width: u32, height: u32) -> Vec<bool> {
    let (w, h) = (width as usize, height as usize);
    let mut mask = vec![false; w * h];
    if polygon.len() < 3 || w == 0 {
        return mask;
    }
    let mut xs: Vec<f64> = Vec::with_capacity(polygon.len());
    for (y, row) in mask.chunks_exact_mut(w).enumerate() {
        let yc = y as f64;
        xs.clear();
        for (i, &(x0, y0)) in polygon.iter().enumerate() {
            let (x1, y1) = polygon[(i + 1) % polygon.len()];
            let (x0, y0, x1, y1) = (x0 as f64, y0 as f64, x1 as f64, y1 as f64);
            if (y0 <= yc) != (y1 <= yc) {
                xs.push(x0 + (yc - y0) * (x1 - x0) / (y1 - y0));
            }
        }
        if xs.iter().any(|x| !x.is_finite()) {
            continue;
        }
        xs.sort_by(f64::total_cmp);
        for pair in xs.chunks_exact(2) {
            // First integer x >= enter, last integer x < exit, clipped to the row.
            let start = pair[0].ceil().max(0.0);
            let end = pair[1].ceil().min(w as f64);
            if start < end {
                row[start as usize..end as usize].fill(true);
            }
        }
    }
    mask
}

/// Fraction of its distance to the nose bridge (point 27) by which each brow point is raised.
pub const BROW_RAISE: f32 = 0.25;

/// The face region as a polygon from iBUG-68 landmarks (pixel coordinates, keyed by index).
///
/// The outline is the jaw line 0..=16 (ear to chin to ear) followed by the eyebrows from 26
/// back to 17, which closes it over the forehead. The brows sit below the hairline, so each
/// brow point is moved "up" by [`BROW_RAISE`] times its distance to the nose bridge point 27
/// — up meaning along the face's vertical axis, the direction from the chin (8) to the nose
/// bridge (27), so a tilted head gets a tilted forehead (straight up in the image when those
/// two points coincide). Inner brow ends thus move little and outer ends more, a rough
/// forehead curve. `None` when any of points 0..=27 is missing.
pub fn landmark_face_polygon(points: &BTreeMap<u32, (f32, f32)>) -> Option<Vec<(f32, f32)>> {
    let bridge = *points.get(&27)?;
    let chin = *points.get(&8)?;
    let (ux, uy) = (bridge.0 - chin.0, bridge.1 - chin.1);
    let len = (ux * ux + uy * uy).sqrt();
    let up = if len > f32::EPSILON && len.is_finite() {
        (ux / len, uy / len)
    } else {
        (0.0, -1.0)
    };
    let mut poly = Vec::with_capacity(27);
    for i in 0..=16u32 {
        poly.push(*points.get(&i)?);
    }
    for i in (17..=26u32).rev() {
        let (x, y) = *points.get(&i)?;
        let d = ((x - bridge.0).powi(2) + (y - bridge.1).powi(2)).sqrt();
        let lift = BROW_RAISE * d;
        poly.push((x + up.0 * lift, y + up.1 * lift));
    }
    Some(poly)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic textured plane: a smooth gradient plus pseudo-random detail in 40..=215.
    fn texture(w: usize, h: usize) -> Vec<u8> {
        let mut state = 0x1234_5678u32;
        (0..w * h)
            .map(|i| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                let (x, y) = (i % w, i / w);
                let base = 60 + (x * 60 / w) + (y * 40 / h);
                (base + (state % 56) as usize) as u8
            })
            .collect()
    }

    fn box_blur(src: &[u8], w: usize, h: usize, r: isize) -> Vec<u8> {
        let mut out = vec![0u8; w * h];
        for y in 0..h as isize {
            for x in 0..w as isize {
                let (mut s, mut n) = (0u32, 0u32);
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (xx, yy) = (x + dx, y + dy);
                        if xx >= 0 && yy >= 0 && xx < w as isize && yy < h as isize {
                            s += src[yy as usize * w + xx as usize] as u32;
                            n += 1;
                        }
                    }
                }
                out[y as usize * w + x as usize] = ((s + n / 2) / n) as u8;
            }
        }
        out
    }

    #[test]
    fn identical_planes() {
        let (w, h) = (37, 23);
        let a = texture(w, h);
        let s = frame_scores(&a, &a, w as u32, h as u32, None).unwrap();
        assert!((s.ssim - 1.0).abs() < 1e-9, "{s:?}");
        assert_eq!(s.psnr, SCORE_CAP_DB);
        assert_eq!(s.snr, SCORE_CAP_DB);
    }

    #[test]
    fn constant_offset_known_answers() {
        let (w, h) = (40, 30);
        let a = texture(w, h);
        let b: Vec<u8> = a.iter().map(|&v| v + 10).collect();
        let s = frame_scores(&a, &b, w as u32, h as u32, None).unwrap();
        let psnr = 20.0 * (255.0f64 / 10.0).log10();
        assert!((s.psnr - psnr).abs() < 1e-9, "{} vs {psnr}", s.psnr);
        let mean = a.iter().map(|&v| v as f64).sum::<f64>() / a.len() as f64;
        let snr = 20.0 * (mean / 10.0).log10();
        assert!((s.snr - snr).abs() < 1e-9, "{} vs {snr}", s.snr);
        // A pure luminance shift keeps the structure: SSIM stays high but below 1.
        assert!(s.ssim < 1.0 && s.ssim > 0.95, "{s:?}");
    }

    #[test]
    fn blurred_copy_has_low_ssim() {
        let (w, h) = (64, 48);
        let a = texture(w, h);
        let b = box_blur(&a, w, h, 4);
        let s = frame_scores(&a, &b, w as u32, h as u32, None).unwrap();
        assert!(s.ssim < 0.9 && s.ssim > 0.0, "{s:?}");
        assert!(s.psnr > 0.0 && s.psnr < SCORE_CAP_DB);
    }

    #[test]
    fn ssim_matches_direct_computation() {
        // Brute-force 2-D clipped, renormalised window at every pixel, in f64.
        let (w, h) = (19, 14);
        let a = texture(w, h);
        let b = box_blur(&a, w, h, 1);
        let k = gaussian_kernel();
        let mut total = 0f64;
        for y in 0..h {
            for x in 0..w {
                let (mut sw, mut mx, mut my, mut mxx, mut myy, mut mxy) =
                    (0f64, 0., 0., 0., 0., 0.);
                for yy in y.saturating_sub(RADIUS)..=(y + RADIUS).min(h - 1) {
                    for xx in x.saturating_sub(RADIUS)..=(x + RADIUS).min(w - 1) {
                        let kw = k[yy + RADIUS - y] as f64 * k[xx + RADIUS - x] as f64;
                        let (p, q) = (a[yy * w + xx] as f64, b[yy * w + xx] as f64);
                        sw += kw;
                        mx += kw * p;
                        my += kw * q;
                        mxx += kw * p * p;
                        myy += kw * q * q;
                        mxy += kw * p * q;
                    }
                }
                let (mx, my) = (mx / sw, my / sw);
                let (sxx, syy, sxy) = (mxx / sw - mx * mx, myy / sw - my * my, mxy / sw - mx * my);
                let (c1, c2) = (C1 as f64, C2 as f64);
                total += ((2.0 * mx * my + c1) * (2.0 * sxy + c2))
                    / ((mx * mx + my * my + c1) * (sxx + syy + c2));
            }
        }
        let want = total / (w * h) as f64;
        let got = frame_scores(&a, &b, w as u32, h as u32, None).unwrap().ssim;
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
    }

    #[test]
    fn mask_restricts_scores() {
        let (w, h) = (48, 40);
        let a = texture(w, h);
        let poly = [(10.0, 8.0), (38.0, 8.0), (38.0, 32.0), (10.0, 32.0)];
        let mask = polygon_mask(&poly, w as u32, h as u32);
        let mut b = box_blur(&a, w, h, 1);
        let base = frame_scores(&a, &b, w as u32, h as u32, Some(&mask)).unwrap();
        // Wreck everything far enough outside the mask that no SSIM window reaches it.
        for y in 0..h {
            for x in 0..w {
                let far = x + RADIUS < 10 || x > 38 + RADIUS || y + RADIUS < 8 || y > 32 + RADIUS;
                if far {
                    b[y * w + x] = 255 - b[y * w + x];
                }
            }
        }
        let after = frame_scores(&a, &b, w as u32, h as u32, Some(&mask)).unwrap();
        assert_eq!(base.psnr, after.psnr);
        assert_eq!(base.snr, after.snr);
        assert!((base.ssim - after.ssim).abs() < 1e-12);
        // Without the mask the damage shows.
        let full = frame_scores(&a, &b, w as u32, h as u32, None).unwrap();
        assert!(full.psnr < base.psnr - 3.0 && full.ssim < base.ssim);
    }

    #[test]
    fn errors_only_outside_mask_are_ignored() {
        let (w, h) = (32, 32);
        let a = texture(w, h);
        let mut b = a.clone();
        let mask = polygon_mask(
            &[(8.0, 8.0), (24.0, 8.0), (24.0, 24.0), (8.0, 24.0)],
            32,
            32,
        );
        for (v, &m) in b.iter_mut().zip(&mask) {
            if !m {
                *v = v.wrapping_add(77);
            }
        }
        let s = frame_scores(&a, &b, 32, 32, Some(&mask)).unwrap();
        assert_eq!(s.psnr, SCORE_CAP_DB);
        assert_eq!(s.snr, SCORE_CAP_DB);
    }

    #[test]
    fn invalid_inputs() {
        let a = vec![100u8; 12];
        assert!(frame_scores(&a, &a[..11], 4, 3, None).is_none());
        assert!(frame_scores(&a, &a, 4, 4, None).is_none());
        assert!(frame_scores(&a, &a, 4, 3, Some(&[false; 12])).is_none());
        assert!(frame_scores(&a, &a, 4, 3, Some(&[true; 11])).is_none());
        assert!(frame_scores(&[], &[], 0, 0, None).is_none());
        // A 1x1 picture still works (the window is clipped to a single pixel).
        assert!(frame_scores(&[50], &[50], 1, 1, None).is_some());
    }

    #[test]
    fn accumulator_means() {
        let mut acc = Accumulator::new();
        assert!(acc.mean().is_none());
        acc.push(Scores {
            psnr: 30.0,
            ssim: 0.8,
            snr: 20.0,
        });
        acc.push(Scores {
            psnr: 40.0,
            ssim: 1.0,
            snr: 30.0,
        });
        assert_eq!(acc.count(), 2);
        let m = acc.mean().unwrap();
        assert!((m.psnr - 35.0).abs() < 1e-12);
        assert!((m.ssim - 0.9).abs() < 1e-12);
        assert!((m.snr - 25.0).abs() < 1e-12);
    }

    #[test]
    fn polygon_mask_square_counts() {
        let count = |m: &[bool]| m.iter().filter(|&&b| b).count();
        // Integer corners: side 4 -> 16 pixels (half-open edges).
        let m = polygon_mask(&[(2.0, 2.0), (6.0, 2.0), (6.0, 6.0), (2.0, 6.0)], 10, 10);
        assert_eq!(count(&m), 16);
        for y in 0..10 {
            for x in 0..10 {
                assert_eq!(m[y * 10 + x], (2..6).contains(&x) && (2..6).contains(&y));
            }
        }
        // Half-pixel corners: centres 2..=5 inside -> 16 pixels, either winding.
        let m = polygon_mask(&[(1.5, 1.5), (1.5, 5.5), (5.5, 5.5), (5.5, 1.5)], 10, 10);
        assert_eq!(count(&m), 16);
        // Clipped by the image: only the part inside counts.
        let m = polygon_mask(
            &[(-5.0, -5.0), (3.0, -5.0), (3.0, 3.0), (-5.0, 3.0)],
            10,
            10,
        );
        assert_eq!(count(&m), 9);
        // Even-odd: a square with a square hole (traced as one self-touching ring).
        let ring = [
            (0.0, 0.0),
            (8.0, 0.0),
            (8.0, 8.0),
            (0.0, 8.0),
            (0.0, 0.0),
            (2.0, 2.0),
            (2.0, 6.0),
            (6.0, 6.0),
            (6.0, 2.0),
            (2.0, 2.0),
        ];
        assert_eq!(count(&polygon_mask(&ring, 10, 10)), 64 - 16);
        assert_eq!(count(&polygon_mask(&[(0.0, 0.0), (5.0, 5.0)], 10, 10)), 0);
    }

    #[test]
    fn face_polygon_from_landmarks() {
        let mut pts = BTreeMap::new();
        // Jaw: a U from (10, 40) down to the chin (50, 90) and up to (90, 40).
        for i in 0..=16u32 {
            let t = i as f32 / 16.0 * std::f32::consts::PI;
            pts.insert(i, (50.0 - 40.0 * t.cos(), 40.0 + 50.0 * t.sin()));
        }
        for i in 17..=26u32 {
            pts.insert(i, (14.0 + (i - 17) as f32 * 8.0, 30.0));
        }
        pts.insert(27, (50.0, 35.0));
        let poly = landmark_face_polygon(&pts).unwrap();
        assert_eq!(poly.len(), 27);
        assert_eq!(poly[0], pts[&0]);
        assert_eq!(poly[16], pts[&16]);
        // Point 26 comes first among the brows, raised (smaller y) by 0.25 x its distance to 27.
        let (x26, y26) = pts[&26];
        let d = ((x26 - 50.0f32).powi(2) + (y26 - 35.0f32).powi(2)).sqrt();
        assert!((poly[17].0 - x26).abs() < 1e-4);
        assert!((poly[17].1 - (y26 - 0.25 * d)).abs() < 1e-4);
        assert_eq!(poly[26].0, pts[&17].0);
        let mask = polygon_mask(&poly, 100, 100);
        assert!(mask[60 * 100 + 50] && mask[30 * 100 + 50] && !mask[95 * 100 + 50]);
        pts.remove(&27);
        assert!(landmark_face_polygon(&pts).is_none());
    }
}
