//! Two-view individualization (thesis §2.2, Fig. 2.1): a frontal photo and a 90° profile of
//! the same head, same scale, on a plain background. Stage 1 separates the head from the
//! background, finds s1–s8 on the profile by LMCT (`profile`), Lf1–Lf3 / Rf1–Rf3 on the front
//! outline and the interior points V_f2 in search windows placed from them; stage 2
//! (`two_view_fit`) moves the generic model onto each view by displacement vectors (eqs.
//! 2.4–2.7), combines the two (eq. 2.8) and blends the two views' texture (eqs. 2.9–2.12).

use anyhow::{bail, Context, Result};
use glam::Vec2;
use image::RgbaImage;

use super::profile::{lmct, Kind, Lmct};
use super::two_view_fit::{build_model, Combine, ViewFeatures, Views};
use crate::model::{FaceMesh, FaceModel};

pub struct TwoViewResult {
    pub model: FaceModel,
    /// Detected fiducials in the front image (pixels), by name.
    pub front_points: Vec<(String, [f32; 2])>,
    /// Detected fiducials in the side image (pixels), by name: s1–s8 and the chin bottom.
    pub side_points: Vec<(String, [f32; 2])>,
    /// The model's vertices where they lie in the front and in the side photo (pixels).
    pub front_mesh: Vec<Vec2>,
    pub side_mesh: Vec<Vec2>,
}

/// Generic-model vertices of the profile features, top to bottom: s1 nasion, s2 nose tip,
/// s3 under the nose, s4 upper lip, s5 mouth, s6 lower lip, s7 under the lip, s8 chin, and
/// the chin's bottom. Each is the extreme of z along the generic midline that the thesis's
/// convex/concave rule would find there (s1–s8 alternate concave/convex), so the generic and
/// the image features mean the same thing.
pub(super) const PROFILE_VERTS: [u32; 9] = [168, 4, 164, 0, 13, 16, 18, 199, 152];
const PROFILE_NAMES: [&str; 9] = [
    "s1",
    "s2",
    "s3",
    "s4",
    "s5",
    "s6",
    "s7",
    "s8",
    "chin bottom",
];
/// The profile features LMCT's corners are matched to below the nose (`PROFILE_VERTS`
/// indices: s3..s7 and the chin bottom) and their concave/convex kind. s1 and s2 are found on
/// their own, and s8, the pogonion, as the chin's prominence between s7 and the chin bottom:
/// a receding chin has no corner there at all.
const BELOW_NOSE: [(usize, Kind); 6] = [
    (2, Kind::Concave),
    (3, Kind::Convex),
    (4, Kind::Concave),
    (5, Kind::Convex),
    (6, Kind::Concave),
    (8, Kind::Convex),
];
/// The generic midline, top to bottom (x = 0 in the generic model).
pub(super) const MIDLINE: [u32; 28] = [
    10, 151, 9, 8, 168, 6, 197, 195, 5, 4, 1, 19, 94, 2, 164, 0, 11, 12, 13, 14, 15, 16, 17, 18,
    200, 199, 175, 152,
];

/// Builds an individual model from a frontal and a profile photo (see the module doc).
/// Errors, one line each, when either image shows no head or no usable profile.
pub fn enroll_two_view(front: &RgbaImage, side: &RgbaImage) -> Result<TwoViewResult> {
    let k = &crate::gpu::cpu::CpuKernels;
    enroll(k, front, side, None, Combine::Mean, photo_yaw(k, front))
}

/// The front photo's points. A still photo: the tracker sees the same frame a few times, the
/// fits settle on it.
fn front_landmarks(
    k: &dyn crate::gpu::Kernels,
    front: &RgbaImage,
    source: crate::analysis::LandmarkSource,
) -> Option<crate::analysis::Landmarks> {
    let (w, h) = front.dimensions();
    let mut analyzer = crate::analysis::Analyzer::new(w, h);
    analyzer.set_landmarks(source);
    let mut found = None;
    for i in 0..3 {
        if let Some(l) = analyzer.process(k, front.as_raw(), i).landmarks {
            found = Some(l);
        }
    }
    found
}

/// The head's yaw in a photo (degrees, 0 facing the camera) from the face-mesh net's 3-D fit,
/// or `None` when the net finds no face there (a 90° profile mostly gives none).
pub fn photo_yaw(k: &dyn crate::gpu::Kernels, img: &RgbaImage) -> Option<f32> {
    let l = front_landmarks(k, img, crate::analysis::LandmarkSource::Net)?;
    mesh_yaw(&l.mesh?)
}

/// The yaw of the net's fit: the outer eye corners' (MediaPipe 33 and 263) 3-D span's angle
/// from the image plane.
fn mesh_yaw(m: &crate::analysis::landmark_net::MeshFit) -> Option<f32> {
    let (a, b) = (m.vertices.get(33)?, m.vertices.get(263)?);
    Some((b[2] - a[2]).atan2(b[0] - a[0]).to_degrees())
}

/// `enroll_two_view` with the front view's interior feature points taken from the deformable
/// templates of ch. 3 (the analysis run on the photo) instead of the thesis's Sobel-edge
/// extremes in search windows: the profile (LMCT, s1–s8), the outline and the side view are
/// the thesis's. The edge extremes pick up shading and stubble (see tests/two_view.rs).
pub fn enroll_two_view_templates(
    k: &dyn crate::gpu::Kernels,
    front: &RgbaImage,
    side: &RgbaImage,
) -> Result<TwoViewResult> {
    let points = front_landmarks(k, front, crate::analysis::LandmarkSource::Templates)
        .context("front view: the templates found no face")?
        .points;
    let targets: Vec<(u32, Vec2)> = points
        .iter()
        .map(|(&i, &(x, y))| {
            (
                crate::model::mesh::IBUG_TO_MEDIAPIPE[i as usize],
                Vec2::new(x, y),
            )
        })
        .collect();
    let yaw = photo_yaw(k, front);
    enroll(
        k,
        front,
        side,
        Some((&targets, &points)),
        Combine::Mean,
        yaw,
    )
}

/// `enroll_two_view` with the front view's shape taken from the face-mesh net
/// (`analysis::landmark_net`): all 468 of its vertices are the front targets, since the generic
/// mesh is the one it regresses. The profile and the side view are the thesis's.
pub fn enroll_two_view_net(
    k: &dyn crate::gpu::Kernels,
    front: &RgbaImage,
    side: &RgbaImage,
) -> Result<TwoViewResult> {
    let l = front_landmarks(k, front, crate::analysis::LandmarkSource::Net)
        .context("front view: the face-mesh net found no face")?;
    let mesh = l.mesh.context("front view: no mesh from the net")?;
    let targets: Vec<(u32, Vec2)> = mesh
        .vertices
        .iter()
        .enumerate()
        .map(|(i, p)| (i as u32, Vec2::new(p[0], p[1])))
        .collect();
    // Every vertex's front height is the net's measurement, the side's only the midline's.
    let yaw = mesh_yaw(&mesh);
    enroll(
        k,
        front,
        side,
        Some((&targets, &l.points)),
        Combine::Support,
        yaw,
    )
}

