//! Debug overlays for `analyze --debug-dir`: one PNG a frame, six panels in a 3×2 grid —
//! the frame with head box and organ windows; the motion mask m_t; the fused image s_t; the
//! silhouette (thesis Fig. 3.31); the grown skin region with the feature blobs; the classified
//! blobs with the windows (Figs. 3.8–3.10); and a third row with the fitted templates (thesis
//! Figs. 3.13, 3.16, 3.25, 3.28, 3.30): on the frame, on the face enlarged with the iBUG-68
//! points, and the 27 fiducial points.

use super::locate::{Organ, ORGANS};
use super::FrameAnalysis;
use crate::gpu::{Mask, Rect};
use image::{Rgba, RgbaImage};
use std::path::Path;

const GREEN: [u8; 3] = [40, 230, 60];
const YELLOW: [u8; 3] = [250, 220, 30];

fn organ_colour(o: Organ) -> [u8; 3] {
    match o {
        Organ::EyeL => [255, 60, 60],
        Organ::EyeR => [60, 140, 255],
        Organ::Nose => [40, 230, 230],
        Organ::Mouth => [240, 60, 240],
    }
}

pub fn draw_rect(img: &mut RgbaImage, r: &Rect, c: [u8; 3]) {
    let (w, h) = (img.width() as i32, img.height() as i32);
    let mut put = |x: i32, y: i32| {
        if x >= 0 && y >= 0 && x < w && y < h {
            img.put_pixel(x as u32, y as u32, Rgba([c[0], c[1], c[2], 255]));
        }
    };
    for x in r.left..=r.right {
        put(x, r.top);
        put(x, r.bottom);
    }
    for y in r.top..=r.bottom {
        put(r.left, y);
        put(r.right, y);
    }
}

fn black(w: u32, h: u32) -> RgbaImage {
    RgbaImage::from_pixel(w, h, Rgba([0, 0, 0, 255]))
}

fn mask_image(m: &Mask, on: [u8; 3]) -> RgbaImage {
    RgbaImage::from_fn(m.width, m.height, |x, y| {
        if m.get(x, y) {
            Rgba([on[0], on[1], on[2], 255])
        } else {
            Rgba([0, 0, 0, 255])
        }
    })
}

fn frame_image(rgba: &[u8], w: u32, h: u32, dim: f32) -> RgbaImage {
    let data: Vec<u8> = rgba
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            if i % 4 == 3 {
                255
            } else {
                (v as f32 * dim) as u8
            }
        })
        .collect();
    RgbaImage::from_raw(w, h, data).unwrap_or_else(|| black(w, h))
}

fn draw_windows(img: &mut RgbaImage, a: &FrameAnalysis) {
    if let Some(l) = &a.loc {
        for o in ORGANS {
            draw_rect(img, &l.windows.get(o), organ_colour(o));
        }
    }
    if let Some([l, t, r, b]) = a.record.head {
        draw_rect(img, &Rect::new(l, t, r, b), GREEN);
    }
}

