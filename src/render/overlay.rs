//! Drawing the adapted mesh over a frame (thesis Fig. 4.14–4.16): its edges as lines.

use glam::Vec2;
use image::RgbaImage;

/// Draws every edge `a–b` of `points` in `colour` (clipped to the image).
pub fn wireframe(img: &mut RgbaImage, points: &[Vec2], edges: &[[u32; 2]], colour: [u8; 4]) {
    for &[a, b] in edges {
        let (Some(p), Some(q)) = (points.get(a as usize), points.get(b as usize)) else {
            continue;
        };
        line(img, *p, *q, colour);
    }
}

/// A line by uniform steps of at most half a pixel.
pub fn line(img: &mut RgbaImage, p: Vec2, q: Vec2, colour: [u8; 4]) {
    if !(p.is_finite() && q.is_finite()) {
        return;
    }
    let steps = (p.distance(q) * 2.0).ceil().clamp(1.0, 4096.0) as u32;
    for s in 0..=steps {
        let r = p.lerp(q, s as f32 / steps as f32);
        let (x, y) = (r.x.round(), r.y.round());
        if x >= 0.0 && y >= 0.0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, image::Rgba(colour));
        }
    }
}
