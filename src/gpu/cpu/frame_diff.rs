//! CPU twin of `shaders/frame_diff.wgsl`: background-compensated, thresholded frame difference
//! for a pan/tilt camera (thesis §3.2.1–3.2.2, eqs. 3.5–3.6).
//!
//! For a pixel centre (px, py) of the current frame, `x = px - cx`, `y = py - cy`, and with
//! `s = sin(theta)`, `c = cos(theta)`, `a = alpha`, `g = gamma`:
//!
//! ```text
//! den = -a c x + g y + f
//! x_{t-1} = f (x + a s y + f a c) / den
//! y_{t-1} = f (-a s x + y - f g) / den
//! ```
//!
//! We evaluate the algebraically identical displacement form
//!
//! ```text
//! dx = (f a s y + f f a c + a c x x - g x y) / den
//! dy = (-f a s x - f f g + a c x y - g y y) / den
//! source = (px + dx, py + dy)
//! ```
//!
//! because `f (x + ...) / den - x` cancels catastrophically for small motions, and the plain
//! form does not return exactly (px, py) for a still camera: the round trip through `- cx`,
//! `* f / den` and `+ cx` moves integer positions by an ulp, which turns exact bilinear reads
//! into interpolations and drops the last row/column as "outside". When `a == 0 && g == 0` the
//! warp is the identity (whatever f, including the f = 0 of `CameraMotion::default()`).
//! Otherwise `den <= 0` (or NaN) means the point is behind the camera: no source.
//!
//! The source must lie in `[0, w-1] x [0, h-1]` of `prev` (inclusive); it is then sampled by
//! [`bilinear`] (clamp-to-edge neighbours). Points without a valid source give 0 in both
//! [`compensate`] and [`frame_difference`].

use crate::gpu::types::{CameraMotion, Mask, Plane};

/// Per-call constants of the warp, so the per-pixel work has no trigonometry.
#[derive(Clone, Copy, Debug)]
struct Warp {
    identity: bool,
    f: f32,
    g: f32,
    as_: f32,
    ac: f32,
    cx: f32,
    cy: f32,
}

impl Warp {
    fn new(cam: &CameraMotion) -> Self {
        let (s, c) = cam.theta.sin_cos();
        Warp {
            identity: cam.alpha == 0.0 && cam.gamma == 0.0,
            f: cam.f,
            g: cam.gamma,
            as_: cam.alpha * s,
            ac: cam.alpha * c,
            cx: cam.cx,
            cy: cam.cy,
        }
    }

    #[inline]
    fn source(&self, px: f32, py: f32) -> Option<(f32, f32)> {
        if self.identity {
            return Some((px, py));
        }
        let (f, g, as_, ac) = (self.f, self.g, self.as_, self.ac);
        let x = px - self.cx;
        let y = py - self.cy;
        let den = -ac * x + g * y + f;
        if den.is_nan() || den <= 0.0 {
            return None;
        }
        let dx = (f * as_ * y + f * f * ac + ac * x * x - g * x * y) / den;
        let dy = (-f * as_ * x - f * f * g + ac * x * y - g * y * y) / den;
        Some((px + dx, py + dy))
    }
}

/// Where the scene point seen at pixel (x, y) of the current frame was in the previous frame
/// (eqs. 3.5–3.6, absolute pixel coordinates). `None` when it was behind the camera
/// (`den <= 0`); whether it lies inside the previous image is for the caller to check.
pub fn warp_point(cam: &CameraMotion, x: f32, y: f32) -> Option<(f32, f32)> {
    Warp::new(cam).source(x, y)
}

/// Bilinear sample of `p` at (x, y) with clamp-to-edge neighbours; 0 for an empty plane.
///
/// With `x0 = floor(x)`, `fx = x - x0` (same for y) and `p(i, j)` clamped:
/// `top = p(x0,y0) (1-fx) + p(x0+1,y0) fx`, `bot` likewise on row y0+1,
/// result `top (1-fy) + bot fy` — WGSL's `mix`, so integer positions return samples exactly.
pub fn bilinear(p: &Plane, x: f32, y: f32) -> f32 {
    if p.width == 0 || p.height == 0 {
        return 0.0;
    }
    let xf = x.floor();
    let yf = y.floor();
    let (fx, fy) = (x - xf, y - yf);
    // `as` saturates (NaN -> 0), so huge or non-finite positions just clamp to the edge.
    let (x0, y0) = (xf as i64, yf as i64);
    let (wm, hm) = (p.width as i64 - 1, p.height as i64 - 1);
    let xa = x0.clamp(0, wm) as usize;
    let xb = x0.saturating_add(1).clamp(0, wm) as usize;
    let ya = y0.clamp(0, hm) as usize;
    let yb = y0.saturating_add(1).clamp(0, hm) as usize;
    let w = p.width as usize;
    let (p00, p10) = (p.data[ya * w + xa], p.data[ya * w + xb]);
    let (p01, p11) = (p.data[yb * w + xa], p.data[yb * w + xb]);
    let top = p00 * (1.0 - fx) + p10 * fx;
    let bot = p01 * (1.0 - fx) + p11 * fx;
    top * (1.0 - fy) + bot * fy
}