/// Compose the six panels of one frame.
pub fn compose(rgba: &[u8], a: &FrameAnalysis) -> RgbaImage {
    let (w, h) = (a.planes.y.width, a.planes.y.height);
    let mut p1 = frame_image(rgba, w, h, 1.0);
    // The motion panels are black where the thesis stages did not run.
    let head = a.head.as_ref();
    let motion_head = head.and_then(|o| o.motion_head);
    if let Some(mh) = motion_head {
        draw_rect(&mut p1, &mh, YELLOW);
    }
    draw_windows(&mut p1, a);
    let p2 = head
        .and_then(|o| o.motion_mask.as_ref())
        .map_or_else(|| black(w, h), |m| mask_image(m, [255, 255, 255]));
    let p3 = head.map_or_else(
        || black(w, h),
        |o| {
            let maxf = o.fused.data.iter().cloned().fold(1.0f32, f32::max);
            RgbaImage::from_fn(w, h, |x, y| {
                let v = (o.fused.get(x, y) / maxf * 255.0) as u8;
                Rgba([v, v, v, 255])
            })
        },
    );
    let mut p4 = head
        .and_then(|o| o.silhouette.as_ref())
        .map_or_else(|| black(w, h), |m| mask_image(m, [200, 200, 200]));
    if let Some(mh) = motion_head {
        draw_rect(&mut p4, &mh, YELLOW);
    }
    let mut p5 = frame_image(rgba, w, h, 0.3);
    let mut p6 = frame_image(rgba, w, h, 0.3);
    if let Some(l) = &a.loc {
        let (cl, ct) = (l.crop.left, l.crop.top);
        for y in 0..l.skin.height {
            for x in 0..l.skin.width {
                let (gx, gy) = (x + cl as u32, y + ct as u32);
                if gx < w && gy < h && l.skin.get(x, y) {
                    p5.put_pixel(gx, gy, Rgba([230, 170, 120, 255]));
                }
            }
        }
        for (b, organ) in &l.blobs {
            let c = organ.map_or([255, 255, 255], organ_colour);
            let r = Rect::new(
                b.bbox.left + cl,
                b.bbox.top + ct,
                b.bbox.right + cl,
                b.bbox.bottom + ct,
            );
            draw_rect(&mut p5, &r, [255, 255, 255]);
            for y in r.top.max(0)..=r.bottom.min(h as i32 - 1) {
                for x in r.left.max(0)..=r.right.min(w as i32 - 1) {
                    if !l.skin.get((x - cl) as u32, (y - ct) as u32) {
                        p6.put_pixel(x as u32, y as u32, Rgba([c[0], c[1], c[2], 255]));
                    }
                }
            }
        }
        for y in 0..l.local_features.height {
            for x in 0..l.local_features.width {
                if l.local_features.get(x, y) {
                    let px = p6.get_pixel_mut(x + cl as u32, y + ct as u32);
                    px.0 = [px.0[0].max(150), px.0[1].max(150), px.0[2].max(150), 255];
                }
            }
        }
        let (sx, sy) = (l.seed.0 + cl, l.seed.1 + ct);
        draw_rect(&mut p5, &Rect::new(sx - 1, sy - 1, sx + 1, sy + 1), GREEN);
    }
    draw_windows(&mut p6, a);
    let mut p7 = frame_image(rgba, w, h, 1.0);
    let mut p9 = frame_image(rgba, w, h, 0.6);
    let mut p8 = black(w, h);
    if let (Some(lm), Some([l, t, r, b])) = (&a.landmarks, a.record.head) {
        let curves = frame_curves(a);
        for c in &curves {
            polyline(&mut p7, &c.points, &|x, y| (x, y), c.colour);
        }
        // The face enlarged to the panel.
        let (cw, ch) = ((r - l + 1) as f32 * 0.8, (b - t + 1) as f32 * 0.85);
        let (cx, cy) = (0.5 * (l + r) as f32, 0.5 * (t + b) as f32 + 0.05 * ch);
        let scale = (w as f32 / cw).min(h as f32 / ch);
        let (x0, y0) = (cx - 0.5 * w as f32 / scale, cy - 0.5 * h as f32 / scale);
        let src = frame_image(rgba, w, h, 1.0);
        p8 = RgbaImage::from_fn(w, h, |x, y| {
            let (sx, sy) = (x0 + x as f32 / scale, y0 + y as f32 / scale);
            if sx >= 0.0 && sy >= 0.0 && sx < w as f32 && sy < h as f32 {
                *src.get_pixel(sx as u32, sy as u32)
            } else {
                Rgba([0, 0, 0, 255])
            }
        });
        let tf = move |x: f32, y: f32| ((x - x0) * scale, (y - y0) * scale);
        for c in &curves {
            polyline(&mut p8, &c.points, &tf, c.colour);
        }
        for &p in lm.points.values() {
            let (x, y) = tf(p.0, p.1);
            dot(&mut p8, x, y, 1, [255, 40, 40]);
        }
        for &p in lm.fiducials.iter().flatten() {
            dot(&mut p9, p.0, p.1, 1, [60, 160, 255]);
        }
    }
    let mut out = RgbaImage::new(w * 3, h * 3);
    for (i, p) in [p1, p2, p3, p4, p5, p6, p7, p8, p9].iter().enumerate() {
        image::imageops::overlay(
            &mut out,
            p,
            (i as u32 % 3 * w) as i64,
            (i as u32 / 3 * h) as i64,
        );
    }
    out
}

