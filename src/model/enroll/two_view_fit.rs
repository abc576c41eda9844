//! Two-view enrollment, stage 2 (thesis §2.2.2): the generic model modified per view by
//! displacement vectors (eqs. 2.4–2.7), the views combined (eq. 2.8), and the texture blended
//! from both photos (eqs. 2.9–2.12).

use anyhow::{bail, Result};
use glam::{Vec2, Vec3};
use image::{Rgba, RgbaImage};

use crate::model::{FaceMesh, FaceModel};
use crate::render::raster::sample_bilinear;

/// One view's feature points: generic vertex -> where it is in that view's image plane
/// (pixels; for the side view the columns are those of a face looking towards +x).
#[derive(Clone, Debug, Default)]
pub struct ViewFeatures {
    pub targets: Vec<(u32, Vec2)>,
}

pub(super) struct Views<'a> {
    pub front: &'a RgbaImage,
    pub side: &'a RgbaImage,
    pub front_features: &'a ViewFeatures,
    pub side_features: &'a ViewFeatures,
    pub side_facing_right: bool,
    /// Front-image pixels per side-image pixel: a side row r is front row r · scale + offset.
    pub side_scale: f32,
    /// See `side_scale`.
    pub side_row_offset: f32,
    pub combine: Combine,
}

const TEXTURE_SIZE: u32 = 512;

/// How eq. 2.8 takes a vertex's height from the two views.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Combine {
    /// The thesis: the mean of the two.
    Mean,
    /// Weighted by each view's support (`support`).
    Support,
}

/// A view's support for each vertex: 1 at its feature points, falling as 1 / (1 + (d / σ)²)
/// with the generic model's distance d to the nearest one, σ a tenth of the eyes' span.
fn support(mesh: &FaceMesh, targets: &[(u32, Vec2)]) -> Vec<f32> {
    let lm = |i: usize| mesh.positions[mesh.landmarks[i] as usize];
    let sigma = 0.1 * lm(36).distance(lm(45));
    let feat: Vec<Vec3> = targets
        .iter()
        .filter_map(|&(v, _)| mesh.positions.get(v as usize).copied())
        .collect();
    mesh.positions
        .iter()
        .map(|p| {
            let d2 = feat
                .iter()
                .map(|q| q.distance_squared(*p))
                .fold(f32::MAX, f32::min);
            1.0 / (1.0 + d2 / (sigma * sigma))
        })
        .collect()
}

/// The generic model placed in a view by the least-squares scale and shift of its feature
/// vertices onto their targets (no rotation: the photos are upright), so the displacement
/// vectors are what differs between the person and the generic face, not the framing.
fn place(generic: &[Vec2], targets: &[(u32, Vec2)]) -> Vec<Vec2> {
    let n = targets.len() as f32;
    let gm = targets
        .iter()
        .map(|&(v, _)| generic[v as usize])
        .sum::<Vec2>()
        / n;
    let pm = targets.iter().map(|&(_, p)| p).sum::<Vec2>() / n;
    let (mut num, mut den) = (0f32, 0f32);
    for &(v, p) in targets {
        let g = generic[v as usize] - gm;
        num += g.dot(p - pm);
        den += g.length_squared();
    }
    let s = if den > 1e-9 { num / den } else { 1.0 };
    generic.iter().map(|&g| (g - gm) * s + pm).collect()
}

/// eqs. 2.4–2.7 in one view plane: feature points move by their displacement vector
/// DV_f = P_f − V_f, every other vertex by the interpolation of `model::displacement`.
pub(super) fn deform(placed: &[Vec2], targets: &[(u32, Vec2)]) -> Vec<Vec2> {
    crate::model::displacement::interpolate(placed, targets)
}

/// The built model, and its vertices where they lie in the front and in the side photo.
pub(super) type Built = (FaceModel, Vec<Vec2>, Vec<Vec2>);

