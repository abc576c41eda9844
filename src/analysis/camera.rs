//! Camera-rotation estimation for background compensation (§3.2.1).
//!
//! The thesis reads (α, γ) off its pan/tilt unit; a webcam reports nothing, so the angles are
//! estimated from the frames: a robust coarse translation search on a downsampled pair gives
//! the first guess (for small angles eq. 3.5 is a shift of f·α·cosθ, eq. 3.6 one of −f·γ), then
//! Gauss–Newton on the exact warp of eqs. 3.5–3.6 refines (α, γ) with a trimmed residual so the
//! moving speaker does not pull the estimate.

use crate::gpu::cpu::frame_diff::{bilinear, warp_point};
use crate::gpu::{CameraMotion, Plane};

/// Focal length and inclination used when the camera is not calibrated.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraIntrinsics {
    pub f: f32,
    pub theta: f32,
}

impl CameraIntrinsics {
    /// A typical webcam: about 60° horizontal field of view, level.
    pub fn default_for(width: u32) -> Self {
        Self {
            f: 0.866 * width as f32,
            theta: 0.0,
        }
    }

    pub fn motion(&self, width: u32, height: u32, alpha: f32, gamma: f32) -> CameraMotion {
        CameraMotion {
            f: self.f,
            theta: self.theta,
            alpha,
            gamma,
            cx: (width as f32 - 1.0) * 0.5,
            cy: (height as f32 - 1.0) * 0.5,
        }
    }
}

fn downsample(p: &Plane, s: u32) -> Plane {
    let w = (p.width / s).max(1);
    let h = (p.height / s).max(1);
    let mut out = Plane::new(w, h);
    let inv = 1.0 / (s * s) as f32;
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for dy in 0..s {
                for dx in 0..s {
                    acc += p.get_clamped((x * s + dx) as i32, (y * s + dy) as i32);
                }
            }
            out.data[(y * w + x) as usize] = acc * inv;
        }
    }
    out
}

/// Mean of the smallest `keep` fraction of values (a trimmed L1 cost).
fn trimmed_mean(v: &mut [f32], keep: f32) -> f32 {
    if v.is_empty() {
        return f32::INFINITY;
    }
    let k = ((v.len() as f32 * keep) as usize).clamp(1, v.len());
    v.select_nth_unstable_by(k - 1, |a, b| a.total_cmp(b));
    v[..k].iter().sum::<f32>() / k as f32
}

/// Integer shift (dx, dy) with prev(x + dx, y + dy) ≈ cur(x, y), by exhaustive trimmed-SAD search.
fn coarse_shift(prev: &Plane, cur: &Plane, radius: i32) -> (i32, i32) {
    let (w, h) = (cur.width as i32, cur.height as i32);
    let mut best = (0, 0);
    let mut best_cost = f32::INFINITY;
    let mut buf = Vec::with_capacity((w * h) as usize);
    for dy in -radius..=radius {
        for dx in -radius..=radius {
            buf.clear();
            for y in radius..h - radius {
                for x in radius..w - radius {
                    let a = cur.data[(y * w + x) as usize];
                    let b = prev.data[((y + dy) * w + x + dx) as usize];
                    buf.push((a - b).abs());
                }
            }
            // Ties (flat images) prefer the smallest shift, so a still camera stays at zero.
            let cost = trimmed_mean(&mut buf, 0.5) + 1e-4 * (dx * dx + dy * dy) as f32;
            if cost < best_cost {
                best_cost = cost;
                best = (dx, dy);
            }
        }
    }
    best
}

/// Estimate the pan α and tilt γ that carried `prev` to `cur` (see module doc).
pub fn estimate_rotation(prev: &Plane, cur: &Plane, intr: &CameraIntrinsics) -> CameraMotion {
    let (w, h) = (cur.width, cur.height);
    let mut cam = intr.motion(w, h, 0.0, 0.0);
    if w < 16 || h < 16 || prev.width != w || prev.height != h {
        return cam;
    }
    let scale = (w / 80).max(1);
    let (ps, cs) = (downsample(prev, scale), downsample(cur, scale));
    let radius = (ps.width.min(ps.height) as i32 / 8).clamp(1, 8);
    let (dx, dy) = coarse_shift(&ps, &cs, radius);
    let cos_t = intr.theta.cos().max(1e-3);
    cam.alpha = dx as f32 * scale as f32 / (intr.f * cos_t);
    cam.gamma = -(dy as f32) * scale as f32 / intr.f;
    refine(prev, cur, &mut cam);
    cam
}