/// Front targets (mesh vertex, image point) replacing the thesis's, and the iBUG points to
/// report.
type FrontTargets<'a> = (
    &'a [(u32, Vec2)],
    &'a std::collections::BTreeMap<u32, (f32, f32)>,
);

fn enroll(
    k: &dyn crate::gpu::Kernels,
    front: &RgbaImage,
    side: &RgbaImage,
    templates: Option<FrontTargets>,
    combine: Combine,
    front_yaw: Option<f32>,
) -> Result<TwoViewResult> {
    let fmask = segment(front).context("front view")?;
    let smask = segment(side).context("side view")?;
    // The method needs a frontal and a 90° photo; swapped or repeated photos would still give a
    // "profile" (an ear's outline) and a model that is nonsense, so they are refused.
    if let Some(y) = photo_yaw(k, side).filter(|y| y.abs() < 45.0) {
        bail!(
            "side view: the face is turned only {:.0}° from the camera; the side photo must be \
             a profile (the head turned 90°)",
            y.abs()
        );
    }
    if let Some(y) = front_yaw.filter(|y| y.abs() > 25.0) {
        bail!(
            "front view: the head is turned {:.0}°; face the camera",
            y.abs()
        );
    }
    let side_a = analyse_side(&smask).context("side view")?;
    let mesh = FaceMesh::generic();
    let mut front_a = analyse_front(front, &fmask, &side_a, &mesh).context("front view")?;
    if let Some((targets, points)) = templates {
        // Every front target comes from the templates (or the net): the head silhouette's sides
        // are ears and hair, not the face outline (the chin template, iBUG 4–12, gives the
        // lower outline; the rest follows by eqs. 2.5–2.7).
        front_a.features.targets = targets.to_vec();
        front_a.points = points
            .iter()
            .map(|(i, &(x, y))| (format!("ibug{i}"), [x, y]))
            .collect();
    }
    let (side_scale, side_row_offset) = side_framing(&side_a, &front_a.features, &fmask)?;
    let views = Views {
        front,
        side,
        front_features: &front_a.features,
        side_features: &side_a.features,
        side_facing_right: side_a.right,
        side_scale,
        side_row_offset,
        combine,
    };
    let (model, front_mesh, side_mesh) = build_model(mesh, &views)?;
    Ok(TwoViewResult {
        model,
        front_points: front_a.points,
        side_points: side_a.points,
        front_mesh,
        side_mesh,
    })
}

/// A binary image: the head.
pub(super) struct Mask {
    pub w: usize,
    pub h: usize,
    pub on: Vec<bool>,
}

impl Mask {
    /// Per row, the leftmost and rightmost head pixel.
    fn extents(&self) -> Vec<Option<(i32, i32)>> {
        (0..self.h)
            .map(|y| {
                let row = &self.on[y * self.w..(y + 1) * self.w];
                let l = row.iter().position(|&b| b)?;
                let r = row.iter().rposition(|&b| b)?;
                Some((l as i32, r as i32))
            })
            .collect()
    }

    fn mirrored(&self) -> Mask {
        let mut on = vec![false; self.on.len()];
        for y in 0..self.h {
            for x in 0..self.w {
                on[y * self.w + x] = self.on[y * self.w + self.w - 1 - x];
            }
        }
        Mask {
            w: self.w,
            h: self.h,
            on,
        }
    }
}

/// Head/background separation (§2.2.1, Figs. 2.3–2.4): the background colour is the median
/// of the image border; a pixel's distance from it is thresholded by Otsu's method; the
/// largest 4-connected region, holes filled, is the head.
pub(super) fn segment(img: &RgbaImage) -> Result<Mask> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w < 32 || h < 32 {
        bail!("image {w}x{h} is too small to show a head (32 px a side at least)");
    }
    let px = |x: usize, y: usize| img.get_pixel(x as u32, y as u32).0;
    let border: Vec<(usize, usize)> = (0..w * h)
        .map(|i| (i % w, i / w))
        .filter(|&(x, y)| x < 2 || y < 2 || x + 2 >= w || y + 2 >= h)
        .collect();
    let bg = background_plane(&border, px);
    let dist: Vec<u8> = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let p = px(x, y);
            let d: f32 = (0..3)
                .map(|c| (p[c] as f32 - bg(c, x, y)).powi(2))
                .sum::<f32>()
                .sqrt();
            d.min(255.0) as u8
        })
        .collect();
    let mut hist = [0u64; 256];
    for &d in &dist {
        hist[d as usize] += 1;
    }
    let t = otsu(&hist);
    let max_d = dist.iter().copied().max().unwrap_or(0);
    if max_d < 24 || t < 8 {
        bail!("no head found: nothing in the image stands out from its background");
    }
    let fg: Vec<bool> = dist.iter().map(|&d| d > t).collect();
    let (comp, area) = largest_component(&fg, w, h);
    if area < (w * h / 100).max(400) {
        bail!(
            "no head found: the largest region that differs from the background is only {area} px"
        );
    }
    // Otsu splits the histogram between the background and the head's mean, so pale skin
    // (a lit nose tip, a bald crown) near the background's colour falls out and notches the
    // profile. Hysteresis: the head grows from Otsu's region into every pixel that stands out
    // from the background's own spread along the border.
    let low = {
        let mut b: Vec<u8> = border.iter().map(|&(x, y)| dist[y * w + x]).collect();
        let k = (b.len() * 98 / 100).min(b.len() - 1);
        let spread = *b.select_nth_unstable(k).1;
        (2 * spread as u32 + 8).min(t as u32) as u8
    };
    let open: Vec<bool> = dist.iter().map(|&d| d > low).collect();
    let comp = grow(&open, &comp, w, h);
    // Holes: what the border cannot reach through non-head pixels.
    let outside = {
        let inv: Vec<bool> = comp.iter().map(|&b| !b).collect();
        flood_from_border(&inv, w, h)
    };
    let on: Vec<bool> = outside.iter().map(|&o| !o).collect();
    Ok(Mask { w, h, on })
}

/// The background's colour over the image: per channel, the plane a + b·x + c·y fitted to the
/// border pixels by least squares, refitted on the four fifths that fit it best, so a photo's
/// uneven light is no distance from the background and a head or collar touching the border
/// does not bend the fit.
fn background_plane(
    border: &[(usize, usize)],
    px: impl Fn(usize, usize) -> [u8; 4],
) -> impl Fn(usize, usize, usize) -> f32 {
    let fit = |pts: &[(usize, usize)], c: usize| -> [f64; 3] {
        // Normal equations of [1 x y] · p = v.
        let mut a = [[0f64; 3]; 3];
        let mut b = [0f64; 3];
        for &(x, y) in pts {
            let r = [1.0, x as f64, y as f64];
            let v = px(x, y)[c] as f64;
            for i in 0..3 {
                for j in 0..3 {
                    a[i][j] += r[i] * r[j];
                }
                b[i] += r[i] * v;
            }
        }
        // `a` is symmetric, so rows or columns alike.
        let m = glam::DMat3::from_cols_array_2d(&a);
        if m.determinant().abs() > 1e-9 {
            (m.inverse() * glam::DVec3::from_array(b)).to_array()
        } else {
            [b[0] / pts.len().max(1) as f64, 0.0, 0.0]
        }
    };
    let eval = |p: &[f64; 3], x: usize, y: usize| p[0] + p[1] * x as f64 + p[2] * y as f64;
    let planes: [[f64; 3]; 3] = std::array::from_fn(|c| {
        let first = fit(border, c);
        let mut by_fit: Vec<(f64, (usize, usize))> = border
            .iter()
            .map(|&(x, y)| ((px(x, y)[c] as f64 - eval(&first, x, y)).abs(), (x, y)))
            .collect();
        by_fit.sort_by(|a, b| a.0.total_cmp(&b.0));
        let keep: Vec<(usize, usize)> =
            by_fit[..by_fit.len() * 4 / 5].iter().map(|e| e.1).collect();
        if keep.len() < 3 {
            first
        } else {
            fit(&keep, c)
        }
    });
    move |c, x, y| eval(&planes[c], x, y) as f32
}

