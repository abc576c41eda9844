//! CPU twin of `shaders/morphology.wgsl`: binary erosion and dilation with an n x n square
//! (eqs. 3.7–3.8), window clipped to the image. Opening and closing are the `Kernels` defaults.
//!
//! Half-width `r = n / 2` (integer division), so the window is `x-r..=x+r` by `y-r..=y+r`; an even
//! n therefore behaves like n + 1 and n = 0 like n = 1 (identity). Any nonzero byte counts as 1.
//!
//! A square window is separable: "all ones in the square" is "all ones in every row-window of
//! the column-window". Each 1-D pass keeps a running count of hits in the sliding window, so
//! the cost is O(w h) whatever n is.

use crate::gpu::types::Mask;

/// 1 where every in-image pixel of the n x n window is 1.
pub fn erode(m: &Mask, n: u32) -> Mask {
    // Erosion is "no zero in the window".
    let any_zero = window_any(m, n, false);
    let data = any_zero.into_iter().map(|z| (z == 0) as u8).collect();
    Mask {
        width: m.width,
        height: m.height,
        data,
    }
}

/// 1 where any in-image pixel of the n x n window is 1.
pub fn dilate(m: &Mask, n: u32) -> Mask {
    let data = window_any(m, n, true);
    Mask {
        width: m.width,
        height: m.height,
        data,
    }
}

/// For each pixel, 1 if some in-image pixel of its window has `(value != 0) == target`.
fn window_any(m: &Mask, n: u32, target: bool) -> Vec<u8> {
    let (w, h) = (m.width as usize, m.height as usize);
    let r = (n / 2) as usize;
    let hits: Vec<u8> = m.data.iter().map(|&v| ((v != 0) == target) as u8).collect();
    if w == 0 || h == 0 || r == 0 {
        return hits;
    }

    // Row pass: rowhit[y][x] = any hit in x-r..=x+r of row y.
    let mut rowhit = vec![0u8; w * h];
    for y in 0..h {
        let src = &hits[y * w..(y + 1) * w];
        let dst = &mut rowhit[y * w..(y + 1) * w];
        let mut count: usize = src[..(r + 1).min(w)].iter().map(|&v| v as usize).sum();
        for x in 0..w {
            dst[x] = (count > 0) as u8;
            if x + r + 1 < w {
                count += src[x + r + 1] as usize;
            }
            if x >= r {
                count -= src[x - r] as usize;
            }
        }
    }

    // Column pass with one running count per column, sliding down whole rows at a time.
    let mut out = vec![0u8; w * h];
    let mut counts = vec![0u32; w];
    for y in 0..(r + 1).min(h) {
        for (c, &v) in counts.iter_mut().zip(&rowhit[y * w..(y + 1) * w]) {
            *c += v as u32;
        }
    }
    for y in 0..h {
        for (o, &c) in out[y * w..(y + 1) * w].iter_mut().zip(&counts) {
            *o = (c > 0) as u8;
        }
        if y + r + 1 < h {
            let add = &rowhit[(y + r + 1) * w..(y + r + 2) * w];
            for (c, &v) in counts.iter_mut().zip(add) {
                *c += v as u32;
            }
        }
        if y >= r {
            let sub = &rowhit[(y - r) * w..(y - r + 1) * w];
            for (c, &v) in counts.iter_mut().zip(sub) {
                *c -= v as u32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(w: u32, h: u32, x0: u32, y0: u32, size: u32) -> Mask {
        let mut m = Mask::new(w, h);
        for y in y0..y0 + size {
            for x in x0..x0 + size {
                m.set(x, y, true);
            }
        }
        m
    }

    fn naive(m: &Mask, n: u32, erode: bool) -> Mask {
        let r = (n / 2) as i64;
        let mut out = Mask::new(m.width, m.height);
        for y in 0..m.height as i64 {
            for x in 0..m.width as i64 {
                let mut all = true;
                let mut any = false;
                for yy in (y - r).max(0)..=(y + r).min(m.height as i64 - 1) {
                    for xx in (x - r).max(0)..=(x + r).min(m.width as i64 - 1) {
                        let v = m.get(xx as u32, yy as u32);
                        all &= v;
                        any |= v;
                    }
                }
                out.set(x as u32, y as u32, if erode { all } else { any });
            }
        }
        out
    }

    #[test]
    fn square_erodes_and_dilates_by_one_ring() {
        let m = square(20, 20, 5, 6, 9);
        assert_eq!(erode(&m, 3), square(20, 20, 6, 7, 7));
        assert_eq!(dilate(&m, 3), square(20, 20, 4, 5, 11));
        assert_eq!(erode(&m, 5), square(20, 20, 7, 8, 5));
        assert_eq!(dilate(&m, 1), m);
        assert_eq!(erode(&m, 0), m);
    }

    #[test]
    fn opening_and_closing() {
        let mut m = square(24, 24, 7, 7, 10);
        m.set(2, 2, true); // speck
        let opened = dilate(&erode(&m, 3), 3);
        assert_eq!(opened, square(24, 24, 7, 7, 10));

        let mut h = square(24, 24, 7, 7, 10);
        h.set(11, 12, false); // hole
        let closed = erode(&dilate(&h, 3), 3);
        assert_eq!(closed, square(24, 24, 7, 7, 10));
    }

    #[test]
    fn clipped_window_keeps_full_image() {
        let mut m = Mask::new(7, 5);
        m.data.fill(1);
        assert_eq!(erode(&m, 9), m);
        let empty = Mask::new(7, 5);
        assert_eq!(dilate(&empty, 9), empty);
    }

    #[test]
    fn matches_naive_on_pseudo_random_masks() {
        let mut s = 0x2545_f491_u32;
        for &(w, h) in &[(1u32, 1u32), (1, 9), (9, 1), (13, 11), (32, 17)] {
            let mut m = Mask::new(w, h);
            for v in &mut m.data {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                *v = ((s >> 28) < 9) as u8;
            }
            for n in [1u32, 3, 5, 9, 31] {
                assert_eq!(erode(&m, n), naive(&m, n, true), "erode {w}x{h} n={n}");
                assert_eq!(dilate(&m, n), naive(&m, n, false), "dilate {w}x{h} n={n}");
            }
        }
    }

    #[test]
    fn nonzero_bytes_count_as_one() {
        let m = Mask {
            width: 3,
            height: 1,
            data: vec![0, 7, 0],
        };
        assert_eq!(dilate(&m, 3).data, vec![1, 1, 1]);
        assert_eq!(erode(&m, 1).data, vec![0, 1, 0]);
    }
}
