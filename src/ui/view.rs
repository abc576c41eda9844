//! A picture fitted into its panel, with the tracked features drawn over it in the
//! picture's own coordinates.

use egui::{Color32, Pos2, Rect, Stroke, TextureHandle, Vec2};

use super::settings::Overlays;
use crate::analysis::overlay::Marks;

/// A texture for a frame, replaced in place when the next one comes.
#[derive(Default)]
pub struct Picture {
    tex: Option<TextureHandle>,
    size: [usize; 2],
    /// Frames put so far.
    pub frames: u64,
}

impl Picture {
    pub fn set(&mut self, ctx: &egui::Context, name: &str, img: &image::RgbaImage) {
        let size = [img.width() as usize, img.height() as usize];
        let c = egui::ColorImage::from_rgba_unmultiplied(size, img.as_raw());
        match &mut self.tex {
            Some(t) => t.set(c, egui::TextureOptions::LINEAR),
            None => self.tex = Some(ctx.load_texture(name, c, egui::TextureOptions::LINEAR)),
        }
        self.size = size;
        self.frames += 1;
    }

    /// Draws the picture as large as fits `ui`, keeping its aspect; returns where it went
    /// and the scale from picture pixels to points. `placeholder` shows until a frame comes.
    pub fn show(&self, ui: &mut egui::Ui, placeholder: &str, avail: Vec2) -> Option<(Rect, f32)> {
        let Some(t) = &self.tex else {
            let (rect, _) = ui.allocate_exact_size(avail, egui::Sense::hover());
            ui.painter().rect_filled(rect, 4.0, Color32::from_gray(24));
            ui.painter().text(
                rect.center(),
                egui::Align2::CENTER_CENTER,
                placeholder,
                egui::FontId::proportional(16.0),
                Color32::from_gray(200),
            );
            return None;
        };
        let (w, h) = (self.size[0] as f32, self.size[1] as f32);
        let scale = (avail.x / w).min(avail.y / h).max(0.05);
        let (outer, _) = ui.allocate_exact_size(avail, egui::Sense::hover());
        let rect = Rect::from_center_size(outer.center(), Vec2::new(w, h) * scale);
        ui.painter().image(
            t.id(),
            rect,
            Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)),
            Color32::WHITE,
        );
        Some((rect, scale))
    }
}

fn c32(c: [u8; 3]) -> Color32 {
    Color32::from_rgb(c[0], c[1], c[2])
}

/// The overlays `on` asks for, over a picture drawn at `rect` with `scale`.
pub fn draw_marks(
    painter: &egui::Painter,
    (rect, scale): (Rect, f32),
    marks: &Marks,
    mesh: Option<(&[glam::Vec2], &[[u32; 2]])>,
    on: Overlays,
) {
    let at = |x: f32, y: f32| rect.min + Vec2::new(x + 0.5, y + 0.5) * scale;
    let boxed = |r: [i32; 4], c: Color32| {
        let a = at(r[0] as f32 - 0.5, r[1] as f32 - 0.5);
        let b = at(r[2] as f32 + 0.5, r[3] as f32 + 0.5);
        painter.rect_stroke(
            Rect::from_two_pos(a, b),
            0.0,
            Stroke::new(1.5, c),
            egui::StrokeKind::Middle,
        );
    };
    if on.mesh {
        if let Some((v, edges)) = mesh {
            let stroke = Stroke::new(1.0, Color32::from_rgba_unmultiplied(60, 230, 60, 160));
            for e in edges {
                if let (Some(p), Some(q)) = (v.get(e[0] as usize), v.get(e[1] as usize)) {
                    painter.line_segment([at(p.x, p.y), at(q.x, q.y)], stroke);
                }
            }
        }
    }
    if on.windows {
        if let Some(h) = marks.head {
            boxed(h, Color32::from_rgb(40, 230, 60));
        }
        for (r, c) in &marks.windows {
            boxed(*r, c32(*c));
        }
    }
    if on.templates {
        for c in &marks.curves {
            let pts: Vec<Pos2> = c.points.iter().map(|p| at(p.0, p.1)).collect();
            painter.add(egui::Shape::line(pts, Stroke::new(1.5, c32(c.colour))));
        }
    }
    if on.fiducials {
        for p in &marks.fiducials {
            painter.circle_filled(at(p.0, p.1), 2.5, Color32::from_rgb(60, 160, 255));
        }
        for p in &marks.points {
            painter.circle_filled(at(p.0, p.1), 1.5, Color32::from_rgb(255, 60, 60));
        }
    }
}