pub(super) fn build_model(mesh: FaceMesh, v: &Views) -> Result<Built> {
    if v.front_features.targets.len() < 4 || v.side_features.targets.len() < 4 {
        bail!("too few feature points to fit the generic model");
    }
    // Front plane (x, y) and side plane (z, y), both in image axes (rows down).
    let gf: Vec<Vec2> = mesh
        .positions
        .iter()
        .map(|p| Vec2::new(p.x, -p.y))
        .collect();
    let gs: Vec<Vec2> = mesh
        .positions
        .iter()
        .map(|p| Vec2::new(p.z, -p.y))
        .collect();
    let front = deform(
        &place(&gf, &v.front_features.targets),
        &v.front_features.targets,
    );
    // The side plane in front-image pixels, so depth and height share the front's scale.
    let k = v.side_scale;
    let side_targets: Vec<(u32, Vec2)> = v
        .side_features
        .targets
        .iter()
        .map(|&(i, p)| (i, p * k))
        .collect();
    let side = deform(&place(&gs, &side_targets), &side_targets);
    // eq. 2.8: (x, y, z) = (x_f, (y_f + y_s) / 2, z_s), in pixels (both photos share a scale);
    // here y is each view's height weighted by how near that view's feature points are (the
    // thesis's mean where both are equally near): the profile measures the midline only, so
    // off it the side view's height is the generic model's guess, not a measurement.
    let weights: Vec<(f32, f32)> = match v.combine {
        Combine::Mean => vec![(1.0, 1.0); mesh.positions.len()],
        Combine::Support => support(&mesh, &v.front_features.targets)
            .into_iter()
            .zip(support(&mesh, &v.side_features.targets))
            .collect(),
    };
    let positions: Vec<Vec3> = front
        .iter()
        .zip(&side)
        .zip(&weights)
        .map(|((f, s), &(wf, ws))| {
            let y = (wf * f.y + ws * (s.y + v.side_row_offset)) / (wf + ws);
            Vec3::new(f.x, -y, s.x)
        })
        .collect();
    if positions.iter().any(|p| !p.is_finite()) {
        bail!("the fitted model has non-finite coordinates");
    }
    let side_px: Vec<Vec2> = side
        .iter()
        .zip(&positions)
        .map(|(s, p)| {
            let x = if v.side_facing_right {
                s.x / k
            } else {
                (v.side.width() - 1) as f32 - s.x / k
            };
            Vec2::new(x, (-p.y - v.side_row_offset) / k)
        })
        .collect();
    let front_px: Vec<Vec2> = positions.iter().map(|p| Vec2::new(p.x, -p.y)).collect();
    let (texture, uvs) = blend_texture(&mesh, &positions, &front_px, &side_px, v);
    let mut model = FaceModel {
        mesh,
        positions,
        texture,
        uvs,
        source: "two-view".into(),
    };
    model.normalise();
    Ok((model, front_px, side_px))
}

fn vertex_normals(mesh: &FaceMesh, p: &[Vec3]) -> Vec<Vec3> {
    let mut n = vec![Vec3::ZERO; p.len()];
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| i as usize);
        let f = (p[b] - p[a]).cross(p[c] - p[a]);
        for i in [a, b, c] {
            n[i] += f;
        }
    }
    // The winding's sense is the mesh's; the face looks towards +z on the whole.
    let sense = if n.iter().map(|v| v.z).sum::<f32>() < 0.0 {
        -1.0
    } else {
        1.0
    };
    n.iter().map(|v| (*v * sense).normalize_or_zero()).collect()
}

