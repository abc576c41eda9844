//! CPU twin of `shaders/projections.wgsl`: integral projections over a window (eqs. 3.22–3.23).
//!
//! Sums are accumulated in f64 and rounded once to f32, so this reference is the accurate end
//! of the comparison; a GPU tree reduction in f32 differs from it by rounding only.

use crate::gpu::types::{Plane, Rect};

/// `(rows, cols)` over `window ∩ image`: `rows[j] = Σ_x p(x, top + j)`,
/// `cols[i] = Σ_y p(left + i, y)`, both sums restricted to the clamped window.
/// Empty vectors for an empty window.
pub fn integral_projections(p: &Plane, window: Rect) -> (Vec<f32>, Vec<f32>) {
    let r = window.clamp_to(p.width, p.height);
    if r.is_empty() {
        return (Vec::new(), Vec::new());
    }
    let w = p.width as usize;
    let (l, t) = (r.left as usize, r.top as usize);
    let (ww, wh) = (r.width() as usize, r.height() as usize);
    let mut rows = Vec::with_capacity(wh);
    let mut cols = vec![0.0f64; ww];
    for y in t..t + wh {
        let seg = &p.data[y * w + l..y * w + l + ww];
        let mut acc = 0.0f64;
        for (c, &v) in cols.iter_mut().zip(seg) {
            acc += v as f64;
            *c += v as f64;
        }
        rows.push(acc as f32);
    }
    (rows, cols.into_iter().map(|c| c as f32).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: u32, h: u32) -> Plane {
        // p(x, y) = x + 10 y
        Plane::from_vec(
            w,
            h,
            (0..w * h)
                .map(|i| (i % w) as f32 + 10.0 * (i / w) as f32)
                .collect(),
        )
    }

    #[test]
    fn ramp_window() {
        let p = ramp(8, 6);
        let (rows, cols) = integral_projections(&p, Rect::new(2, 1, 4, 4));
        // rows[j] = Σ_{x=2..4} (x + 10 (1 + j)) = 9 + 30 (1 + j)
        assert_eq!(rows, vec![39.0, 69.0, 99.0, 129.0]);
        // cols[i] = Σ_{y=1..4} (2 + i + 10 y) = 4 (2 + i) + 100
        assert_eq!(cols, vec![108.0, 112.0, 116.0]);
    }

    #[test]
    fn window_is_clamped_to_image() {
        let p = ramp(4, 3);
        let (rows, cols) = integral_projections(&p, Rect::new(-5, -5, 100, 100));
        assert_eq!(rows, vec![6.0, 46.0, 86.0]);
        assert_eq!(cols, vec![30.0, 33.0, 36.0, 39.0]);
        let (rows, cols) = integral_projections(&p, Rect::new(3, 2, 9, 9));
        assert_eq!((rows, cols), (vec![23.0], vec![23.0]));
    }

    #[test]
    fn empty_windows() {
        let p = ramp(4, 3);
        for win in [
            Rect::new(2, 0, 1, 2),
            Rect::new(5, 0, 9, 2),
            Rect::new(0, -4, 3, -1),
        ] {
            let (rows, cols) = integral_projections(&p, win);
            assert!(rows.is_empty() && cols.is_empty(), "{win:?}");
        }
        let (rows, cols) = integral_projections(&Plane::new(0, 0), Rect::new(0, 0, 0, 0));
        assert!(rows.is_empty() && cols.is_empty());
    }
}
