//! The CPU twin of `gpu::MeshRenderer`: z-buffered triangles, texture sampled bilinearly with
//! clamp-to-edge at `uv * size - 0.5` (what a linear sampler does), pixel centres at integers.

use glam::Vec2;
use image::RgbaImage;

use super::{MeshDraw, Rendered};

/// Draws `mesh` textured with `texture` over `background` (whose size is the output's).
pub fn rasterize(mesh: &MeshDraw, texture: &RgbaImage, background: &RgbaImage) -> Rendered {
    rasterize_within(mesh, texture, background, None)
}

/// `rasterize`, drawing only the pixels `within` marks (a row-major mask of the output; the
/// others keep the background): what a caller that reads a few blocks of the picture pays.
pub fn rasterize_within(
    mesh: &MeshDraw,
    texture: &RgbaImage,
    background: &RgbaImage,
    within: Option<&[bool]>,
) -> Rendered {
    let (w, h) = background.dimensions();
    let within = within.filter(|m| m.len() == (w * h) as usize);
    let mut image = background.clone();
    let mut depth = vec![f32::INFINITY; (w * h) as usize];
    let mut coverage = vec![false; (w * h) as usize];
    if texture.width() == 0 || texture.height() == 0 {
        return Rendered { image, coverage };
    }
    let ds = mesh.depth_scale();
    for t in mesh.valid_triangles() {
        let p = t.map(|i| mesh.positions[i as usize]);
        let uv = t.map(|i| mesh.uvs[i as usize]);
        let area = (p[1].x - p[0].x) * (p[2].y - p[0].y) - (p[2].x - p[0].x) * (p[1].y - p[0].y);
        if !area.is_finite() || area.abs() < 1e-9 {
            continue;
        }
        let min_x = p
            .iter()
            .map(|q| q.x)
            .fold(f32::INFINITY, f32::min)
            .ceil()
            .max(0.0);
        let max_x = p
            .iter()
            .map(|q| q.x)
            .fold(f32::NEG_INFINITY, f32::max)
            .floor();
        let min_y = p
            .iter()
            .map(|q| q.y)
            .fold(f32::INFINITY, f32::min)
            .ceil()
            .max(0.0);
        let max_y = p
            .iter()
            .map(|q| q.y)
            .fold(f32::NEG_INFINITY, f32::max)
            .floor();
        let max_x = max_x.min(w as f32 - 1.0);
        let max_y = max_y.min(h as f32 - 1.0);
        if min_x > max_x || min_y > max_y {
            continue;
        }
        // A triangle drawn where its texture lies (the still background of the head region's
        // grid) samples texel centres: the texel itself, without the filter's arithmetic.
        let (tw, th) = texture.dimensions();
        let still = (tw, th) == (w, h)
            && (0..3).all(|i| {
                (uv[i].x * w as f32 - 0.5 - p[i].x).abs() < 1e-3
                    && (uv[i].y * h as f32 - 0.5 - p[i].y).abs() < 1e-3
            });
        for y in min_y as u32..=max_y as u32 {
            for x in min_x as u32..=max_x as u32 {
                if within.is_some_and(|m| !m[(y * w + x) as usize]) {
                    continue;
                }
                let (fx, fy) = (x as f32, y as f32);
                let e = |a: usize, b: usize| {
                    ((p[b].x - p[a].x) * (fy - p[a].y) - (fx - p[a].x) * (p[b].y - p[a].y)) / area
                };
                let (b0, b1, b2) = (e(1, 2), e(2, 0), e(0, 1));
                if b0 < 0.0 || b1 < 0.0 || b2 < 0.0 {
                    continue;
                }
                let z = b0 * p[0].z + b1 * p[1].z + b2 * p[2].z;
                let d = (0.5 - z * ds).clamp(0.0, 1.0);
                let k = (y * w + x) as usize;
                if d >= depth[k] {
                    continue;
                }
                depth[k] = d;
                coverage[k] = true;
                if still {
                    image.put_pixel(x, y, *texture.get_pixel(x, y));
                    continue;
                }
                let u = uv[0] * b0 + uv[1] * b1 + uv[2] * b2;
                image.put_pixel(x, y, image::Rgba(sample_bilinear(texture, u)));
            }
        }
    }
    Rendered { image, coverage }
}

/// Bilinear, clamp-to-edge, at normalised coordinates.
pub fn sample_bilinear(tex: &RgbaImage, uv: Vec2) -> [u8; 4] {
    let (tw, th) = tex.dimensions();
    let x = (uv.x * tw as f32 - 0.5).clamp(0.0, tw as f32 - 1.0);
    let y = (uv.y * th as f32 - 0.5).clamp(0.0, th as f32 - 1.0);
    let (x0, y0) = (x.floor() as u32, y.floor() as u32);
    let (x1, y1) = ((x0 + 1).min(tw - 1), (y0 + 1).min(th - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let px = |x, y| tex.get_pixel(x, y).0;
    let (a, b, c, d) = (px(x0, y0), px(x1, y0), px(x0, y1), px(x1, y1));
    let mut out = [0u8; 4];
    for i in 0..4 {
        let top = a[i] as f32 * (1.0 - fx) + b[i] as f32 * fx;
        let bottom = c[i] as f32 * (1.0 - fx) + d[i] as f32 * fx;
        out[i] = (top * (1.0 - fy) + bottom * fy).round().clamp(0.0, 255.0) as u8;
    }
    out
}

/// Calls `f(x, y, [w0, w1, w2])` for each pixel centre (x, y) of the `width` x `height` image
/// (on a grid of `stride`) inside the triangle `p`, with its barycentric weights. A pixel on
/// an edge two triangles share goes to at most one of them where it is a vertex; degenerate
/// triangles give nothing.
pub fn for_each_pixel(
    p: [Vec2; 3],
    width: u32,
    height: u32,
    stride: u32,
    mut f: impl FnMut(u32, u32, [f32; 3]),
) {
    let area = (p[1] - p[0]).perp_dot(p[2] - p[0]);
    if area.abs() < 1e-6 || width == 0 || height == 0 {
        return;
    }
    let stride = stride.max(1) as i32;
    let lo = p[0].min(p[1]).min(p[2]).max(Vec2::ZERO);
    let hi = p[0]
        .max(p[1])
        .max(p[2])
        .min(Vec2::new(width as f32 - 1.0, height as f32 - 1.0));
    if !(lo.is_finite() && hi.is_finite()) {
        return;
    }
    for y in lo.y.ceil() as i32..=hi.y.floor() as i32 {
        if y % stride != 0 {
            continue;
        }
        for x in lo.x.ceil() as i32..=hi.x.floor() as i32 {
            if x % stride != 0 {
                continue;
            }
            let q = Vec2::new(x as f32, y as f32);
            let w1 = (q - p[0]).perp_dot(p[2] - p[0]) / area;
            let w2 = (p[1] - p[0]).perp_dot(q - p[0]) / area;
            let w0 = 1.0 - w1 - w2;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 || (w1 == 0.0 && w2 == 0.0) {
                continue;
            }
            f(x as u32, y as u32, [w0, w1, w2]);
        }
    }
}
