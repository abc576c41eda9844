//! The irises the net's mesh does not give: the thesis's gradient Hough for circles (§3.4.1,
//! `templates::eye::iris_candidates`) searched only inside each eye contour the net fitted,
//! with the radius range taken from that eye's width.

use crate::analysis::templates::eye::{iris_candidates, Iris};
use crate::analysis::templates::fields::FaceFields;
use crate::gpu::{ColorPlanes, Kernels, Rect};

/// Eye contours (image left, image right), MediaPipe vertices; the corners first.
const EYES: [[u32; 16]; 2] = [
    [
        33, 133, 7, 163, 144, 145, 153, 154, 155, 246, 161, 160, 159, 158, 157, 173,
    ],
    [
        263, 362, 249, 390, 373, 374, 380, 381, 382, 466, 388, 387, 386, 385, 384, 398,
    ],
];
/// Iris radius over the eye's corner-to-corner width (an iris is ~11.7 mm across, an eye
/// opening ~28–30 mm wide), with room either side.
const R_RANGE: (f32, f32) = (0.14, 0.30);
/// The Hough wants irises several pixels across: small eyes are resampled to this width.
const EYE_PX: f32 = 40.0;

/// The iris in each eye (image left, image right) in image coordinates; None for an eye whose
/// window holds no circle.
pub fn irises(k: &dyn Kernels, planes: &ColorPlanes, v: &[[f32; 3]]) -> [Option<Iris>; 2] {
    let at = |i: u32| v[i as usize];
    let width = |e: usize| {
        let (a, b) = (at(EYES[e][0]), at(EYES[e][1]));
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
    };
    let boxes = [0, 1].map(|e| {
        let [x0, y0, x1, y1] = super::bounds(EYES[e].iter().map(|&i| (at(i)[0], at(i)[1])));
        (x0, y0, x1, y1)
    });
    let ew = 0.5 * (width(0) + width(1));
    if !(ew.is_finite() && ew >= 4.0) {
        return [None, None];
    }
    let m = 0.5 * ew;
    let crop = Rect::new(
        (boxes[0].0.min(boxes[1].0) - m) as i32,
        (boxes[0].1.min(boxes[1].1) - m) as i32,
        (boxes[0].2.max(boxes[1].2) + m) as i32,
        (boxes[0].3.max(boxes[1].3) + m) as i32,
    );
    let kc = k.for_crops();
    let Some(f) = FaceFields::new(kc, planes, crop, (EYE_PX / ew).clamp(1.0, 3.0)) else {
        return [None, None];
    };
    [0, 1].map(|e| {
        let (x0, y0, x1, y1) = boxes[e];
        // The lids cover part of the iris: the window reaches a little above and below them.
        let pad = 0.1 * width(e);
        let r = Rect::new(
            (x0 - pad) as i32,
            (y0 - pad) as i32,
            (x1 + pad).ceil() as i32,
            (y1 + pad).ceil() as i32,
        );
        let w = width(e) * f.scale;
        let best = iris_candidates(kc, &f, f.rect_to_crop(r), (R_RANGE.0 * w, R_RANGE.1 * w), 1);
        best.first().map(|i| Iris {
            x: i.x / f.scale + f.crop.left as f32,
            y: i.y / f.scale + f.crop.top as f32,
            r: i.r / f.scale,
            ..*i
        })
    })
}
