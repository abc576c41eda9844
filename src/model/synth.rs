//! A synthetic talking face with known geometry, like the thesis's Experiment II (§4.4.2): a
//! real face's texture on its enrolled model, deformed by known expression changes (eyes
//! closing, brows raised, a smile, the mouth opening) and a little head motion, rendered; the
//! adaptation is then scored against the known vertex positions, per Table 4.1 region.

use glam::{Vec2, Vec3};
use image::RgbaImage;

use super::adapt::{Adapter, Pose, Targets};
use super::mesh::Region;
use super::FaceModel;
use crate::gpu::{Kernels, Plane};
use crate::render::{rasterize, MeshDraw, MeshRenderer, Rendered};

/// Expression intensities in 0..1.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Expression {
    pub eyes_closed: f32,
    pub brows_up: f32,
    pub smile: f32,
    pub mouth_open: f32,
}

/// The schedule over `n` frames: a blink, brows up, a smile, the mouth opening, then all
/// together, each a raised-cosine bump; plus a slow roll of ±3° and a drift of a few pixels.
pub fn schedule(t: usize, n: usize) -> (Expression, f32, Vec2) {
    let u = t as f32 / n.max(1) as f32;
    let bump = |a: f32, b: f32| {
        if u <= a || u >= b {
            0.0
        } else {
            0.5 - 0.5 * (2.0 * std::f32::consts::PI * (u - a) / (b - a)).cos()
        }
    };
    let all = bump(0.8, 1.0);
    let e = Expression {
        eyes_closed: bump(0.05, 0.2).max(all),
        brows_up: bump(0.2, 0.4).max(all),
        smile: bump(0.4, 0.6).max(0.6 * all),
        mouth_open: bump(0.6, 0.8).max(all),
    };
    let tau = 2.0 * std::f32::consts::PI * u;
    let roll = 3f32.to_radians() * tau.sin();
    let shift = Vec2::new(4.0 * tau.sin(), 2.0 * (2.0 * tau).sin());
    (e, roll, shift)
}

