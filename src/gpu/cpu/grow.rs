//! CPU twin of `shaders/grow.wgsl`: the candidate mask of global/local region growing
//! (eq. 3.9, weighted chessboard distance in YUV).
//!
//! Per pixel, in f32: `d = max(w0 |y - s0|, w1 |u - s1|, w2 |v - s2|)` (max taken left to
//! right); the pixel passes when `d <= threshold` and the ROI (if any) is set. A NaN plane
//! value or threshold fails the comparison, so it never passes.

use crate::gpu::kernels::GrowParams;
use crate::gpu::types::{ColorPlanes, Mask};

/// Weighted chessboard distance of (y, u, v) to the seed.
#[inline]
pub fn chessboard(params: &GrowParams, y: f32, u: f32, v: f32) -> f32 {
    let [s0, s1, s2] = params.seed;
    let [w0, w1, w2] = params.weights;
    (w0 * (y - s0).abs())
        .max(w1 * (u - s1).abs())
        .max(w2 * (v - s2).abs())
}

/// 1 where `roi` is 1 (everywhere without one) and `chessboard(..) <= threshold`.
/// ROI pixels beyond the ROI's own size (a mismatched mask) count as 0.
pub fn grow_mask(planes: &ColorPlanes, params: &GrowParams, roi: Option<&Mask>) -> Mask {
    let (w, h) = (planes.y.width, planes.y.height);
    debug_assert!(
        roi.is_none_or(|r| (r.width, r.height) == (w, h)),
        "roi size mismatch"
    );
    let n = w as usize * h as usize;
    let (py, pu, pv) = (&planes.y.data, &planes.u.data, &planes.v.data);
    let data = (0..n)
        .map(|i| {
            let inside = roi.is_none_or(|r| r.data.get(i).is_some_and(|&b| b != 0));
            (inside && chessboard(params, py[i], pu[i], pv[i]) <= params.threshold) as u8
        })
        .collect();
    Mask {
        width: w,
        height: h,
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::types::Plane;

    fn planes(y: &[f32], u: &[f32], v: &[f32]) -> ColorPlanes {
        let n = y.len() as u32;
        let p = |d: &[f32]| Plane::from_vec(n, 1, d.to_vec());
        ColorPlanes {
            y: p(y),
            u: p(u),
            v: p(v),
            hue: p(y),
            sat: p(y),
        }
    }

    const THESIS: GrowParams = GrowParams {
        seed: [100.0, 110.0, 150.0],
        weights: [0.25, 1.0, 1.0],
        threshold: 10.0,
    };

    #[test]
    fn weighted_chessboard_distance() {
        // y differs by 40 (weighted 10, passes at equality), by 44 (11, fails), u by 10, v by 11.
        let c = planes(
            &[140.0, 144.0, 100.0, 100.0, 60.0],
            &[110.0, 110.0, 120.0, 110.0, 110.0],
            &[150.0, 150.0, 150.0, 161.0, 150.0],
        );
        assert_eq!(grow_mask(&c, &THESIS, None).data, vec![1, 0, 1, 0, 1]);
        assert_eq!(chessboard(&THESIS, 144.0, 110.0, 150.0), 11.0);
    }

    #[test]
    fn roi_restricts() {
        let c = planes(&[100.0; 4], &[110.0; 4], &[150.0; 4]);
        let roi = Mask {
            width: 4,
            height: 1,
            data: vec![0, 1, 1, 0],
        };
        assert_eq!(grow_mask(&c, &THESIS, Some(&roi)).data, vec![0, 1, 1, 0]);
        assert_eq!(grow_mask(&c, &THESIS, None).data, vec![1, 1, 1, 1]);
        let nan = GrowParams {
            threshold: f32::NAN,
            ..THESIS
        };
        assert_eq!(grow_mask(&c, &nan, None).count(), 0);
    }
}