/// Otsu's threshold: the level maximising the between-class variance.
fn otsu(hist: &[u64; 256]) -> u8 {
    let total: u64 = hist.iter().sum();
    let sum: f64 = hist
        .iter()
        .enumerate()
        .map(|(i, &c)| i as f64 * c as f64)
        .sum();
    let (mut w0, mut s0, mut best, mut best_t) = (0f64, 0f64, -1f64, 0u8);
    for (t, &c) in hist.iter().enumerate() {
        w0 += c as f64;
        s0 += t as f64 * c as f64;
        let w1 = total as f64 - w0;
        if w0 == 0.0 || w1 == 0.0 {
            continue;
        }
        let (m0, m1) = (s0 / w0, (sum - s0) / w1);
        let v = w0 * w1 * (m0 - m1).powi(2);
        if v > best {
            best = v;
            best_t = t as u8;
        }
    }
    best_t
}

fn largest_component(on: &[bool], w: usize, h: usize) -> (Vec<bool>, usize) {
    let mut label = vec![0u32; w * h];
    let (mut best, mut best_area, mut next) = (0u32, 0usize, 1u32);
    let mut stack = Vec::new();
    for s in 0..w * h {
        if !on[s] || label[s] != 0 {
            continue;
        }
        let mut area = 0;
        label[s] = next;
        stack.push(s);
        while let Some(i) = stack.pop() {
            area += 1;
            let (x, y) = (i % w, i / w);
            let mut visit = |j: usize| {
                if on[j] && label[j] == 0 {
                    label[j] = next;
                    stack.push(j);
                }
            };
            if x > 0 {
                visit(i - 1);
            }
            if x + 1 < w {
                visit(i + 1);
            }
            if y > 0 {
                visit(i - w);
            }
            if y + 1 < h {
                visit(i + w);
            }
        }
        if area > best_area {
            best_area = area;
            best = next;
        }
        next += 1;
    }
    (
        label.iter().map(|&l| l == best && best != 0).collect(),
        best_area,
    )
}

fn flood_from_border(open: &[bool], w: usize, h: usize) -> Vec<bool> {
    let border: Vec<bool> = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            x == 0 || y == 0 || x + 1 == w || y + 1 == h
        })
        .collect();
    grow(open, &border, w, h)
}

/// The pixels of `open` 4-connected to a seed that is itself open.
fn grow(open: &[bool], seeds: &[bool], w: usize, h: usize) -> Vec<bool> {
    let mut seen = vec![false; w * h];
    let mut stack: Vec<usize> = (0..w * h).filter(|&i| seeds[i] && open[i]).collect();
    for &i in &stack {
        seen[i] = true;
    }
    while let Some(i) = stack.pop() {
        let (x, y) = (i % w, i / w);
        let mut n = [usize::MAX; 4];
        if x > 0 {
            n[0] = i - 1;
        }
        if x + 1 < w {
            n[1] = i + 1;
        }
        if y > 0 {
            n[2] = i - w;
        }
        if y + 1 < h {
            n[3] = i + w;
        }
        for j in n.into_iter().filter(|&j| j != usize::MAX) {
            if open[j] && !seen[j] {
                seen[j] = true;
                stack.push(j);
            }
        }
    }
    seen
}

/// The outline facing +x of rows `y0..=y1` of `mask` as an edge image. The edge operator is
/// the boundary of the region behind the outline, so interior holes and the far side of the
/// head give no edges; each row's edge runs from next to the row above's outline column to
/// its own, so the curve is simple, 8-connected and monotone in the rows. Returns the edge image and the outline columns.
fn front_facing_edge(mask: &Mask, y0: usize, y1: usize) -> (Vec<bool>, Vec<i32>) {
    let ext = mask.extents();
    let mut e = vec![0i32; mask.h];
    let mut last = None;
    for y in y0..=y1.min(mask.h - 1) {
        let v = ext[y].map(|(_, r)| r).or(last).unwrap_or(0);
        e[y] = v;
        last = Some(v);
    }
    let mut edge = vec![false; mask.w * mask.h];
    for y in y0..=y1.min(mask.h - 1) {
        let prev = if y > y0 { e[y - 1] } else { e[y] };
        let from = prev + (e[y] - prev).signum();
        for x in from.min(e[y])..=from.max(e[y]) {
            edge[y * mask.w + x as usize] = true;
        }
    }
    (edge, e)
}

/// Cumulative arc length along a traced path.
pub(super) fn arc_lengths(path: &[(i32, i32)]) -> Vec<f32> {
    let mut a = vec![0f32; path.len()];
    for i in 1..path.len() {
        let (dx, dy) = (path[i].0 - path[i - 1].0, path[i].1 - path[i - 1].1);
        a[i] = a[i - 1] + ((dx * dx + dy * dy) as f32).sqrt();
    }
    a
}

pub(super) struct SideAnalysis {
    pub features: ViewFeatures,
    pub points: Vec<(String, [f32; 2])>,
    /// Image rows of the profile features (`PROFILE_VERTS` order), side-image rows.
    pub rows: [f32; 9],
    /// First head row (the top of the head) in the side image.
    pub top: usize,
    /// The face looks towards the image's right (else its left, and the features are in
    /// mirrored columns).
    pub right: bool,
}

/// How side-image rows map to front-image rows: (scale, offset), front = side · scale +
/// offset. Where the front view measures the profile's vertices itself (the net gives all
/// of them), a least-squares line through the pairs of rows, so two photos taken at different
/// distances or crops still agree; otherwise the thesis's assumption, one scale and the
/// heads' tops level.
fn side_framing(side: &SideAnalysis, front: &ViewFeatures, fmask: &Mask) -> Result<(f32, f32)> {
    let pairs: Vec<(f32, f32)> = PROFILE_VERTS
        .iter()
        .zip(side.rows)
        .filter_map(|(&v, rs)| {
            let &(_, p) = front.targets.iter().find(|t| t.0 == v)?;
            Some((rs, p.y))
        })
        .collect();
    let span = |f: fn(&(f32, f32)) -> f32| {
        let (lo, hi) = pairs
            .iter()
            .map(f)
            .fold((f32::MAX, f32::MIN), |(a, b), r| (a.min(r), b.max(r)));
        hi - lo
    };
    // Rows from nasion to chin on both sides, or the fit has no lever.
    if pairs.len() < PROFILE_VERTS.len() - 1 || span(|p| p.0) < 16.0 || span(|p| p.1) < 16.0 {
        return Ok((1.0, fmask_top(fmask) as f32 - side.top as f32));
    }
    let n = pairs.len() as f32;
    let (ms, mf) = pairs
        .iter()
        .fold((0.0, 0.0), |(a, b), p| (a + p.0 / n, b + p.1 / n));
    let sxy: f32 = pairs.iter().map(|p| (p.0 - ms) * (p.1 - mf)).sum();
    let sxx: f32 = pairs.iter().map(|p| (p.0 - ms).powi(2)).sum();
    let k = sxy / sxx;
    if !(0.5..=2.0).contains(&k) {
        bail!(
            "the side photo shows the face at {k:.2}× the front photo's size; take both from \
             about the same distance"
        );
    }
    Ok((k, mf - k * ms))
}

