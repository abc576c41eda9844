//! Debug overlays for `analyze --debug-dir`: one PNG a frame, six panels in a 3×2 grid —
//! the frame with head box and organ windows; the motion mask m_t; the fused image s_t; the
//! silhouette (thesis Fig. 3.31); the grown skin region with the feature blobs; the classified
//! blobs with the windows (Figs. 3.8–3.10).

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
    if let Some(mh) = a.head.motion_head {
        draw_rect(&mut p1, &mh, YELLOW);
    }
    draw_windows(&mut p1, a);
    let p2 = a
        .head
        .motion_mask
        .as_ref()
        .map_or_else(|| black(w, h), |m| mask_image(m, [255, 255, 255]));
    let maxf = a.head.fused.data.iter().cloned().fold(1.0f32, f32::max);
    let p3 = RgbaImage::from_fn(w, h, |x, y| {
        let v = (a.head.fused.get(x, y) / maxf * 255.0) as u8;
        Rgba([v, v, v, 255])
    });
    let mut p4 = a
        .head
        .silhouette
        .as_ref()
        .map_or_else(|| black(w, h), |m| mask_image(m, [200, 200, 200]));
    if let Some(mh) = a.head.motion_head {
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
    let mut out = RgbaImage::new(w * 3, h * 2);
    for (i, p) in [p1, p2, p3, p4, p5, p6].iter().enumerate() {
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
