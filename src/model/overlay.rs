//! The adapted model drawn for the eye: `analyze --debug-dir --model`'s mesh panels.

use image::{Rgba, RgbaImage};
use std::path::Path;

/// `mesh_NNNNN.png`: the face enlarged to at least 480 px high with the adapted wireframe over
/// it, the feature vertices in red (thesis Fig. 4.14–4.16), beside the person's texture mapped on
/// the adapted mesh (drawn by the wgpu renderer where one is given).
pub fn write_mesh(
    dir: &Path,
    frame: &RgbaImage,
    index: u64,
    model: &super::FaceModel,
    m: &super::adapt::AdaptedMesh,
    renderer: Option<&crate::render::MeshRenderer>,
) -> anyhow::Result<()> {
    let (w, h) = frame.dimensions();
    let draw = crate::render::MeshDraw {
        positions: &m.vertices,
        uvs: &model.uvs,
        triangles: &model.mesh.triangles,
    };
    let black = RgbaImage::from_pixel(w, h, Rgba([0, 0, 0, 255]));
    let textured = renderer
        .and_then(|r| r.render(&draw, &model.texture, &black).ok())
        .unwrap_or_else(|| crate::render::rasterize(&draw, &model.texture, &black))
        .image;
    // The face's box with a margin, clamped to the frame.
    let (lo, hi) = m.fine.iter().filter(|p| p.is_finite()).fold(
        (
            glam::Vec2::splat(f32::INFINITY),
            glam::Vec2::splat(f32::NEG_INFINITY),
        ),
        |(lo, hi), p| (lo.min(*p), hi.max(*p)),
    );
    if !(lo.is_finite() && hi.is_finite()) {
        return Ok(());
    }
    let margin = 0.15 * (hi - lo).max_element();
    let x0 = (lo.x - margin).floor().clamp(0.0, w as f32 - 1.0) as u32;
    let y0 = (lo.y - margin).floor().clamp(0.0, h as f32 - 1.0) as u32;
    let x1 = (hi.x + margin).ceil().clamp(x0 as f32 + 1.0, w as f32) as u32;
    let y1 = (hi.y + margin).ceil().clamp(y0 as f32 + 1.0, h as f32) as u32;
    let (cw, ch) = (x1 - x0, y1 - y0);
    let s = (480.0 / ch as f32).clamp(1.0, 8.0);
    let (zw, zh) = (
        (cw as f32 * s).round() as u32,
        (ch as f32 * s).round() as u32,
    );
    let zoom = |img: &RgbaImage| {
        let crop = image::imageops::crop_imm(img, x0, y0, cw, ch).to_image();
        image::imageops::resize(&crop, zw, zh, image::imageops::FilterType::Triangle)
    };
    let mut wire = zoom(frame);
    let to_zoom = |p: &glam::Vec2| (*p - glam::Vec2::new(x0 as f32, y0 as f32) + 0.5) * s - 0.5;
    let pts: Vec<glam::Vec2> = m.fine.iter().map(to_zoom).collect();
    crate::render::overlay::wireframe(&mut wire, &pts, &model.mesh.edges, [60, 230, 60, 255]);
    for c in &model.mesh.contours {
        for &v in &c.vertices {
            if let Some(p) = pts.get(v as usize) {
                crate::analysis::overlay::dot(&mut wire, p.x, p.y, 1, [255, 40, 40]);
            }
        }
    }
    let tex = zoom(&textured);
    let mut out = RgbaImage::new(zw * 2, zh);
    image::imageops::replace(&mut out, &wire, 0, 0);
    image::imageops::replace(&mut out, &tex, zw as i64, 0);
    let path = dir.join(format!("mesh_{index:05}.png"));
    out.save(&path)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}