/// eqs. 2.9–2.12 on a cylindrical unwrap: texel (u, v) is azimuth and height about a
/// vertical axis behind the face; each texel's surface point is looked up in the front photo
/// (I_0) and the side photo (I_90, by symmetry also for the far cheek) and blended
/// I_t = sin²t · I_90 + cos²t · I_0, t the surface normal's azimuth from the front camera:
/// each photo counts most where it sees the surface head-on.
fn blend_texture(
    mesh: &FaceMesh,
    pos: &[Vec3],
    front_px: &[Vec2],
    side_px: &[Vec2],
    v: &Views,
) -> (RgbaImage, Vec<Vec2>) {
    let normals = vertex_normals(mesh, pos);
    let (lo, hi) = pos
        .iter()
        .fold((Vec3::MAX, Vec3::MIN), |(a, b), &p| (a.min(p), b.max(p)));
    let axis_z = lo.z - 0.3 * (hi.x - lo.x);
    let axis_x = (lo.x + hi.x) * 0.5;
    let theta: Vec<f32> = pos
        .iter()
        .map(|p| (p.x - axis_x).atan2(p.z - axis_z))
        .collect();
    let (t0, t1) = theta
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &t| (a.min(t), b.max(t)));
    let span_t = (t1 - t0).max(1e-6);
    let span_y = (hi.y - lo.y).max(1e-6);
    let uvs: Vec<Vec2> = pos
        .iter()
        .zip(&theta)
        .map(|(p, &t)| {
            Vec2::new(
                0.02 + 0.96 * (t - t0) / span_t,
                0.02 + 0.96 * (hi.y - p.y) / span_y,
            )
        })
        .collect();
    let size = TEXTURE_SIZE;
    let mut tex = RgbaImage::from_pixel(size, size, Rgba([0, 0, 0, 0]));
    let inside = |img: &RgbaImage, p: Vec2| {
        p.x >= 0.0
            && p.y >= 0.0
            && p.x <= (img.width() - 1) as f32
            && p.y <= (img.height() - 1) as f32
    };
    let sample = |img: &RgbaImage, p: Vec2| {
        let uv = Vec2::new(
            (p.x + 0.5) / img.width() as f32,
            (p.y + 0.5) / img.height() as f32,
        );
        sample_bilinear(img, uv)
    };
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| i as usize);
        let q = [a, b, c].map(|i| uvs[i] * size as f32 - Vec2::splat(0.5));
        let area = (q[1] - q[0]).perp_dot(q[2] - q[0]);
        if area.abs() < 1e-9 {
            continue;
        }
        let min = q[0].min(q[1]).min(q[2]).ceil().max(Vec2::ZERO);
        let max = q[0]
            .max(q[1])
            .max(q[2])
            .floor()
            .min(Vec2::splat((size - 1) as f32));
        if min.x > max.x || min.y > max.y {
            continue;
        }
        for y in min.y as u32..=max.y as u32 {
            for x in min.x as u32..=max.x as u32 {
                let p = Vec2::new(x as f32, y as f32);
                let b0 = (q[1] - p).perp_dot(q[2] - p) / area;
                let b1 = (q[2] - p).perp_dot(q[0] - p) / area;
                let b2 = 1.0 - b0 - b1;
                if b0 < -1e-4 || b1 < -1e-4 || b2 < -1e-4 {
                    continue;
                }
                let mix = |f: &dyn Fn(usize) -> Vec2| f(a) * b0 + f(b) * b1 + f(c) * b2;
                let fp = mix(&|i| front_px[i]);
                let sp = mix(&|i| side_px[i]);
                let n = normals[a] * b0 + normals[b] * b1 + normals[c] * b2;
                // t: the normal's azimuth from the front camera (eqs. 2.10-2.11).
                let horiz = n.x.hypot(n.z).max(1e-6);
                let cos_t = (n.z / horiz).clamp(-1.0, 1.0);
                let mut w2 = cos_t * cos_t;
                if cos_t < 0.0 {
                    w2 = 0.0;
                }
                let mut w1 = 1.0 - w2; // eq. 2.12
                let (fin, sin) = (inside(v.front, fp), inside(v.side, sp));
                if !sin {
                    w1 = 0.0;
                }
                if !fin {
                    w2 = 0.0;
                }
                let tot = w1 + w2;
                if tot <= 0.0 {
                    continue;
                }
                let f = if fin { sample(v.front, fp) } else { [0; 4] };
                let s = if sin { sample(v.side, sp) } else { [0; 4] };
                let mut out = [0u8; 4];
                for ch in 0..3 {
                    out[ch] = ((w1 * s[ch] as f32 + w2 * f[ch] as f32) / tot).round() as u8;
                }
                out[3] = 255;
                tex.put_pixel(x, y, Rgba(out));
            }
        }
    }
    fill_gaps(&mut tex);
    (tex, uvs)
}

/// Texels no triangle covers take their nearest covered neighbour's colour (a few dilation
/// passes), so bilinear sampling at a triangle's edge does not bleed black in.
fn fill_gaps(tex: &mut RgbaImage) {
    let (w, h) = tex.dimensions();
    for _ in 0..4 {
        let src = tex.clone();
        for y in 0..h {
            for x in 0..w {
                if src.get_pixel(x, y).0[3] != 0 {
                    continue;
                }
                let mut acc = [0u32; 3];
                let mut n = 0;
                for (dx, dy) in [(-1i32, 0i32), (1, 0), (0, -1), (0, 1)] {
                    let (nx, ny) = (x as i32 + dx, y as i32 + dy);
                    if nx < 0 || ny < 0 || nx >= w as i32 || ny >= h as i32 {
                        continue;
                    }
                    let p = src.get_pixel(nx as u32, ny as u32).0;
                    if p[3] != 0 {
                        for c in 0..3 {
                            acc[c] += p[c] as u32;
                        }
                        n += 1;
                    }
                }
                if n > 0 {
                    let c = acc.map(|a| (a / n) as u8);
                    tex.put_pixel(x, y, Rgba([c[0], c[1], c[2], 255]));
                }
            }
        }
    }
    for p in tex.pixels_mut() {
        p.0[3] = 255;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_views_support_is_one_at_its_points_and_falls_away_from_them() {
        let mesh = FaceMesh::generic();
        let nose_tip = 4u32;
        let s = support(&mesh, &[(nose_tip, Vec2::ZERO)]);
        assert!((s[nose_tip as usize] - 1.0).abs() < 1e-6);
        let d = |i: usize| mesh.positions[i].distance(mesh.positions[nose_tip as usize]);
        let mut by_distance: Vec<usize> = (0..mesh.positions.len()).collect();
        by_distance.sort_by(|&a, &b| d(a).total_cmp(&d(b)));
        for w in by_distance.windows(2) {
            assert!(s[w[0]] >= s[w[1]] - 1e-6);
        }
        // The jaw's end, far from the nose, is barely supported.
        let jaw = mesh.landmarks[0] as usize;
        assert!(s[jaw] < 0.05, "{}", s[jaw]);
    }
}