pub fn write(dir: &Path, rgba: &[u8], a: &FrameAnalysis) -> anyhow::Result<()> {
    let path = dir.join(format!("frame_{:05}.png", a.record.frame));
    compose(rgba, a)
        .save(&path)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

pub fn dot(img: &mut RgbaImage, x: f32, y: f32, r: i32, c: [u8; 3]) {
    let (w, h) = (img.width() as i32, img.height() as i32);
    let (xi, yi) = (x.round() as i32, y.round() as i32);
    for yy in yi - r..=yi + r {
        for xx in xi - r..=xi + r {
            if xx >= 0 && yy >= 0 && xx < w && yy < h {
                img.put_pixel(xx as u32, yy as u32, Rgba([c[0], c[1], c[2], 255]));
            }
        }
    }
}

/// A polyline through `pts` (image coordinates, mapped by `tf`).
fn polyline(
    img: &mut RgbaImage,
    pts: &[(f32, f32)],
    tf: &dyn Fn(f32, f32) -> (f32, f32),
    c: [u8; 3],
) {
    for seg in pts.windows(2) {
        let (a, b) = (tf(seg[0].0, seg[0].1), tf(seg[1].0, seg[1].1));
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 4000);
        for i in 0..=n {
            let t = i as f32 / n as f32;
            dot(img, a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1), 0, c);
        }
    }
}

/// A fitted template's outline in image coordinates, in its overlay colour.
#[derive(Clone, Debug, PartialEq)]
pub struct Curve {
    pub points: Vec<(f32, f32)>,
    pub colour: [u8; 3],
}

/// The fitted templates as curves: irises, lids, brows, lips (dimmed when the mouth fit was
/// rejected), nostrils, nose sides, chin.
pub fn feature_curves(fs: &super::templates::FeatureSet) -> Vec<Curve> {
    let sample = |n: usize, f: &dyn Fn(f32) -> (f32, f32)| -> Vec<(f32, f32)> {
        (0..=n).map(|i| f(i as f32 / n as f32)).collect()
    };
    let mut out = Vec::new();
    let mut push = |points, colour| out.push(Curve { points, colour });
    for e in &fs.eyes {
        let i = e.iris;
        let circle = sample(40, &|t| {
            let a = t * std::f32::consts::TAU;
            (i.x + i.r * a.cos(), i.y + i.r * a.sin())
        });
        push(circle, YELLOW);
        let l = e.lids;
        for upper in [true, false] {
            push(
                sample(24, &|t| l.lid_point(upper, (2.0 * t - 1.0) * l.w)),
                GREEN,
            );
        }
    }
    for b in fs.brows.iter().flatten() {
        for depth in [0.0, 1.0] {
            push(sample(12, &|t| b.point(t, depth)), [255, 150, 30]);
        }
    }
    if let Some(m) = &fs.mouth {
        let n = if m.open { 4 } else { 3 };
        let col = if m.accepted {
            [240, 60, 240]
        } else {
            [140, 60, 140]
        };
        for c in 0..n {
            push(
                sample(24, &|t| m.curve_point(c, (2.0 * t - 1.0) * m.l)),
                col,
            );
        }
    }
    for n in fs.nostrils.iter().flatten() {
        push(n.outline(24), [40, 230, 230]);
    }
    for s in fs.sides.iter().flatten() {
        push(sample(12, &|t| s.point(t)), [40, 230, 230]);
    }
    if let Some(c) = &fs.chin {
        for side in [-1.0, 1.0] {
            push(sample(16, &|t| c.point(side, t)), [255, 255, 255]);
        }
    }
    out
}

