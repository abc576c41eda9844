//! CPU twin of `shaders/color.wgsl`: RGBA8 to the five colour planes of §3.3/§3.4.
//!
//! All arithmetic is f32 and is written in the order the WGSL must use, so the two agree to
//! the last ulp or close to it. Per pixel, with R, G, B the bytes as f32 (0..255):
//!
//! ```text
//! y = 0.299 * R + 0.587 * G + 0.114 * B
//! u = 128 + (-0.168736 * R - 0.331264 * G + 0.5 * B)
//! v = 128 + (0.5 * R - 0.418688 * G - 0.081312 * B)
//! ```
//!
//! HSV uses r = R / 255, g = G / 255, b = B / 255 (division, not multiplication by 1/255):
//!
//! ```text
//! mx = max(r, g, b); mn = min(r, g, b); d = mx - mn
//! sat = d / mx, or 0 when mx == 0
//! hue: d == 0        -> t = 0
//!      mx == r       -> t = (g - b) / d; if t < 0 { t += 6 }     (the "mod 6")
//!      mx == g       -> t = (b - r) / d + 2
//!      otherwise     -> t = (r - g) / d + 4
//!      h = t / 6; if h >= 1 { h -= 1 }                            (keeps h in [0, 1))
//! ```
//!
//! The branches are tested in that order, so ties (e.g. yellow, r == g) take the red branch.
//! The final wrap matters: t = -tiny + 6 rounds to 6.0 in f32 and would give h = 1.

use crate::gpu::types::{ColorPlanes, Plane};

/// Hue and saturation of one pixel, inputs in 0..1; see the module doc for the formulas.
#[inline]
pub fn hue_sat(r: f32, g: f32, b: f32) -> (f32, f32) {
    let mx = r.max(g).max(b);
    let mn = r.min(g).min(b);
    let d = mx - mn;
    let sat = if mx == 0.0 { 0.0 } else { d / mx };
    let t = if d == 0.0 {
        0.0
    } else if mx == r {
        let t = (g - b) / d;
        if t < 0.0 {
            t + 6.0
        } else {
            t
        }
    } else if mx == g {
        (b - r) / d + 2.0
    } else {
        (r - g) / d + 4.0
    };
    let mut h = t / 6.0;
    if h >= 1.0 {
        h -= 1.0;
    }
    (h, sat)
}

/// The Y plane alone of an RGBA8 frame (the `y` of `color_planes`), for the face detector
/// and the tests that want luminance without the other four planes.
pub fn luma(rgba: &[u8], width: u32, height: u32) -> Plane {
    let data = rgba
        .chunks_exact(4)
        .map(|p| yuv(p[0] as f32, p[1] as f32, p[2] as f32).0)
        .collect();
    Plane::from_vec(width, height, data)
}

/// BT.601 full-range Y, U, V of one pixel, inputs in 0..255.
#[inline]
pub fn yuv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let y = 0.299 * r + 0.587 * g + 0.114 * b;
    let u = 128.0 + (-0.168736 * r - 0.331264 * g + 0.5 * b);
    let v = 128.0 + (0.5 * r - 0.418688 * g - 0.081312 * b);
    (y, u, v)
}

/// RGBA8 (row-major, alpha ignored) to Y, U, V, hue and saturation planes.
///
/// Panics if `rgba` holds fewer than `width * height * 4` bytes (a caller bug, not an odd
/// size); extra trailing bytes are ignored.
pub fn color_planes(rgba: &[u8], width: u32, height: u32) -> ColorPlanes {
    let n = width as usize * height as usize;
    assert!(
        rgba.len() >= n * 4,
        "rgba buffer too short: {} bytes for {width}x{height}",
        rgba.len()
    );
    let mut y = Vec::with_capacity(n);
    let mut u = Vec::with_capacity(n);
    let mut v = Vec::with_capacity(n);
    let mut hue = Vec::with_capacity(n);
    let mut sat = Vec::with_capacity(n);
    for px in rgba[..n * 4].chunks_exact(4) {
        let (r, g, b) = (px[0] as f32, px[1] as f32, px[2] as f32);
        let (py, pu, pv) = yuv(r, g, b);
        let (ph, ps) = hue_sat(r / 255.0, g / 255.0, b / 255.0);
        y.push(py);
        u.push(pu);
        v.push(pv);
        hue.push(ph);
        sat.push(ps);
    }
    ColorPlanes {
        y: Plane::from_vec(width, height, y),
        u: Plane::from_vec(width, height, u),
        v: Plane::from_vec(width, height, v),
        hue: Plane::from_vec(width, height, hue),
        sat: Plane::from_vec(width, height, sat),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one(r: u8, g: u8, b: u8) -> [f32; 5] {
        let c = color_planes(&[r, g, b, 17], 1, 1);
        [
            c.y.data[0],
            c.u.data[0],
            c.v.data[0],
            c.hue.data[0],
            c.sat.data[0],
        ]
    }

    fn close(a: [f32; 5], b: [f32; 5]) {
        for (x, y) in a.iter().zip(b.iter()) {
            assert!((x - y).abs() < 1e-3, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn primaries_and_grays() {
        close(one(255, 0, 0), [76.245, 84.97232, 255.5, 0.0, 1.0]);
        close(
            one(0, 255, 0),
            [149.685, 43.52768, 21.23456, 1.0 / 3.0, 1.0],
        );
        close(one(0, 0, 255), [29.07, 255.5, 107.26544, 2.0 / 3.0, 1.0]);
        close(one(128, 128, 128), [128.0, 128.0, 128.0, 0.0, 0.0]);
        close(one(0, 0, 0), [0.0, 128.0, 128.0, 0.0, 0.0]);
        close(one(255, 255, 255), [255.0, 128.0, 128.0, 0.0, 0.0]);
    }

    #[test]
    fn hue_branches_and_wrap() {
        // Yellow ties r and g: the red branch wins.
        assert!((one(255, 255, 0)[3] - 1.0 / 6.0).abs() < 1e-6);
        assert!((one(0, 255, 255)[3] - 0.5).abs() < 1e-6);
        // Magenta needs the mod-6 wrap of a negative (g - b) / d.
        assert!((one(255, 0, 255)[3] - 5.0 / 6.0).abs() < 1e-6);
        // Half-saturated orange-ish.
        let c = one(200, 150, 100);
        assert!((c[3] - (50.0 / 100.0) / 6.0).abs() < 1e-6);
        assert!((c[4] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn hue_always_in_unit_interval() {
        for r in (0..=255).step_by(5) {
            for g in (0..=255).step_by(5) {
                for b in (0..=255).step_by(5) {
                    let (h, s) = hue_sat(r as f32 / 255.0, g as f32 / 255.0, b as f32 / 255.0);
                    assert!((0.0..1.0).contains(&h), "{r} {g} {b} -> {h}");
                    assert!((0.0..=1.0).contains(&s));
                }
            }
        }
        // A red with a hair of blue: t is a tiny negative number, 6 + t rounds to 6.
        let (h, _) = hue_sat(1.0, 0.0, 1e-9);
        assert!((0.0..1.0).contains(&h));
    }

    #[test]
    fn layout_is_row_major_and_alpha_ignored() {
        let rgba = [255, 0, 0, 0, 0, 255, 0, 255, 0, 0, 255, 9];
        let c = color_planes(&rgba, 3, 1);
        assert_eq!((c.y.width, c.y.height), (3, 1));
        assert!((c.hue.data[1] - 1.0 / 3.0).abs() < 1e-6);
        assert!((c.hue.data[2] - 2.0 / 3.0).abs() < 1e-6);
    }
}