fn fmask_top(m: &Mask) -> usize {
    m.on.iter().position(|&b| b).map(|i| i / m.w).unwrap_or(0)
}

fn analyse_side(mask: &Mask) -> Result<SideAnalysis> {
    let ext = mask.extents();
    let Some(top) = ext.iter().position(|e| e.is_some()) else {
        bail!("no head found");
    };
    let bottom = ext.iter().rposition(|e| e.is_some()).unwrap_or(top);
    let hh = bottom - top;
    if hh < 32 {
        bail!("the head is only {hh} px tall");
    }
    // Which way the face looks: the nose tip is the extreme point of the profile, a bump on an
    // otherwise smooth outline; the back of the head has none of that size.
    let d = (hh / 20).max(2);
    let bump = |right: bool| -> (f32, usize) {
        let v = |y: usize| -> Option<f32> {
            ext[y].map(|(l, r)| if right { r as f32 } else { -(l as f32) })
        };
        let mut best = (f32::MIN, top);
        for y in (top + hh / 5).max(top + d)..(top + hh * 6 / 10).min(bottom - d) {
            if let (Some(a), Some(b), Some(c)) = (v(y - d), v(y), v(y + d)) {
                let s = b - 0.5 * (a + c);
                if s > best.0 {
                    best = (s, y);
                }
            }
        }
        best
    };
    let (br, bl) = (bump(true), bump(false));
    let right = br.0 >= bl.0;
    let (prom, yb) = if right { br } else { bl };
    if prom < (hh as f32 * 0.01).max(2.0) {
        bail!("no profile found: neither side of the head has a nose-like protrusion");
    }
    // Work in coordinates where the face looks towards +x.
    let m = if right {
        mask.mirrored().mirrored()
    } else {
        mask.mirrored()
    };
    let unmirror = |x: f32| if right { x } else { (mask.w - 1) as f32 - x };
    let mext = m.extents();
    let col = |y: usize| mext[y].map(|(_, r)| r).unwrap_or(i32::MIN);
    let s2_row = (yb.saturating_sub(d)..=(yb + d).min(bottom))
        .max_by_key(|&y| (col(y), std::cmp::Reverse(y)))
        .unwrap_or(yb);
    let dd = (s2_row - top) as f32;
    if dd < 12.0 {
        bail!("no profile found: the nose-like protrusion is at the top of the head");
    }
    let y1 = bottom.min(s2_row + dd as usize);
    let (edge, _) = front_facing_edge(&m, top, y1);
    let start = (col(top), top as i32);
    let r = lmct(&edge, m.w, m.h, start, 2, [0.0, 1.0], [1.0, 0.0]);
    if r.path.len() < 16 {
        bail!("the profile outline could not be traced");
    }
    let idx = select_profile(&r, &edge, &m, s2_row, dd);
    let arc = arc_lengths(&r.path);
    let mut rows = [0f32; 9];
    let mut points = Vec::new();
    let mut targets = Vec::new();
    for k in 0..9 {
        let p = r.path[idx[k]];
        rows[k] = p.1 as f32;
        points.push((
            PROFILE_NAMES[k].to_string(),
            [unmirror(p.0 as f32), p.1 as f32],
        ));
        targets.push((PROFILE_VERTS[k], Vec2::new(p.0 as f32, p.1 as f32)));
    }
    // The rest of the midline by direct proportional assignment: each vertex between two
    // features sits at its generic arc-length fraction of the path between them; above s1 the
    // path is followed up at the scale of the whole s1..chin span.
    let g = FaceMesh::generic();
    let gp = |v: u32| Vec2::new(g.positions[v as usize].z, -g.positions[v as usize].y);
    let mut garc = vec![0f32; MIDLINE.len()];
    for i in 1..MIDLINE.len() {
        garc[i] = garc[i - 1] + gp(MIDLINE[i]).distance(gp(MIDLINE[i - 1]));
    }
    let gpos = |v: u32| MIDLINE.iter().position(|&m| m == v).unwrap_or(0);
    let anchors: Vec<(usize, usize)> = PROFILE_VERTS
        .iter()
        .zip(idx)
        .map(|(&v, i)| (gpos(v), i))
        .collect();
    let scale = (arc[idx[8]] - arc[idx[0]]) / (garc[anchors[8].0] - garc[anchors[0].0]).max(1e-3);
    let at_arc = |a: f32| -> Vec2 {
        let i = arc.partition_point(|&x| x < a).min(r.path.len() - 1);
        Vec2::new(r.path[i].0 as f32, r.path[i].1 as f32)
    };
    for (mi, &v) in MIDLINE.iter().enumerate() {
        if PROFILE_VERTS.contains(&v) || v == 14 {
            continue;
        }
        let a = if mi < anchors[0].0 {
            arc[idx[0]] - (garc[anchors[0].0] - garc[mi]) * scale
        } else {
            let Some(w) = anchors.windows(2).find(|w| mi > w[0].0 && mi < w[1].0) else {
                continue;
            };
            let t = (garc[mi] - garc[w[0].0]) / (garc[w[1].0] - garc[w[0].0]).max(1e-6);
            arc[w[0].1] + t * (arc[w[1].1] - arc[w[0].1])
        };
        if a < 0.0 {
            continue;
        }
        targets.push((v, at_arc(a)));
    }
    // The mouth is closed in a neutral photo: both inner lips' midpoints are s5.
    targets.push((14, targets[4].1));
    Ok(SideAnalysis {
        features: ViewFeatures { targets },
        points,
        rows,
        top,
        right,
    })
}