/// `prev` sampled at the warped position of pixel (px, py), or None when there is no source.
#[inline]
fn sample(prev: &Plane, warp: &Warp, px: u32, py: u32) -> Option<f32> {
    let (sx, sy) = warp.source(px as f32, py as f32)?;
    let inside = sx >= 0.0
        && sx <= (prev.width as f32 - 1.0)
        && sy >= 0.0
        && sy <= (prev.height as f32 - 1.0);
    inside.then(|| bilinear(prev, sx, sy))
}

/// The previous frame warped onto the current one's pixel grid (0 where the source point
/// is outside `prev` or behind the camera).
pub fn compensate(prev: &Plane, cam: &CameraMotion) -> Plane {
    let warp = Warp::new(cam);
    let mut out = Plane::new(prev.width, prev.height);
    let w = prev.width as usize;
    for py in 0..prev.height {
        for px in 0..prev.width {
            out.data[py as usize * w + px as usize] = sample(prev, &warp, px, py).unwrap_or(0.0);
        }
    }
    out
}

/// 1 where `|cur - compensate(prev)| > threshold` and the source point lies inside `prev`.
/// The output has `cur`'s size; `prev` is sampled in its own bounds, so sizes need not match.
pub fn frame_difference(prev: &Plane, cur: &Plane, cam: &CameraMotion, threshold: f32) -> Mask {
    let warp = Warp::new(cam);
    let mut out = Mask::new(cur.width, cur.height);
    let w = cur.width as usize;
    for py in 0..cur.height {
        for px in 0..cur.width {
            let i = py as usize * w + px as usize;
            let hit =
                sample(prev, &warp, px, py).is_some_and(|s| (cur.data[i] - s).abs() > threshold);
            out.data[i] = hit as u8;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(w: u32, h: u32, x0: u32, y0: u32, size: u32, v: f32) -> Plane {
        let mut p = Plane::new(w, h);
        for y in y0..y0 + size {
            for x in x0..x0 + size {
                p.data[(y * w + x) as usize] = v;
            }
        }
        p
    }

    #[test]
    fn still_camera_is_plain_difference() {
        let (w, h) = (20u32, 16u32);
        let prev = square(w, h, 3, 4, 6, 255.0);
        let cur = square(w, h, 5, 5, 6, 255.0);
        for cam in [
            CameraMotion::default(),
            CameraMotion {
                f: 500.0,
                theta: 0.7,
                alpha: 0.0,
                gamma: 0.0,
                cx: 9.5,
                cy: 7.5,
            },
        ] {
            let d = frame_difference(&prev, &cur, &cam, 10.0);
            for y in 0..h {
                for x in 0..w {
                    let a = prev.get(x, y) > 0.0;
                    let b = cur.get(x, y) > 0.0;
                    assert_eq!(d.get(x, y), a != b, "({x},{y})");
                }
            }
            assert_eq!(compensate(&prev, &cam), prev);
        }
    }

    #[test]
    fn bilinear_reads() {
        let p = Plane::from_vec(3, 2, vec![0.0, 10.0, 20.0, 30.0, 40.0, 50.0]);
        assert_eq!(bilinear(&p, 1.0, 1.0), 40.0);
        assert_eq!(bilinear(&p, 2.0, 1.0), 50.0);
        assert!((bilinear(&p, 0.5, 0.5) - 20.0).abs() < 1e-5);
        assert!((bilinear(&p, 1.25, 0.0) - 12.5).abs() < 1e-5);
        // Clamp-to-edge outside.
        assert_eq!(bilinear(&p, -3.0, -3.0), 0.0);
        assert_eq!(bilinear(&p, 9.0, 0.5), 35.0);
        // Non-finite positions must not panic (the value is meaningless).
        let _ = bilinear(&p, f32::INFINITY, f32::NAN);
        assert_eq!(bilinear(&Plane::new(0, 0), 0.0, 0.0), 0.0);
        assert!((bilinear(&Plane::from_vec(1, 1, vec![4.0]), 0.3, 7.0) - 4.0).abs() < 1e-6);
    }

    #[test]
    fn warp_matches_position_form() {
        let cam = CameraMotion {
            f: 500.0,
            theta: 0.1,
            alpha: 0.01,
            gamma: -0.005,
            cx: 80.0,
            cy: 60.0,
        };
        for &(px, py) in &[
            (0.0f32, 0.0f32),
            (80.0, 60.0),
            (159.0, 119.0),
            (13.0, 101.0),
        ] {
            let (sx, sy) = warp_point(&cam, px, py).unwrap();
            let (f, a, g) = (cam.f as f64, cam.alpha as f64, cam.gamma as f64);
            let (s, c) = (cam.theta as f64).sin_cos();
            let (x, y) = (px as f64 - cam.cx as f64, py as f64 - cam.cy as f64);
            let den = -a * c * x + g * y + f;
            let ex = f * (x + a * s * y + f * a * c) / den + cam.cx as f64;
            let ey = f * (-a * s * x + y - f * g) / den + cam.cy as f64;
            assert!((sx as f64 - ex).abs() < 1e-4 && (sy as f64 - ey).abs() < 1e-4);
        }
        // Behind the camera.
        let cam = CameraMotion {
            f: 1.0,
            theta: 0.0,
            alpha: 1.0,
            gamma: 0.0,
            cx: 0.0,
            cy: 0.0,
        };
        assert_eq!(warp_point(&cam, 5.0, 0.0), None);
    }

    fn scene(x: f32, y: f32) -> f32 {
        use std::f32::consts::TAU;
        128.0
            + 60.0 * (TAU * x / 57.0 + 0.3).sin() * (TAU * y / 49.0).cos()
            + 40.0 * (TAU * (x - y) / 83.0).sin()
    }

    #[test]
    fn synthetic_pan_is_compensated() {
        let (w, h) = (160u32, 120u32);
        let cam = CameraMotion {
            f: 500.0,
            theta: 0.1,
            alpha: 0.01,
            gamma: -0.005,
            cx: 79.5,
            cy: 59.5,
        };
        // prev shows the scene on its own grid; the current pixel (x, y) shows the scene point
        // that was at warp_point(x, y) in prev.
        let prev = Plane::from_vec(
            w,
            h,
            (0..w * h)
                .map(|i| scene((i % w) as f32, (i / w) as f32))
                .collect(),
        );
        let mut cur = Plane::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let (sx, sy) = warp_point(&cam, x as f32, y as f32).unwrap();
                cur.data[(y * w + x) as usize] = scene(sx, sy);
            }
        }
        let comp = compensate(&prev, &cam);
        let margin = 12;
        let (mut sum, mut n) = (0.0f64, 0usize);
        for y in margin..h - margin {
            for x in margin..w - margin {
                sum += (comp.get(x, y) - cur.get(x, y)).abs() as f64;
                n += 1;
            }
        }
        let mad = sum / n as f64;
        assert!(mad < 0.5, "mean abs diff {mad}");

        let thr = 2.0;
        assert_eq!(frame_difference(&prev, &cur, &cam, thr).count(), 0);
        // Without compensation the motion (about 5 px right, 2.5 px down) is plainly visible.
        let still = CameraMotion {
            alpha: 0.0,
            gamma: 0.0,
            ..cam
        };
        assert!(frame_difference(&prev, &cur, &still, thr).count() > (w * h / 4) as usize);
        // The strip that entered the view has no source in prev.
        assert!(
            comp.get(w - 1, 10) == 0.0 && comp.get(10, h - 1) == 0.0 && comp.get(10, 10) != 0.0
        );
    }

    #[test]
    fn tiny_images() {
        let p = Plane::from_vec(1, 1, vec![3.0]);
        let q = Plane::from_vec(1, 1, vec![9.0]);
        let cam = CameraMotion {
            f: 500.0,
            theta: 0.0,
            alpha: 0.0,
            gamma: 0.0,
            cx: 0.0,
            cy: 0.0,
        };
        assert_eq!(frame_difference(&p, &q, &cam, 1.0).data, vec![1]);
        assert_eq!(frame_difference(&p, &q, &cam, 6.0).data, vec![0]);
        let moving = CameraMotion { alpha: 0.01, ..cam };
        assert_eq!(frame_difference(&p, &q, &moving, 1.0).data, vec![0]);
        assert_eq!(compensate(&p, &moving).data, vec![0.0]);
    }
}