/// The model's vertices deformed by `e` (model units; the model's own neutral shape at 0).
/// Each action moves its feature vertices and lets the motion fall off smoothly (Gaussian in
/// the distance to them) over the surrounding skin, as muscles pull skin.
pub fn deform(model: &FaceModel, e: &Expression) -> Vec<Vec3> {
    let mesh = &model.mesh;
    let p = &model.positions;
    let lm = |i: usize| p[mesh.landmarks[i] as usize];
    let eye_w = lm(39).distance(lm(36));
    let mouth_w = lm(54).distance(lm(48));
    let mut d = vec![Vec3::ZERO; p.len()];
    // The outline stays where the head is (only the jaw moves it); it is the boundary that
    // the rendered face meets the background at.
    let mut on_outline = vec![false; p.len()];
    for &v in &mesh.oval {
        on_outline[v as usize] = true;
    }
    let contour = |name: &str| {
        mesh.contours
            .iter()
            .find(|c| c.name == name)
            .map(|c| c.vertices.clone())
            .unwrap_or_default()
    };
    // Spreads the displacement `moved(v)` of the control vertices over the vertices `mask`
    // admits, by a Gaussian of the distance to the nearest control.
    let spread =
        |d: &mut [Vec3], controls: &[(u32, Vec3)], sigma: f32, mask: &dyn Fn(Vec3) -> bool| {
            for (i, q) in p.iter().enumerate() {
                if on_outline[i] || !mask(*q) {
                    continue;
                }
                let mut best = (f32::INFINITY, Vec3::ZERO);
                for &(c, dc) in controls {
                    let dist = p[c as usize].truncate().distance(q.truncate());
                    if dist < best.0 {
                        best = (dist, dc);
                    }
                }
                let w = (-best.0 * best.0 / (2.0 * sigma * sigma)).exp();
                d[i] += best.1 * w;
            }
        };
    // Eyes closing: the upper lid comes down 85 % of the way to the lower lid.
    for (upper, lower, corner_a, corner_b) in [
        ("upper lid (l)", "lower lid (l)", 36, 39),
        ("upper lid (r)", "lower lid (r)", 42, 45),
    ] {
        if e.eyes_closed <= 0.0 {
            break;
        }
        let lower = contour(lower);
        let line = (lm(corner_a).y + lm(corner_b).y) * 0.5;
        let centre = (lm(corner_a) + lm(corner_b)) * 0.5;
        let controls: Vec<(u32, Vec3)> = contour(upper)
            .iter()
            .map(|&v| {
                let q = p[v as usize];
                // The lower lid's height under this vertex.
                let low = lower
                    .iter()
                    .map(|&l| p[l as usize])
                    .min_by(|a, b| (a.x - q.x).abs().total_cmp(&(b.x - q.x).abs()))
                    .map_or(q.y, |l| l.y);
                (v, Vec3::new(0.0, (low - q.y) * 0.85 * e.eyes_closed, 0.0))
            })
            .collect();
        let reach = 1.2 * eye_w;
        spread(&mut d, &controls, 0.3 * eye_w, &|q| {
            q.y >= line && q.truncate().distance(centre.truncate()) < reach
        });
    }
    // Brows up: the brows rise by a quarter of an eye width, the forehead follows.
    if e.brows_up > 0.0 {
        let line = (lm(37).y + lm(44).y) * 0.5;
        let mut controls = Vec::new();
        for name in ["brow (l)", "brow (r)"] {
            for v in contour(name) {
                controls.push((v, Vec3::new(0.0, 0.25 * eye_w * e.brows_up, 0.0)));
            }
        }
        spread(&mut d, &controls, 0.7 * eye_w, &|q| q.y > line);
    }
    // Smile: the mouth corners go out and up, the cheeks with them.
    if e.smile > 0.0 {
        let controls = [
            (
                mesh.landmarks[48],
                Vec3::new(-0.12 * mouth_w, 0.08 * mouth_w, 0.0) * e.smile,
            ),
            (
                mesh.landmarks[54],
                Vec3::new(0.12 * mouth_w, 0.08 * mouth_w, 0.0) * e.smile,
            ),
            (
                mesh.landmarks[60],
                Vec3::new(-0.1 * mouth_w, 0.07 * mouth_w, 0.0) * e.smile,
            ),
            (
                mesh.landmarks[64],
                Vec3::new(0.1 * mouth_w, 0.07 * mouth_w, 0.0) * e.smile,
            ),
        ];
        spread(&mut d, &controls, 0.3 * mouth_w, &|_| true);
    }
    // Mouth opening: the jaw drops, the lower lip and chin fully, the cheeks beside the
    // mouth by less, the upper lip a little up.
    if e.mouth_open > 0.0 {
        let drop = 0.3 * mouth_w * e.mouth_open;
        let lip = 0.5 * (lm(62).y + lm(66).y);
        let band = 0.25 * mouth_w;
        let corners = 0.5 * (lm(48) + lm(54));
        for (i, q) in p.iter().enumerate() {
            let below = ((lip - q.y) / band).clamp(0.0, 1.0);
            let w = below * below * (3.0 - 2.0 * below);
            // Farther to the side, the jaw moves less (it hinges at the ears).
            let side = (-(q.x - corners.x).powi(2) / (2.0 * (1.2 * mouth_w).powi(2))).exp();
            d[i].y -= drop * w * (0.5 + 0.5 * side);
        }
        let controls: Vec<(u32, Vec3)> = contour("outer upper lip")
            .into_iter()
            .chain(contour("inner upper lip"))
            .map(|v| (v, Vec3::new(0.0, 0.04 * mouth_w * e.mouth_open, 0.0)))
            .collect();
        spread(&mut d, &controls, 0.15 * mouth_w, &|q| q.y >= lip);
    }
    p.iter().zip(&d).map(|(a, b)| *a + *b).collect()
}

/// One synthetic frame: the picture and the true image positions of every vertex.
pub struct SynthFrame {
    pub image: RgbaImage,
    pub truth: Vec<Vec3>,
    pub coverage: Vec<bool>,
}

pub struct Synthesizer<'a> {
    /// The model; `base` maps it onto `background`.
    pub model: &'a FaceModel,
    pub base: Pose,
    pub background: RgbaImage,
    pub frames: usize,
    pub renderer: Option<&'a MeshRenderer>,
}

impl Synthesizer<'_> {
    pub fn pose_at(&self, roll: f32, shift: Vec2) -> Pose {
        Pose {
            angle: self.base.angle + roll,
            tx: self.base.tx + shift.x,
            ty: self.base.ty + shift.y,
            ..self.base
        }
    }

    pub fn frame(&self, t: usize) -> SynthFrame {
        let (e, roll, shift) = schedule(t, self.frames);
        let pose = self.pose_at(roll, shift);
        let truth: Vec<Vec3> = deform(self.model, &e)
            .into_iter()
            .map(|q| pose.project(q))
            .collect();
        let draw = MeshDraw {
            positions: &truth,
            uvs: &self.model.uvs,
            triangles: &self.model.mesh.triangles,
        };
        let Rendered { image, coverage } = self
            .renderer
            .and_then(|r| r.render(&draw, &self.model.texture, &self.background).ok())
            .unwrap_or_else(|| rasterize(&draw, &self.model.texture, &self.background));
        SynthFrame {
            image,
            truth,
            coverage,
        }
    }
}

