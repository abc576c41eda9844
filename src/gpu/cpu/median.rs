//! CPU twin of `shaders/median.wgsl`: n x n median, window clipped to the image.
//!
//! Half-width `r = n / 2` as in `morphology.rs`. With `c` in-image samples the result is the
//! element of rank `(c - 1) / 2` (0-based) in ascending order: the middle one for odd `c`, the
//! lower of the two middle ones for even `c` (which only happens at clipped borders).
//! Ordering is `f32::total_cmp`, so NaNs sort above +inf instead of poisoning the selection.

use crate::gpu::types::Plane;

/// n x n median of `p`. The contract asks for n <= 7; larger n works too, just slower.
pub fn median(p: &Plane, n: u32) -> Plane {
    let (w, h) = (p.width as usize, p.height as usize);
    let r = (n / 2) as usize;
    if r == 0 || w == 0 || h == 0 {
        return p.clone();
    }
    let side = 2 * r + 1;
    let mut buf: Vec<f32> = Vec::with_capacity(side * side);
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r).min(h - 1));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r).min(w - 1));
            buf.clear();
            for yy in y0..=y1 {
                buf.extend_from_slice(&p.data[yy * w + x0..=yy * w + x1]);
            }
            let k = (buf.len() - 1) / 2;
            let (_, m, _) = buf.select_nth_unstable_by(k, f32::total_cmp);
            out[y * w + x] = *m;
        }
    }
    Plane::from_vec(p.width, p.height, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn removes_salt_noise() {
        let (w, h) = (16u32, 12u32);
        let clean: Vec<f32> = (0..w * h).map(|i| 50.0 + (i % w) as f32).collect();
        let mut noisy = clean.clone();
        for &(x, y) in &[(3u32, 3u32), (8, 5), (12, 9), (5, 10)] {
            noisy[(y * w + x) as usize] = 255.0;
        }
        let m = median(&Plane::from_vec(w, h, noisy), 3);
        // A horizontal ramp is locally monotone, so the interior median is the clean value.
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                assert_eq!(m.get(x, y), clean[(y * w + x) as usize], "({x},{y})");
            }
        }
        assert!(m.data.iter().all(|&v| v < 255.0));
    }

    #[test]
    fn clipped_even_count_takes_lower_middle() {
        // Corner (0,0) with n = 3 sees 4 samples: 1, 2, 5, 6 -> lower middle 2.
        let p = Plane::from_vec(4, 2, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
        let m = median(&p, 3);
        assert_eq!(m.get(0, 0), 2.0);
        // (1,0) sees 1,2,3,5,6,7 -> lower middle 3.
        assert_eq!(m.get(1, 0), 3.0);
        // 1 x 2 image, n = 7: samples 1, 5 (column 0) -> 1.
        let q = Plane::from_vec(1, 2, vec![5.0, 1.0]);
        assert_eq!(median(&q, 7).data, vec![1.0, 1.0]);
    }

    #[test]
    fn n1_and_tiny() {
        let p = Plane::from_vec(3, 1, vec![3.0, 1.0, 2.0]);
        assert_eq!(median(&p, 1), p);
        assert_eq!(median(&Plane::from_vec(1, 1, vec![9.0]), 5).data, vec![9.0]);
        assert_eq!(median(&p, 3).data, vec![1.0, 2.0, 1.0]);
    }
}
