//! CPU twin of `shaders/sobel.wgsl`: 3x3 Sobel gradient magnitude, normalised to [0, 1].
//!
//! With `p(x, y)` read clamp-to-edge, evaluated in this order in f32:
//!
//! ```text
//! gx = (p(x+1,y-1) + 2 p(x+1,y) + p(x+1,y+1)) - (p(x-1,y-1) + 2 p(x-1,y) + p(x-1,y+1))
//! gy = (p(x-1,y+1) + 2 p(x,y+1) + p(x+1,y+1)) - (p(x-1,y-1) + 2 p(x,y-1) + p(x+1,y-1))
//! m  = sqrt(gx * gx + gy * gy);  out = m / max(m)   (all 0 when max(m) == 0)
//! ```
//!
//! Dividing (rather than multiplying by 1/max) makes the maximum exactly 1.

use crate::gpu::types::Plane;

/// Unnormalised gradient magnitude, the first pass of [`sobel_magnitude`].
pub fn sobel_raw(p: &Plane) -> Plane {
    let (w, h) = (p.width as usize, p.height as usize);
    let mut out = vec![0.0f32; w * h];
    if w == 0 || h == 0 {
        return Plane::from_vec(p.width, p.height, out);
    }
    for y in 0..h {
        let up = &p.data[y.saturating_sub(1) * w..][..w];
        let mid = &p.data[y * w..][..w];
        let dn = &p.data[(y + 1).min(h - 1) * w..][..w];
        let orow = &mut out[y * w..][..w];
        for (x, o) in orow.iter_mut().enumerate() {
            let xm = x.saturating_sub(1);
            let xp = (x + 1).min(w - 1);
            let gx = (up[xp] + 2.0 * mid[xp] + dn[xp]) - (up[xm] + 2.0 * mid[xm] + dn[xm]);
            let gy = (dn[xm] + 2.0 * dn[x] + dn[xp]) - (up[xm] + 2.0 * up[x] + up[xp]);
            *o = (gx * gx + gy * gy).sqrt();
        }
    }
    Plane::from_vec(p.width, p.height, out)
}

/// Sobel magnitude divided by its maximum over the image (all zero for a flat image).
pub fn sobel_magnitude(p: &Plane) -> Plane {
    let mut m = sobel_raw(p);
    let max = m.data.iter().fold(0.0f32, |a, &b| a.max(b));
    if max > 0.0 {
        for v in &mut m.data {
            *v /= max;
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vertical_step() {
        let (w, h) = (10u32, 6u32);
        let p = Plane::from_vec(
            w,
            h,
            (0..w * h)
                .map(|i| if i % w >= 5 { 100.0 } else { 0.0 })
                .collect(),
        );
        let s = sobel_magnitude(&p);
        for y in 0..h {
            for x in 0..w {
                let want = if x == 4 || x == 5 { 1.0 } else { 0.0 };
                assert_eq!(s.get(x, y), want, "({x},{y})");
            }
        }
        assert_eq!(sobel_raw(&p).get(4, 0), 400.0);
    }

    #[test]
    fn horizontal_step_and_diagonal() {
        let (w, h) = (5u32, 8u32);
        let p = Plane::from_vec(
            w,
            h,
            (0..w * h)
                .map(|i| if i / w >= 3 { 1.0 } else { 0.0 })
                .collect(),
        );
        let s = sobel_magnitude(&p);
        for x in 0..w {
            assert_eq!(s.get(x, 2), 1.0);
            assert_eq!(s.get(x, 3), 1.0);
            assert_eq!(s.get(x, 0), 0.0);
            assert_eq!(s.get(x, 7), 0.0);
        }
        // A linear ramp in x + y has |g| = sqrt(2) * 8 everywhere inside.
        let q = Plane::from_vec(6, 6, (0..36).map(|i| (i % 6 + i / 6) as f32).collect());
        let r = sobel_raw(&q);
        assert!((r.get(2, 3) - 8.0 * 2f32.sqrt()).abs() < 1e-5);
    }

    #[test]
    fn flat_and_tiny_images() {
        let flat = Plane::from_vec(4, 3, vec![7.0; 12]);
        assert!(sobel_magnitude(&flat).data.iter().all(|&v| v == 0.0));
        let one = Plane::from_vec(1, 1, vec![5.0]);
        assert_eq!(sobel_magnitude(&one).data, vec![0.0]);
        let col = Plane::from_vec(1, 3, vec![0.0, 1.0, 2.0]);
        let s = sobel_magnitude(&col);
        assert_eq!(s.data[1], 1.0);
        assert_eq!(sobel_magnitude(&Plane::new(3, 0)).data.len(), 0);
    }
}