/// Picks s1..s8 and the chin bottom among LMCT's corners (path indices): s2 is the profile's
/// extreme point; s1 the deepest concave point above it; s3..s8 the alternating
/// concave/convex sequence below it that is strongest (eq. 2.3's |C|) and nearest the generic
/// model's proportions; the chin bottom is the sharpest bend (largest |C_n|) under s8.
fn select_profile(r0: &Lmct, edge: &[bool], m: &Mask, s2_row: usize, dd: f32) -> [usize; 9] {
    let r = r0;
    let path = &r.path;
    let first_row = |row: f32| -> usize {
        path.iter()
            .position(|p| p.1 as f32 >= row)
            .unwrap_or(path.len() - 1)
    };
    let pidx = |c: &super::profile::Corner| -> usize {
        let (a, b) = (r.node_path[c.node], c.pos);
        // The corner's position may be a run's middle: the nearest path pixel to it.
        let lo = a.saturating_sub(40);
        let hi = (a + 40).min(path.len() - 1);
        (lo..=hi)
            .min_by(|&i, &j| {
                let di = (path[i].0 as f32 - b[0]).hypot(path[i].1 as f32 - b[1]);
                let dj = (path[j].0 as f32 - b[0]).hypot(path[j].1 as f32 - b[1]);
                di.total_cmp(&dj)
            })
            .unwrap_or(a)
    };
    let row = |i: usize| path[i].1 as f32;
    let colx = |i: usize| path[i].0 as f32;
    let tip_guess = (0..path.len())
        .filter(|&i| (row(i) - s2_row as f32).abs() <= 0.1 * dd)
        .max_by(|&i, &j| colx(i).total_cmp(&colx(j)))
        .unwrap_or_else(|| first_row(s2_row as f32));
    let s2 = r
        .corners
        .iter()
        .filter(|c| c.kind == Kind::Convex)
        .map(&pidx)
        .filter(|&i| {
            let d = (colx(i) - colx(tip_guess)).hypot(row(i) - row(tip_guess));
            d <= (0.015 * dd).max(2.0)
        })
        .min_by_key(|&i| i.abs_diff(tip_guess))
        .unwrap_or(tip_guess);
    // s1: the deepest point of the concavity between the forehead's front (its most
    // protruding point above the nose) and the nose tip, below their chord; an LMCT concave
    // corner within a few pixels of it is preferred (its node is the curvature's maximum).
    let s1_lo = row(s2) - 0.6 * dd;
    let s1_hi = row(s2) - 0.1 * dd;
    let brow = (0..s2)
        .filter(|&i| row(i) >= s1_lo && row(i) <= row(s2) - 0.2 * dd)
        .max_by(|&i, &j| colx(i).total_cmp(&colx(j)).then(j.cmp(&i)))
        .unwrap_or_else(|| first_row(s1_lo));
    let depth = |i: usize| -> f32 {
        let (a, b) = (
            Vec2::new(colx(brow), row(brow)),
            Vec2::new(colx(s2), row(s2)),
        );
        let d = (b - a).normalize_or_zero();
        let p = Vec2::new(colx(i), row(i)) - a;
        -(d.perp_dot(p))
    };
    let deepest = (brow..s2)
        .filter(|&i| row(i) <= s1_hi)
        .max_by(|&i, &j| depth(i).total_cmp(&depth(j)))
        .unwrap_or(brow);
    // LMCT's concave corner of largest |C| there is the nasion's bend; the deepest point under
    // the chord is only the fallback: on a shallow nasion the chord runs along the nose's
    // straight ridge and its deepest point slides down it (james: 37 px below the nasion).
    let s1 = r
        .corners
        .iter()
        .filter(|c| c.kind == Kind::Concave)
        .map(|c| (pidx(c), c.strength))
        .filter(|&(i, _)| i < s2 && row(i) >= s1_lo && row(i) <= s1_hi)
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
        .unwrap_or(deepest);
    // The thesis reads the profile along the image vertical, which assumes an upright head;
    // pitched, the lips and chin stop bulging along it. Their slopes are read instead along
    // the face's own vertical: the line from s1 that touches the lower profile in front.
    let (ax, ay) = (colx(s1), row(s1));
    let lower = (s2..path.len()).filter(|&i| row(i) >= row(s2) + 0.3 * (row(s2) - ay).max(2.0));
    let touch = lower
        .filter(|&i| row(i) <= row(s2) + 1.2 * dd)
        .max_by(|&i, &j| {
            let a = (colx(i) - ax).atan2(row(i) - ay);
            let b = (colx(j) - ax).atan2(row(j) - ay);
            a.total_cmp(&b)
        });
    let rot;
    let mut across = Vec2::X;
    let r = match touch {
        Some(t) => {
            let u = Vec2::new(colx(t) - ax, row(t) - ay).normalize_or_zero();
            if u.y > 0.5 {
                rot = lmct(edge, m.w, m.h, path[0], 2, [u.x, u.y], [u.y, -u.x]);
                if rot.path.len() == path.len() {
                    across = Vec2::new(u.y, -u.x);
                    &rot
                } else {
                    r
                }
            } else {
                r
            }
        }
        None => r,
    };
    // The most prominent path index across the face's vertical in lo..=hi: the middle of the
    // run of near-equals (half a pixel) around the first maximum.
    let prominence = |lo: usize, hi: usize| -> Option<usize> {
        if lo >= hi || hi >= path.len() {
            return None;
        }
        let v = |i: usize| across.dot(Vec2::new(colx(i), row(i)));
        let top = (lo..=hi).map(v).fold(f32::MIN, f32::max);
        let first = (lo..=hi).find(|&i| v(i) >= top - 1e-3)?;
        let (mut a, mut b) = (first, first);
        while a > lo && v(a - 1) >= top - 0.5 {
            a -= 1;
        }
        while b < hi && v(b + 1) >= top - 0.5 {
            b += 1;
        }
        Some((a + b) / 2)
    };
    // s2 on the tip's most prominent point, before the features below are measured from it.
    let tip_span = row(s2) - row(s1);
    let s2 = prominence(
        first_row(row(s2) - 0.5 * tip_span),
        first_row(row(s2) + 0.25 * tip_span),
    )
    .unwrap_or(s2);
    // Expected rows of s3..s8 and the chin bottom from the generic model's proportions,
    // scaled by the s1..s2 height.
    let g = FaceMesh::generic();
    let gy = |v: u32| g.positions[v as usize].y;
    let unit = (row(s2) - row(s1)).max(4.0) / (gy(PROFILE_VERTS[0]) - gy(PROFILE_VERTS[1]));
    let expect = |k: usize| row(s2) + (gy(PROFILE_VERTS[1]) - gy(PROFILE_VERTS[k])) * unit;
    let cands: Vec<(usize, Kind, f32)> = r
        .corners
        .iter()
        .map(|c| {
            (
                pidx(c),
                c.kind,
                c.strength + if c.sign_change { 1.0 } else { 0.0 },
            )
        })
        // The columella under the tip is no feature: s3 is a nose-tip height or more below.
        .filter(|&(i, _, _)| i > s2 && row(i) >= row(s2) + 0.3 * (row(s2) - row(s1)))
        .filter(|&(i, _, _)| row(i) <= row(s2) + 1.2 * dd)
        .collect();
    // DP over candidates in path order for s3..s7 and the chin bottom: each feature scores
    // its strength and how well its height gap from the one before matches the generic
    // model's gap (scaled by s1..s2), so a face longer or shorter than the generic one still
    // fits. The chin bottom is in the sequence so that its bend, the sharpest of the lower
    // profile, cannot pass for an earlier feature.
    const K: usize = BELOW_NOSE.len();
    let n = cands.len();
    let prev = |k: usize| if k == 0 { 1 } else { BELOW_NOSE[k - 1].0 };
    let gap = |k: usize| (gy(PROFILE_VERTS[prev(k)]) - gy(PROFILE_VERTS[BELOW_NOSE[k].0])) * unit;
    let score = |ci: usize, k: usize, prev_row: f32| -> f32 {
        let (i, _, s) = cands[ci];
        let g = gap(k);
        let d = row(i) - prev_row;
        if d < 2.0 {
            return f32::NEG_INFINITY;
        }
        let z = (d - g) / (g + 3.0);
        0.5 * (s + 0.05).ln() - 0.5 * z * z
    };
    let mut best = vec![[f32::NEG_INFINITY; K]; n];
    let mut from = vec![[usize::MAX; K]; n];
    for ci in 0..n {
        for k in 0..K {
            if cands[ci].1 != BELOW_NOSE[k].1 {
                continue;
            }
            if k == 0 {
                best[ci][0] = score(ci, 0, row(s2));
                continue;
            }
            for cj in 0..ci {
                if cands[cj].0 < cands[ci].0 && best[cj][k - 1] > f32::NEG_INFINITY {
                    let sc = score(ci, k, row(cands[cj].0));
                    if sc == f32::NEG_INFINITY {
                        continue;
                    }
                    let v = best[cj][k - 1] + sc;
                    if v > best[ci][k] {
                        best[ci][k] = v;
                        from[ci][k] = cj;
                    }
                }
            }
        }
    }
    let mut out = [0usize; 9];
    out[0] = s1;
    out[1] = s2;
    // The longest sequence found: with the chin bottom, else s3..s7 alone.
    let ends = [K, K - 1].map(|len| {
        (0..n)
            .filter(|&e| best[e][len - 1] > f32::NEG_INFINITY)
            .max_by(|&a, &b| best[a][len - 1].total_cmp(&best[b][len - 1]))
            .map(|e| (e, len))
    });
    let found = ends[0].or(ends[1]);
    match found {
        Some((mut ci, len)) => {
            for k in (0..len).rev() {
                out[BELOW_NOSE[k].0] = cands[ci].0;
                if k > 0 {
                    ci = from[ci][k];
                }
            }
        }
        None => {
            for k in 2..7 {
                out[k] = first_row(expect(k)).max(out[k - 1] + 1).min(path.len() - 1);
            }
        }
    }
    if found.is_none_or(|(_, len)| len < K) {
        // The chin bottom: the sharpest convex bend (largest C_n > 0) below s7 within half
        // as far again as the generic model's s7..chin-bottom gap.
        let s7 = out[6];
        let lim = row(s7) + 1.5 * gap(K - 1).max(4.0);
        out[8] = r
            .node_path
            .iter()
            .enumerate()
            .filter(|&(n, &p)| p > s7 + 1 && row(p) <= lim && r.curvature[n] > 0.0)
            .max_by(|a, b| r.curvature[a.0].total_cmp(&r.curvature[b.0]))
            .map(|(_, &p)| p)
            .unwrap_or_else(|| first_row(expect(8)).max(s7 + 2).min(path.len() - 1));
    }
    // s8 starts half-way; the prominence search below puts it on the chin's most forward point.
    out[7] = (out[6] + out[8]) / 2;
    // The lower lip and the chin are prominences too (labrale inferius, pogonion), placed like
    // s2. The upper lip (s4) stays LMCT's bend: its point is the vermilion's edge at the foot
    // of the philtrum, often as prominent as the lip, where the extreme would slide up
    // (james: 10 px).
    for k in [5usize, 7] {
        // Half-way to each neighbour: a flank sloping into the next feature is no bump.
        if let Some(i) = prominence((out[k - 1] + out[k]).div_ceil(2), (out[k] + out[k + 1]) / 2) {
            out[k] = i;
        }
    }
    out
}