/// BT.601 luminance of an RGBA image (what the analysis's Y plane is before its low-pass).
pub fn luma(img: &RgbaImage) -> Plane {
    crate::gpu::cpu::color::luma(img.as_raw(), img.width(), img.height())
}

/// Table 4.1: mean vertex error per region, coarse and fine, over the vertices the springs
/// place (the fixed ones are given).
#[derive(Clone, Debug, Default)]
pub struct RegionErrors {
    /// (region, sum coarse, sum fine, count)
    pub rows: Vec<(Region, f64, f64, usize)>,
    pub whole: (f64, f64, usize),
}

impl RegionErrors {
    pub fn new() -> Self {
        Self {
            rows: Region::TABLE.iter().map(|&r| (r, 0.0, 0.0, 0)).collect(),
            whole: (0.0, 0.0, 0),
        }
    }

    pub fn add(
        &mut self,
        regions: &[Region],
        free: &[bool],
        truth: &[Vec3],
        coarse: &[Vec2],
        fine: &[Vec2],
    ) {
        for i in 0..truth.len() {
            if !free[i] {
                continue;
            }
            let t = truth[i].truncate();
            let (c, f) = (coarse[i].distance(t) as f64, fine[i].distance(t) as f64);
            if let Some(row) = self.rows.iter_mut().find(|r| r.0 == regions[i]) {
                row.1 += c;
                row.2 += f;
                row.3 += 1;
            }
            self.whole.0 += c;
            self.whole.1 += f;
            self.whole.2 += 1;
        }
    }

    /// (label, coarse mean, fine mean, vertex-frames) per row, then the whole face.
    pub fn table(&self) -> Vec<(&'static str, f64, f64, usize)> {
        let mean = |s: f64, n: usize| if n > 0 { s / n as f64 } else { f64::NAN };
        self.rows
            .iter()
            .map(|&(r, c, f, n)| (r.label(), mean(c, n), mean(f, n), n))
            .chain(std::iter::once((
                "whole face",
                mean(self.whole.0, self.whole.2),
                mean(self.whole.1, self.whole.2),
                self.whole.2,
            )))
            .collect()
    }
}

/// Runs the adaptation on every frame with the true feature vertices (Experiment II) and
/// collects Table 4.1; `each` sees every frame and its adaptation (for writing the clip).
pub fn evaluate(
    k: &dyn Kernels,
    synth: &Synthesizer,
    adapter: &Adapter,
    mut each: impl FnMut(usize, &SynthFrame, Option<&super::adapt::AdaptedMesh>) -> anyhow::Result<()>,
) -> anyhow::Result<(RegionErrors, Vec<super::adapt::AdaptStats>)> {
    let mut errors = RegionErrors::new();
    let mut stats = Vec::new();
    let free: Vec<bool> = adapter.fixed().iter().map(|f| !f).collect();
    let mut prev = None;
    for t in 0..synth.frames {
        let f = synth.frame(t);
        let truth2: Vec<Vec2> = f.truth.iter().map(|p| p.truncate()).collect();
        let adapted = adapter.track(k, &luma(&f.image), Targets::Known(&truth2), prev.as_ref());
        prev = adapted.clone();
        if let Some(a) = &adapted {
            errors.add(
                &adapter.model.mesh.regions,
                &free,
                &f.truth,
                &a.coarse,
                &a.fine,
            );
            stats.push(a.stats.clone());
        }
        each(t, &f, adapted.as_ref())?;
    }
    Ok((errors, stats))
}

/// The whole pipeline on the synthetic sequence: the templates find the features on the
/// rendered frames (no known vertices), the model adapts to them; errors over every vertex
/// (feature ones included), with the count of frames the analysis found a face in.
pub fn evaluate_with_templates(
    k: &dyn Kernels,
    synth: &Synthesizer,
    adapter: &Adapter,
) -> (RegionErrors, usize) {
    let (w, h) = synth.background.dimensions();
    let mut analyzer = crate::analysis::Analyzer::new(w, h);
    let mut errors = RegionErrors::new();
    let all = vec![true; adapter.model.positions.len()];
    let mut prev = None;
    let mut adapted_frames = 0;
    for t in 0..synth.frames {
        let f = synth.frame(t);
        let a = analyzer.process(k, f.image.as_raw(), t as u64);
        let adapted = a.landmarks.as_ref().and_then(|fs| {
            adapter.track(k, &a.planes.y, Targets::Points(&fs.points), prev.as_ref())
        });
        if let Some(m) = &adapted {
            adapted_frames += 1;
            errors.add(
                &adapter.model.mesh.regions,
                &all,
                &f.truth,
                &m.coarse,
                &m.fine,
            );
        }
        prev = adapted;
    }
    (errors, adapted_frames)
}