/// Gauss–Newton on (α, γ) with numerical warp Jacobians and a 60 % trimmed residual set.
fn refine(prev: &Plane, cur: &Plane, cam: &mut CameraMotion) {
    let (w, h) = (cur.width as i32, cur.height as i32);
    let step = ((w.min(h)) / 120).max(1) as usize;
    let border = (w.min(h) / 16).max(2);
    let eps = 1e-4f32;
    for _ in 0..10 {
        let mut samples: Vec<(f32, f32, f32)> = Vec::new(); // (residual, j_alpha, j_gamma)
        for y in (border..h - border).step_by(step) {
            for x in (border..w - border).step_by(step) {
                let (xf, yf) = (x as f32, y as f32);
                let Some((sx, sy)) = warp_point(cam, xf, yf) else {
                    continue;
                };
                if sx < 1.0 || sy < 1.0 || sx > (w - 2) as f32 || sy > (h - 2) as f32 {
                    continue;
                }
                let gx = 0.5 * (bilinear(prev, sx + 1.0, sy) - bilinear(prev, sx - 1.0, sy));
                let gy = 0.5 * (bilinear(prev, sx, sy + 1.0) - bilinear(prev, sx, sy - 1.0));
                if gx * gx + gy * gy < 1.0 {
                    continue;
                }
                let mut ca = *cam;
                ca.alpha += eps;
                let mut cg = *cam;
                cg.gamma += eps;
                let (Some(pa), Some(pg)) = (warp_point(&ca, xf, yf), warp_point(&cg, xf, yf))
                else {
                    continue;
                };
                let ja = (gx * (pa.0 - sx) + gy * (pa.1 - sy)) / eps;
                let jg = (gx * (pg.0 - sx) + gy * (pg.1 - sy)) / eps;
                let r = cur.data[(y * w + x) as usize] - bilinear(prev, sx, sy);
                samples.push((r, ja, jg));
            }
        }
        if samples.len() < 16 {
            return;
        }
        let mut abs: Vec<f32> = samples.iter().map(|s| s.0.abs()).collect();
        let k = (abs.len() * 6 / 10).max(1);
        abs.select_nth_unstable_by(k - 1, |a, b| a.total_cmp(b));
        let cut = abs[k - 1].max(1e-3);
        let (mut aa, mut ag, mut gg, mut ba, mut bg) = (0f64, 0f64, 0f64, 0f64, 0f64);
        for &(r, ja, jg) in samples.iter().filter(|s| s.0.abs() <= cut) {
            let (r, ja, jg) = (r as f64, ja as f64, jg as f64);
            aa += ja * ja;
            ag += ja * jg;
            gg += jg * jg;
            ba += ja * r;
            bg += jg * r;
        }
        let det = aa * gg - ag * ag;
        if det.abs() < 1e-12 {
            return;
        }
        // Minimise Σ (r - J·δ)^2: δ = (JᵀJ)⁻¹ Jᵀ r.
        let da = (gg * ba - ag * bg) / det;
        let dg = (aa * bg - ag * ba) / det;
        cam.alpha += da as f32;
        cam.gamma += dg as f32;
        if (da.abs() + dg.abs()) * (cam.f as f64) < 1e-3 {
            return;
        }
    }
}

/// Mean distance (px) between where two camera motions send the pixels of a `width × height`
/// frame: the "residual motion" left by compensating with `est` when `truth` happened.
pub fn mean_residual_motion(
    truth: &CameraMotion,
    est: &CameraMotion,
    width: u32,
    height: u32,
) -> f32 {
    let mut acc = 0.0f64;
    let mut n = 0usize;
    for y in (0..height).step_by(4) {
        for x in (0..width).step_by(4) {
            if let (Some(a), Some(b)) = (
                warp_point(truth, x as f32, y as f32),
                warp_point(est, x as f32, y as f32),
            ) {
                acc += (((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)) as f64).sqrt();
                n += 1;
            }
        }
    }
    if n == 0 {
        0.0
    } else {
        (acc / n as f64) as f32
    }
}

/// The frame a camera sees after rotating by `cam` from where it saw `prev`:
/// cur(x) = prev(warp(x)) by eqs. 3.5–3.6 (0 where the source point is undefined). Used to make
/// synthetic pan/tilt sequences with known angles.
pub fn simulate_rotation(prev: &Plane, cam: &CameraMotion) -> Plane {
    let mut cur = Plane::new(prev.width, prev.height);
    for y in 0..prev.height {
        for x in 0..prev.width {
            if let Some((sx, sy)) = warp_point(cam, x as f32, y as f32) {
                cur.data[(y * prev.width + x) as usize] = bilinear(prev, sx, sy);
            }
        }
    }
    cur
}