pub(super) struct FrontAnalysis {
    pub features: ViewFeatures,
    pub points: Vec<(String, [f32; 2])>,
}

/// Luma and its Sobel gradient magnitude over a window.
struct Sobel {
    x0: i32,
    y0: i32,
    w: usize,
    h: usize,
    mag: Vec<f32>,
}

fn sobel(img: &RgbaImage, x0: i32, y0: i32, x1: i32, y1: i32) -> Option<Sobel> {
    let (iw, ih) = (img.width() as i32, img.height() as i32);
    let (x0, y0) = (x0.max(1), y0.max(1));
    let (x1, y1) = (x1.min(iw - 2), y1.min(ih - 2));
    if x1 <= x0 + 2 || y1 <= y0 + 2 {
        return None;
    }
    let luma = |x: i32, y: i32| {
        let p = img.get_pixel(x as u32, y as u32).0;
        0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32
    };
    let (w, h) = ((x1 - x0 + 1) as usize, (y1 - y0 + 1) as usize);
    let mut mag = vec![0f32; w * h];
    for y in y0..=y1 {
        for x in x0..=x1 {
            let l = |dx: i32, dy: i32| luma(x + dx, y + dy);
            let gx = l(1, -1) + 2.0 * l(1, 0) + l(1, 1) - l(-1, -1) - 2.0 * l(-1, 0) - l(-1, 1);
            let gy = l(-1, 1) + 2.0 * l(0, 1) + l(1, 1) - l(-1, -1) - 2.0 * l(0, -1) - l(1, -1);
            mag[(y - y0) as usize * w + (x - x0) as usize] = gx.hypot(gy);
        }
    }
    Some(Sobel { x0, y0, w, h, mag })
}

/// The strong edge segments of a search window (|∇| over a fraction of the window's
/// strongest, a predefined threshold relative to the window's contrast) and the extreme
/// points (leftmost, rightmost, upmost, downmost) of the segments (8-connected) of at least
/// `min_px` pixels together, or of the largest one alone. Only pixels `keep` accepts count.
fn window_extremes(
    s: &Sobel,
    frac: f32,
    min_px: usize,
    largest_only: bool,
    keep: impl Fn(i32, i32) -> bool,
) -> Option<[[f32; 2]; 4]> {
    let max = s.mag.iter().copied().fold(0f32, f32::max);
    if max < 20.0 {
        return None;
    }
    let strong: Vec<bool> = (0..s.w * s.h)
        .map(|i| {
            let (x, y) = (s.x0 + (i % s.w) as i32, s.y0 + (i / s.w) as i32);
            s.mag[i] >= frac * max && keep(x, y)
        })
        .collect();
    // An organ's edge often breaks into pieces, so by default all of a useful size count.
    let mut label = vec![false; s.w * s.h];
    let mut pts: Vec<(i32, i32)> = Vec::new();
    for st in 0..s.w * s.h {
        if !strong[st] || label[st] {
            continue;
        }
        let mut comp = vec![st];
        label[st] = true;
        let mut k = 0;
        while k < comp.len() {
            let i = comp[k];
            k += 1;
            let (x, y) = ((i % s.w) as i32, (i / s.w) as i32);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= s.w as i32 || ny >= s.h as i32 {
                        continue;
                    }
                    let j = ny as usize * s.w + nx as usize;
                    if strong[j] && !label[j] {
                        label[j] = true;
                        comp.push(j);
                    }
                }
            }
        }
        if largest_only {
            if comp.len() >= min_px && comp.len() > pts.len() {
                pts = comp
                    .iter()
                    .map(|&i| (s.x0 + (i % s.w) as i32, s.y0 + (i / s.w) as i32))
                    .collect();
            }
        } else if comp.len() >= min_px {
            pts.extend(
                comp.iter()
                    .map(|&i| (s.x0 + (i % s.w) as i32, s.y0 + (i / s.w) as i32)),
            );
        }
    }
    if pts.is_empty() {
        return None;
    }
    let f = |p: &(i32, i32)| [p.0 as f32, p.1 as f32];
    let l = pts.iter().min_by_key(|p| (p.0, p.1))?;
    let r = pts.iter().max_by_key(|p| (p.0, -p.1))?;
    let u = pts.iter().min_by_key(|p| p.1)?;
    let d = pts.iter().max_by_key(|p| p.1)?;
    Some([f(l), f(r), f(u), f(d)])
}