/// The net's mesh contours (MediaPipe's FACEMESH_CONTOURS, chained), each with the colour its
/// template counterpart has.
const NET_CONTOURS: [(&[u32], [u8; 3]); 12] = [
    (
        &[
            10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400,
            377, 152, 148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67,
            109, 10,
        ],
        [255, 255, 255],
    ),
    (
        &[61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291],
        [240, 60, 240],
    ),
    (
        &[61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291],
        [240, 60, 240],
    ),
    (
        &[78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308],
        [240, 60, 240],
    ),
    (
        &[78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308],
        [240, 60, 240],
    ),
    (&[33, 7, 163, 144, 145, 153, 154, 155, 133], GREEN),
    (&[33, 246, 161, 160, 159, 158, 157, 173, 133], GREEN),
    (&[263, 249, 390, 373, 374, 380, 381, 382, 362], GREEN),
    (&[263, 466, 388, 387, 386, 385, 384, 398, 362], GREEN),
    (
        &[46, 53, 52, 65, 55, 107, 66, 105, 63, 70, 46],
        [255, 150, 30],
    ),
    (
        &[276, 283, 282, 295, 285, 336, 296, 334, 293, 300, 276],
        [255, 150, 30],
    ),
    (
        &[
            168, 6, 197, 195, 5, 4, 1, 19, 94, 2, 326, 327, 294, 278, 344, 440, 275, 4, 45, 220,
            115, 48, 64, 98, 97, 2,
        ],
        [40, 230, 230],
    ),
];

/// The net's fitted mesh as curves: face oval, lips, eyes, brows, nose.
pub fn mesh_curves(v: &[[f32; 3]]) -> Vec<Curve> {
    NET_CONTOURS
        .iter()
        .map(|(idx, colour)| Curve {
            points: idx
                .iter()
                .filter_map(|&i| v.get(i as usize).map(|p| (p[0], p[1])))
                .collect(),
            colour: *colour,
        })
        .collect()
}

/// A frame's curves: the templates', or the net's mesh contours.
pub fn frame_curves(a: &FrameAnalysis) -> Vec<Curve> {
    match (
        &a.features,
        a.landmarks.as_ref().and_then(|l| l.mesh.as_ref()),
    ) {
        (Some(fs), _) => feature_curves(fs),
        (None, Some(m)) => mesh_curves(&m.vertices),
        _ => Vec::new(),
    }
}

/// A frame of this side's as analysed: what the self view shows.
#[derive(Clone, Debug)]
pub struct Seen {
    /// Capture index, counted from the first frame.
    pub index: u64,
    pub image: std::sync::Arc<RgbaImage>,
    pub marks: Marks,
    /// The adapted mesh's vertices in the frame (None: no face tracked).
    pub mesh: Option<Vec<glam::Vec2>>,
}

/// What the self view draws over a frame, as plain data (the UI draws it with its own
/// painter; nothing here knows of it).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Marks {
    /// The tracked head box [left, top, right, bottom].
    pub head: Option<[i32; 4]>,
    /// The organ windows, each in its colour.
    pub windows: Vec<([i32; 4], [u8; 3])>,
    pub curves: Vec<Curve>,
    /// The iBUG-68 points the templates measure.
    pub points: Vec<(f32, f32)>,
    /// The thesis's 27 fiducial points (those found).
    pub fiducials: Vec<(f32, f32)>,
}

impl Marks {
    pub fn of(a: &FrameAnalysis) -> Self {
        let windows = a
            .loc
            .as_ref()
            .map(|l| {
                ORGANS
                    .iter()
                    .map(|&o| {
                        let r = l.windows.get(o);
                        ([r.left, r.top, r.right, r.bottom], organ_colour(o))
                    })
                    .collect()
            })
            .unwrap_or_default();
        let (curves, points, fiducials) = match &a.landmarks {
            Some(l) => (
                frame_curves(a),
                l.points.values().copied().collect(),
                l.fiducials.iter().flatten().copied().collect(),
            ),
            None => Default::default(),
        };
        Self {
            head: a.record.head,
            windows,
            curves,
            points,
            fiducials,
        }
    }
}