fn put(
    points: &mut Vec<(String, [f32; 2])>,
    targets: &mut Vec<(u32, Vec2)>,
    name: &str,
    v: u32,
    p: Vec2,
) {
    targets.push((v, p));
    points.push((name.to_string(), p.to_array()));
}

fn analyse_front(
    img: &RgbaImage,
    mask: &Mask,
    side: &SideAnalysis,
    mesh: &FaceMesh,
) -> Result<FrontAnalysis> {
    let ext = mask.extents();
    let Some(top) = ext.iter().position(|e| e.is_some()) else {
        bail!("no head found");
    };
    // Same scale, roughly the same placement: the top of the head is the same point of it in
    // both views, so it registers the side view's rows to the front's.
    let dy = top as f32 - side.top as f32;
    let rows: Vec<f32> = side.rows.iter().map(|r| r + dy).collect();
    let gy = |v: u32| mesh.positions[v as usize].y;
    // Generic y -> front row: piecewise linear through the profile features.
    let pairs: Vec<(f32, f32)> = PROFILE_VERTS
        .iter()
        .zip(&rows)
        .map(|(&v, &r)| (gy(v), r))
        .collect();
    let (g0, r0) = pairs[0];
    let (g8, r8) = pairs[8];
    let k = (r8 - r0) / (g0 - g8); // rows per generic unit
    if !(k.is_finite() && k > 0.5) {
        bail!("the profile features are out of order (s1 below the chin)");
    }
    let row_of = |g: f32| -> f32 {
        if g >= g0 {
            return r0 - (g - g0) * k;
        }
        if g <= g8 {
            return r8 + (g8 - g) * k;
        }
        for w in pairs.windows(2) {
            let ((ga, ra), (gb, rb)) = (w[0], w[1]);
            if g <= ga && g >= gb {
                let t = if ga > gb { (ga - g) / (ga - gb) } else { 0.0 };
                return ra + t * (rb - ra);
            }
        }
        r0 - (g - g0) * k
    };
    let rowi = |r: f32| (r.round().max(0.0) as usize).min(mask.h - 1);
    // The vertical fiducial line: the outline's midpoint over the eye-to-mouth rows.
    let mut mids: Vec<f32> = (rowi(rows[0])..=rowi(rows[4]))
        .filter_map(|y| ext[y].map(|(l, r)| (l + r) as f32 * 0.5))
        .collect();
    if mids.is_empty() {
        bail!("no head found at the profile's eye-to-mouth height");
    }
    let mid = mids.len() / 2;
    let xc = *mids.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
    let gx = |v: u32| mesh.positions[v as usize].x;
    let to_img = |v: u32| Vec2::new(xc + gx(v) * k, row_of(gy(v)));
    let mut targets: Vec<(u32, Vec2)> = Vec::new();
    let mut points: Vec<(String, [f32; 2])> = Vec::new();
    // The midline: on the fiducial line at the profile's heights (the front nose tip is the
    // line's intersection with s2's height).
    for &(v, p) in &side.features.targets {
        let name = PROFILE_VERTS
            .iter()
            .position(|&u| u == v)
            .map(|i| format!("midline {}", PROFILE_NAMES[i]))
            .unwrap_or_default();
        let q = Vec2::new(xc, p.y + dy);
        if name.is_empty() {
            targets.push((v, q));
        } else {
            put(&mut points, &mut targets, &name, v, q);
        }
    }
    // The outline, each side by LMCT in a frame where that side faces +x.
    let unit = (rows[1] - rows[0]).max(4.0);
    let y0 = rowi(rows[0] - 1.0 * unit);
    let y1 = rowi(rows[8] + 0.6 * unit);
    for (side_name, mirrored) in [("L", true), ("R", false)] {
        let m = if mirrored {
            mask.mirrored()
        } else {
            mask.mirrored().mirrored()
        };
        let ux = |x: f32| if mirrored { (mask.w - 1) as f32 - x } else { x };
        let (edge, e) = front_facing_edge(&m, y0, y1);
        let r = lmct(
            &edge,
            m.w,
            m.h,
            (e[y0], y0 as i32),
            2,
            [0.0, 1.0],
            [1.0, 0.0],
        );
        let corner_rows = |kind: Kind, lo: f32, hi: f32| {
            r.corners
                .iter()
                .filter(move |c| c.kind == kind && c.pos[1] >= lo && c.pos[1] <= hi)
        };
        let strongest = |kind: Kind, lo: f32, hi: f32| {
            corner_rows(kind, lo, hi)
                .max_by(|a, b| a.strength.total_cmp(&b.strength))
                .map(|c| c.pos)
        };
        // f3: where the jaw line meets the neck (concave); below it the silhouette is the
        // neck and the jaw is inside it.
        let f3 = strongest(Kind::Concave, rows[4], rows[8])
            .unwrap_or([e[rowi(rows[6])] as f32, rows[6]]);
        // f1, f2: where an ear joins the head above and below (concave), if an ear sticks out
        // (a convex bump between them); else the outline at the eye and under-nose heights.
        let ear = strongest(Kind::Convex, rows[0] - unit, rows[2] + 0.3 * unit);
        let mut f1 = [e[rowi(rows[0])] as f32, rows[0]];
        let mut f2 = [e[rowi(rows[2])] as f32, rows[2]];
        if let Some(ear) = ear {
            let above = corner_rows(Kind::Concave, ear[1] - 1.5 * unit, ear[1] - 2.0)
                .max_by(|a, b| a.strength.total_cmp(&b.strength));
            let below = corner_rows(Kind::Concave, ear[1] + 2.0, ear[1] + 1.5 * unit)
                .max_by(|a, b| a.strength.total_cmp(&b.strength));
            if let (Some(a), Some(b)) = (above, below) {
                let t = (ear[1] - a.pos[1]) / (b.pos[1] - a.pos[1]);
                let chord = a.pos[0] + t * (b.pos[0] - a.pos[0]);
                if ear[0] - chord > 0.15 * unit {
                    f1 = a.pos;
                    f2 = b.pos;
                }
            }
        }
        for (i, f) in [f1, f2, f3].iter().enumerate() {
            points.push((format!("{side_name}f{}", i + 1), [ux(f[0]), f[1]]));
        }
        // The fiducials f2 and f3 (below the ear, where the silhouette is the face's own
        // side) move the oval vertex at their height; the rest of the outline follows by
        // eq. 2.5. Above f2 the silhouette is the ear and the hair over the temple, wider
        // than the face; only where the outline runs steeply (the face's sides) does a height
        // say where along it a vertex is.
        let half = mesh.oval.iter().map(|&v| gx(v).abs()).fold(0f32, f32::max);
        for f in [f2, f3] {
            let near = mesh
                .oval
                .iter()
                .copied()
                .filter(|&v| {
                    let x = gx(v);
                    (mirrored && x < -0.65 * half) || (!mirrored && x > 0.65 * half)
                })
                .min_by(|&a, &b| {
                    (row_of(gy(a)) - f[1])
                        .abs()
                        .total_cmp(&(row_of(gy(b)) - f[1]).abs())
                });
            if let Some(v) = near {
                if (row_of(gy(v)) - f[1]).abs() <= 0.3 * unit {
                    targets.push((v, Vec2::new(ux(f[0]), row_of(gy(v)))));
                }
            }
        }
        let _ = f1;
    }
    // Interior points V_f2 in windows sized from the generic model at the profile's scale.
    let ew = (to_img(133).x - to_img(33).x).abs().max(4.0);
    for (name, outer, inner, up, down) in [
        ("eye l", 33u32, 133u32, 159u32, 145u32),
        ("eye r", 263, 362, 386, 374),
    ] {
        let (po, pi) = (to_img(outer), to_img(inner));
        let cy = (po.y + pi.y) * 0.5;
        let (xl, xr) = (po.x.min(pi.x) - 0.3 * ew, po.x.max(pi.x) + 0.3 * ew);
        let Some(s) = sobel(
            img,
            xl as i32,
            (cy - 0.4 * ew) as i32,
            xr as i32,
            (cy + 0.4 * ew) as i32,
        ) else {
            continue;
        };
        if let Some([l, r, u, d]) = window_extremes(&s, 0.3, 4, false, |_, _| true) {
            let (lv, rv) = if po.x < pi.x {
                (outer, inner)
            } else {
                (inner, outer)
            };
            put(
                &mut points,
                &mut targets,
                &format!("{name} corner"),
                lv,
                Vec2::from(l),
            );
            put(
                &mut points,
                &mut targets,
                &format!("{name} corner"),
                rv,
                Vec2::from(r),
            );
            put(
                &mut points,
                &mut targets,
                &format!("{name} top"),
                up,
                Vec2::from(u),
            );
            put(
                &mut points,
                &mut targets,
                &format!("{name} bottom"),
                down,
                Vec2::from(d),
            );
        }
    }
    for (name, outer, inner, mid) in [("brow l", 70u32, 107u32, 105u32), ("brow r", 300, 336, 334)]
    {
        let (po, pi, pm) = (to_img(outer), to_img(inner), to_img(mid));
        let (xl, xr) = (po.x.min(pi.x) - 0.3 * ew, po.x.max(pi.x) + 0.3 * ew);
        let eye_top = row_of(gy(159)) - 0.15 * ew;
        let Some(s) = sobel(
            img,
            xl as i32,
            (pm.y - 0.6 * ew) as i32,
            xr as i32,
            eye_top as i32,
        ) else {
            continue;
        };
        if let Some([l, r, u, _]) = window_extremes(&s, 0.35, 6, false, |_, _| true) {
            let (lv, rv) = if po.x < pi.x {
                (outer, inner)
            } else {
                (inner, outer)
            };
            put(
                &mut points,
                &mut targets,
                &format!("{name} end"),
                lv,
                Vec2::from(l),
            );
            put(
                &mut points,
                &mut targets,
                &format!("{name} end"),
                rv,
                Vec2::from(r),
            );
            put(
                &mut points,
                &mut targets,
                &format!("{name} top"),
                mid,
                Vec2::new(pm.x, u[1]),
            );
        }
    }
    // Nostrils: the strong edges around the under-nose height, their leftmost and rightmost.
    {
        let half = (to_img(327).x - to_img(98).x).abs() * 0.5 * 1.6;
        let (lo, hi) = (rows[1] + 0.2 * (rows[2] - rows[1]), rows[2] + 0.1 * unit);
        if let Some(s) = sobel(
            img,
            (xc - half) as i32,
            lo as i32,
            (xc + half) as i32,
            hi as i32,
        ) {
            if let Some([l, r, _, _]) = window_extremes(&s, 0.35, 4, false, |_, _| true) {
                put(&mut points, &mut targets, "nostril l", 98, Vec2::from(l));
                put(&mut points, &mut targets, "nostril r", 327, Vec2::from(r));
            }
        }
    }
    // Mouth corners: the ends of the lip line's strong edges around s5's height.
    {
        let half = (to_img(291).x - to_img(61).x).abs() * 0.5 * 1.5;
        let band = 0.5 * (rows[5] - rows[3]).max(4.0);
        let (lo, hi) = (rows[4] - band, rows[4] + band);
        if let Some(s) = sobel(
            img,
            (xc - half) as i32,
            lo as i32,
            (xc + half) as i32,
            hi as i32,
        ) {
            if let Some([l, r, _, _]) = window_extremes(&s, 0.4, 6, true, |_, _| true) {
                put(&mut points, &mut targets, "mouth l", 61, Vec2::from(l));
                put(&mut points, &mut targets, "mouth r", 291, Vec2::from(r));
                // The inner lip corners coincide with the outer ones when the mouth is shut.
                targets.push((78, Vec2::from(l)));
                targets.push((308, Vec2::from(r)));
            }
        }
    }
    Ok(FrontAnalysis {
        features: ViewFeatures { targets },
        points,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgba;

    /// A dark disc "head" on a pale background, with a pale patch on its right edge: what
    /// a lit nose tip is to Otsu's threshold, which sits between the background and the head.
    #[test]
    fn pale_skin_at_the_outline_stays_in_the_head() {
        let (w, h) = (200u32, 200u32);
        let bg = Rgba([196, 206, 222, 255]);
        let mut img = RgbaImage::from_pixel(w, h, bg);
        for (x, y, p) in img.enumerate_pixels_mut() {
            let (dx, dy) = (x as f32 - 100.0, y as f32 - 100.0);
            if dx * dx + dy * dy < 60.0 * 60.0 {
                // Skin 70 grey levels from the background; the patch only ~40.
                *p = if dx > 45.0 && dy.abs() < 8.0 {
                    Rgba([170, 178, 196, 255])
                } else {
                    Rgba([150, 160, 150, 255])
                };
            }
        }
        let m = segment(&img).expect("a head");
        let ext = m.extents();
        for (y, e) in ext.iter().enumerate().take(108).skip(93) {
            let (_, r) = e.expect("head row");
            let edge = 100.0 + (60.0f32.powi(2) - (y as f32 - 100.0).powi(2)).sqrt();
            assert!(
                (r as f32 - edge).abs() <= 1.5,
                "row {y}: the head ends at {r}, its edge is at {edge:.1}"
            );
        }
        // The background is not grown into.
        assert!(!m.on[5 * w as usize + 5]);
        assert!(!m.on[100 * w as usize + 170]);
    }
}
