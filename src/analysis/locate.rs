//! Facial-organ localization (§3.3): global region growing from the head centre with the
//! weighted chessboard distance (eq. 3.9) and the dynamic seed/threshold iteration (eq. 3.10),
//! feature blobs, k-means into eyes / nose / mouth with the symmetry check (eq. 3.13), local
//! region growing on luminance with a smaller threshold, and window shrinking (eqs. 3.14–3.18).

use super::templates::fields::crop_plane;
use crate::gpu::{Blob, ColorPlanes, GrowParams, Kernels, Mask, Plane, Rect};

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Organ {
    EyeL,
    EyeR,
    Nose,
    Mouth,
}

#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct OrganWindows {
    pub eye_l: Rect,
    pub eye_r: Rect,
    pub nose: Rect,
    pub mouth: Rect,
}

impl OrganWindows {
    pub fn get(&self, o: Organ) -> Rect {
        match o {
            Organ::EyeL => self.eye_l,
            Organ::EyeR => self.eye_r,
            Organ::Nose => self.nose,
            Organ::Mouth => self.mouth,
        }
    }
    fn get_mut(&mut self, o: Organ) -> &mut Rect {
        match o {
            Organ::EyeL => &mut self.eye_l,
            Organ::EyeR => &mut self.eye_r,
            Organ::Nose => &mut self.nose,
            Organ::Mouth => &mut self.mouth,
        }
    }
    pub fn translate(&self, dx: i32, dy: i32) -> Self {
        let t = |r: Rect| Rect::new(r.left + dx, r.top + dy, r.right + dx, r.bottom + dy);
        Self {
            eye_l: t(self.eye_l),
            eye_r: t(self.eye_r),
            nose: t(self.nose),
            mouth: t(self.mouth),
        }
    }
}

pub const ORGANS: [Organ; 4] = [Organ::EyeL, Organ::EyeR, Organ::Nose, Organ::Mouth];

#[derive(Clone, Debug)]
pub struct LocateConfig {
    /// Chessboard weights for (Y, U, V) (eq. 3.9).
    pub weights: [f32; 3],
    /// Global growing threshold D_T: first value and the range the iteration may use.
    pub grow_thresholds: Vec<f32>,
    /// T_l as a fraction of the head area (thesis: 1/2 of the silhouette; our head box also
    /// holds hair and background corners, so less of it is skin).
    pub t_low: f32,
    /// Local growing threshold D_Ts on luminance (0..255).
    pub local_threshold: f32,
    /// Below this symmetry confidence (eq. 3.13) the eye pair is searched among all pairs.
    pub min_symmetry: f32,
    /// Check each blob window against the face-proportion prior (`geometry_windows`) and
    /// fall back to the prior where they disagree; off = the thesis's method alone.
    pub use_prior: bool,
}

impl Default for LocateConfig {
    fn default() -> Self {
        Self {
            weights: [0.25, 1.0, 1.0],
            grow_thresholds: vec![8.0, 10.0, 12.0, 15.0, 18.0, 22.0, 27.0, 33.0],
            t_low: 0.35,
            local_threshold: 22.0,
            min_symmetry: 0.25,
            use_prior: true,
        }
    }
}

/// Everything localization decided in one frame (crop-relative masks for the overlays).
#[derive(Clone, Debug)]
pub struct Localization {
    pub windows: OrganWindows,
    /// "blobs" (this frame's feature blobs), "tracked" (previous windows moved with the head),
    /// "geometry" (face proportions in the head box: nothing better was found).
    pub source: &'static str,
    pub crop: Rect,
    pub skin: Mask,
    pub seed: (i32, i32),
    pub threshold: f32,
    pub blobs: Vec<(Blob, Option<Organ>)>,
    pub symmetry: f32,
    /// Feature pixels of the local growing, per organ (crop coordinates).
    pub local_features: Mask,
    /// True when eyes, nose and mouth all came from blobs of this frame.
    pub complete: bool,
}

fn crop_planes(c: &ColorPlanes, r: &Rect) -> ColorPlanes {
    ColorPlanes {
        y: crop_plane(&c.y, r),
        u: crop_plane(&c.u, r),
        v: crop_plane(&c.v, r),
        hue: crop_plane(&c.hue, r),
        sat: crop_plane(&c.sat, r),
    }
}

fn mean3(p: &Plane, x: i32, y: i32) -> f32 {
    let mut s = 0.0;
    for dy in -1..=1 {
        for dx in -1..=1 {
            s += p.get_clamped(x + dx, y + dy);
        }
    }
    s / 9.0
}

/// 1-D k-means with two classes (the thesis's classifier on vertical or horizontal distance).
fn two_means(vals: &[f32], mut c0: f32, mut c1: f32) -> Vec<usize> {
    let mut assign = vec![0usize; vals.len()];
    for _ in 0..20 {
        for (a, &v) in assign.iter_mut().zip(vals) {
            *a = ((v - c1).abs() < (v - c0).abs()) as usize;
        }
        let mean = |k: usize| {
            let (s, n) = vals
                .iter()
                .zip(&assign)
                .filter(|(_, &a)| a == k)
                .fold((0.0, 0), |(s, n), (&v, _)| (s + v, n + 1));
            (n > 0).then(|| s / n as f32)
        };
        let (n0, n1) = (mean(0).unwrap_or(c0), mean(1).unwrap_or(c1));
        if n0 == c0 && n1 == c1 {
            break;
        }
        c0 = n0;
        c1 = n1;
    }
    assign
}

/// Symmetry confidence of eq. 3.13, normalised by the eye-pixel count so a perfect mirror pair
/// scores 1 (the thesis normalises by |U| yet says "ideally 1").
fn symmetry(
    labels: &[u32],
    w: u32,
    h: u32,
    members: &[u32],
    cl: (f32, f32),
    cr: (f32, f32),
) -> f32 {
    let (mx, my) = ((cl.0 + cr.0) * 0.5, (cl.1 + cr.1) * 0.5);
    let (dx, dy) = (cr.0 - cl.0, cr.1 - cl.1);
    let len2 = dx * dx + dy * dy;
    if len2 < 1.0 {
        return 0.0;
    }
    let is_eye = |x: i32, y: i32| -> bool {
        x >= 0
            && y >= 0
            && x < w as i32
            && y < h as i32
            && members.contains(&labels[(y as u32 * w + x as u32) as usize])
    };
    let (mut n, mut hit) = (0u32, 0u32);
    for y in 0..h as i32 {
        for x in 0..w as i32 {
            if !is_eye(x, y) {
                continue;
            }
            n += 1;
            // Reflect across the perpendicular bisector of the centres (the "eye vertical").
            let t = ((x as f32 - mx) * dx + (y as f32 - my) * dy) / len2;
            let (rx, ry) = (x as f32 - 2.0 * t * dx, y as f32 - 2.0 * t * dy);
            if is_eye(rx.round() as i32, ry.round() as i32) {
                hit += 1;
            }
        }
    }
    if n == 0 {
        0.0
    } else {
        hit as f32 / n as f32
    }
}

struct Grown {
    skin: Mask,
    seed: (i32, i32),
    threshold: f32,
}

/// Global region growing with the dynamic seed / threshold iteration: grow from the head centre;
/// a region outside [T_l, T_h] means the seed sat on a feature (try a neighbouring seed) or the
/// threshold is off (try the next one).
fn global_grow(k: &dyn Kernels, c: &ColorPlanes, cfg: &LocateConfig) -> Option<Grown> {
    let (w, h) = (c.y.width, c.y.height);
    let area = (w * h) as f32;
    let (t_low, t_high) = (cfg.t_low * area, area);
    let step = (w.min(h) as i32 / 12).max(1);
    let (cx, cy) = (w as i32 / 2, (h as i32 * 11) / 20);
    let mut seeds = vec![(cx, cy)];
    for r in 1..=2 {
        for (dx, dy) in [
            (0, -1),
            (-1, 0),
            (1, 0),
            (0, 1),
            (-1, -1),
            (1, -1),
            (-1, 1),
            (1, 1),
        ] {
            seeds.push((cx + dx * r * step, cy + dy * r * step));
        }
    }
    let mut best: Option<(u32, Grown)> = None;
    for &(sx, sy) in seeds
        .iter()
        .filter(|(x, y)| *x >= 0 && *y >= 0 && *x < w as i32 && *y < h as i32)
    {
        let seed = [
            mean3(&c.y, sx, sy),
            mean3(&c.u, sx, sy),
            mean3(&c.v, sx, sy),
        ];
        for &t in &cfg.grow_thresholds {
            let m = k.grow_mask(
                c,
                &GrowParams {
                    seed,
                    weights: cfg.weights,
                    threshold: t,
                },
                None,
            );
            let comps = k.label_components(&m, false);
            let label = comps.labels[(sy as u32 * w + sx as u32) as usize];
            let Some(b) = comps.blobs.iter().find(|b| b.label == label) else {
                continue;
            };
            let size = b.area as f32;
            let fits = size >= t_low && size <= t_high;
            if fits || best.as_ref().is_none_or(|(a, _)| b.area > *a) {
                let g = Grown {
                    skin: comps.mask_of(label),
                    seed: (sx, sy),
                    threshold: t,
                };
                if fits {
                    return Some(g);
                }
                best = Some((b.area, g));
            }
        }
    }
    // No region met T_l: take the largest if it is at least a fifth of the head.
    best.filter(|(a, _)| *a as f32 >= 0.2 * area)
        .map(|(_, g)| g)
}

/// Window shrinking (eqs. 3.14–3.18): each side moves in until its boundary line crosses a
/// feature pixel — with the integral projections of the feature image, the first and last
/// non-zero row and column.
fn shrink_window(k: &dyn Kernels, feat: &Plane, win: Rect) -> Option<Rect> {
    let win = win.clamp_to(feat.width, feat.height);
    if win.is_empty() {
        return None;
    }
    let (rows, cols) = k.integral_projections(feat, win);
    let t = rows.iter().position(|&v| v > 0.0)?;
    let b = rows.iter().rposition(|&v| v > 0.0)?;
    let l = cols.iter().position(|&v| v > 0.0)?;
    let r = cols.iter().rposition(|&v| v > 0.0)?;
    Some(Rect::new(
        win.left + l as i32,
        win.top + t as i32,
        win.left + r as i32,
        win.top + b as i32,
    ))
}

fn centred(cx: f32, cy: f32, w: f32, h: f32) -> Rect {
    Rect::new(
        (cx - w / 2.0) as i32,
        (cy - h / 2.0) as i32,
        (cx + w / 2.0) as i32,
        (cy + h / 2.0) as i32,
    )
}

fn pad(r: Rect, px: f32, py: f32) -> Rect {
    Rect::new(
        (r.left as f32 - px) as i32,
        (r.top as f32 - py) as i32,
        (r.right as f32 + px) as i32,
        (r.bottom as f32 + py) as i32,
    )
}

/// Grow `r` about its centre to at least `min_w × min_h`.
fn at_least(r: Rect, min_w: f32, min_h: f32) -> Rect {
    let (cx, cy) = (
        (r.left + r.right) as f32 * 0.5,
        (r.top + r.bottom) as f32 * 0.5,
    );
    let (w, h) = (
        (r.width() as f32).max(min_w),
        (r.height() as f32).max(min_h),
    );
    centred(cx, cy, w, h)
}

fn union(a: Rect, b: Rect) -> Rect {
    Rect::new(
        a.left.min(b.left),
        a.top.min(b.top),
        a.right.max(b.right),
        a.bottom.max(b.bottom),
    )
}

/// Organ windows from face proportions inside a head box made by `head_from_detection`: the
/// 3rd–97th percentiles of where the reference landmarks of the shared clips fall in it
/// (698 frames, 10 people), widened by 5 % of the box on every side: fitted leaving each clip
/// out, that prior alone holds each organ's points in ≥ 98 % of the left-out clip's upright
/// frames, so it is a generic face layout rather than these people's.
pub fn geometry_windows(head: &Rect, angle: f32) -> OrganWindows {
    let (l, t, w, h) = (
        head.left as f32,
        head.top as f32,
        head.width() as f32,
        head.height() as f32,
    );
    let r = |x0: f32, y0: f32, x1: f32, y1: f32| {
        Rect::new(
            (l + x0 * w) as i32,
            (t + y0 * h) as i32,
            (l + x1 * w) as i32,
            (t + y1 * h) as i32,
        )
    };
    // A tilted face: each window is the bounding box of the upright window turned with it.
    let (hx, hy) = (l + 0.5 * w, t + 0.5 * h);
    let r = |x0: f32, y0: f32, x1: f32, y1: f32| {
        let u = r(x0, y0, x1, y1);
        if angle == 0.0 {
            return u;
        }
        let corners = [
            (u.left, u.top),
            (u.right, u.top),
            (u.left, u.bottom),
            (u.right, u.bottom),
        ]
        .map(|(x, y)| super::head::rotate_point(x as f32, y as f32, angle, hx, hy));
        let xs = corners.map(|c| c.0);
        let ys = corners.map(|c| c.1);
        Rect::new(
            xs.iter().cloned().fold(f32::INFINITY, f32::min) as i32,
            ys.iter().cloned().fold(f32::INFINITY, f32::min) as i32,
            xs.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as i32,
            ys.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as i32,
        )
    };
    OrganWindows {
        eye_l: r(0.10, 0.14, 0.52, 0.55),
        eye_r: r(0.47, 0.13, 0.90, 0.55),
        nose: r(0.32, 0.45, 0.69, 0.71),
        mouth: r(0.26, 0.52, 0.79, 0.91),
    }
}

pub struct Locator {
    pub cfg: LocateConfig,
    prev: Option<(OrganWindows, Rect)>,
}

impl Locator {
    pub fn new(cfg: LocateConfig) -> Self {
        Self { cfg, prev: None }
    }

    pub fn reset(&mut self) {
        self.prev = None;
    }

    /// Localize the organs of the face in `head` (full-frame coordinates in and out).
    /// `prior_angle`: the head box came from the face detector (found at this in-plane tilt),
    /// so the proportion prior applies.
    pub fn locate(
        &mut self,
        k: &dyn Kernels,
        planes: &ColorPlanes,
        head: Rect,
        prior_angle: Option<f32>,
    ) -> Localization {
        let k = k.for_crops();
        let crop = head.clamp_to(planes.y.width, planes.y.height);
        let c = crop_planes(planes, &crop);
        let (w, h) = (c.y.width, c.y.height);
        let ofs = |r: Rect| {
            Rect::new(
                r.left + crop.left,
                r.top + crop.top,
                r.right + crop.left,
                r.bottom + crop.top,
            )
        };
        let tracked = self.prev.map(|(win, old)| {
            let (dx, dy) = (
                (head.left + head.right - old.left - old.right) / 2,
                (head.top + head.bottom - old.top - old.bottom) / 2,
            );
            win.translate(dx, dy)
        });
        let fallback = |skin: Mask, seed, threshold, blobs, symmetry| {
            let (windows, source) = match tracked {
                Some(t) => (t, "tracked"),
                None => (
                    geometry_windows(&head, prior_angle.unwrap_or(0.0)),
                    "geometry",
                ),
            };
            Localization {
                windows,
                source,
                crop,
                skin,
                seed,
                threshold,
                blobs,
                symmetry,
                local_features: Mask::new(w, h),
                complete: false,
            }
        };
        if w < 12 || h < 12 {
            return fallback(Mask::new(w, h), (0, 0), 0.0, Vec::new(), 0.0);
        }
        let Some(g) = global_grow(k, &c, &self.cfg) else {
            return fallback(Mask::new(w, h), (0, 0), 0.0, Vec::new(), 0.0);
        };
        // Feature blobs: what the skin did not cover, minus small, top, bottom and border blobs.
        let mut feat = Mask::new(w, h);
        for (d, &s) in feat.data.iter_mut().zip(&g.skin.data) {
            *d = (s == 0) as u8;
        }
        let comps = k.label_components(&feat, true);
        let area = (w * h) as f32;
        let min_area = (area * 0.0004).max(3.0) as u32;
        let blobs: Vec<Blob> = comps
            .blobs
            .iter()
            .copied()
            .filter(|b| {
                let bb = b.bbox;
                let touches = bb.left == 0
                    || bb.top == 0
                    || bb.right == w as i32 - 1
                    || bb.bottom == h as i32 - 1;
                let rel_y = b.cy / h as f32;
                b.area >= min_area
                    && (b.area as f32) < 0.08 * area
                    && !touches
                    && rel_y > 0.12
                    && rel_y < 0.95
            })
            .collect();
        let mut tagged: Vec<(Blob, Option<Organ>)> = blobs.iter().map(|b| (*b, None)).collect();
        if blobs.len() < 2 {
            return fallback(g.skin, g.seed, g.threshold, tagged, 0.0);
        }
        // 1. Eye class vs nose-mouth class on the vertical distance, from the top and bottom
        // blobs (or, while tracking, from the previous windows).
        let ys: Vec<f32> = blobs.iter().map(|b| b.cy).collect();
        let local = |r: Rect| {
            Rect::new(
                r.left - crop.left,
                r.top - crop.top,
                r.right - crop.left,
                r.bottom - crop.top,
            )
        };
        let centre_y = |r: Rect| (r.top + r.bottom) as f32 * 0.5;
        let (top0, bot0) = match tracked {
            Some(t) => (
                centre_y(local(t.eye_l)).min(centre_y(local(t.eye_r))),
                centre_y(local(t.mouth)),
            ),
            None => (
                ys.iter().cloned().fold(f32::INFINITY, f32::min),
                ys.iter().cloned().fold(f32::NEG_INFINITY, f32::max),
            ),
        };
        let vclass = two_means(&ys, top0, bot0);
        let eye_idx: Vec<usize> = (0..blobs.len()).filter(|&i| vclass[i] == 0).collect();
        let nm_idx: Vec<usize> = (0..blobs.len()).filter(|&i| vclass[i] == 1).collect();
        // 2. Left / right eye on the horizontal distance, then the symmetry check.
        let class_centre = |idx: &[usize]| -> Option<(f32, f32)> {
            let n = idx.len() as f32;
            (n > 0.0).then(|| {
                (
                    idx.iter().map(|&i| blobs[i].cx).sum::<f32>() / n,
                    idx.iter().map(|&i| blobs[i].cy).sum::<f32>() / n,
                )
            })
        };
        let mut eyes: Option<(Vec<usize>, Vec<usize>)> = None;
        let mut sym = 0.0;
        if eye_idx.len() >= 2 {
            let xs: Vec<f32> = eye_idx.iter().map(|&i| blobs[i].cx).collect();
            let (l0, r0) = (
                xs.iter().cloned().fold(f32::INFINITY, f32::min),
                xs.iter().cloned().fold(f32::NEG_INFINITY, f32::max),
            );
            let hc = two_means(&xs, l0, r0);
            let le: Vec<usize> = eye_idx
                .iter()
                .zip(&hc)
                .filter(|(_, &c)| c == 0)
                .map(|(&i, _)| i)
                .collect();
            let re: Vec<usize> = eye_idx
                .iter()
                .zip(&hc)
                .filter(|(_, &c)| c == 1)
                .map(|(&i, _)| i)
                .collect();
            if let (Some(cl), Some(cr)) = (class_centre(&le), class_centre(&re)) {
                let members: Vec<u32> = le.iter().chain(&re).map(|&i| blobs[i].label).collect();
                sym = symmetry(&comps.labels, w, h, &members, cl, cr);
                eyes = Some((le, re));
            }
        }
        // A weak pair: search all blob pairs in the upper face for the most symmetric.
        if sym < self.cfg.min_symmetry {
            let cand: Vec<usize> = (0..blobs.len())
                .filter(|&i| blobs[i].cy < 0.65 * h as f32)
                .collect();
            for (a, &i) in cand.iter().enumerate() {
                for &j in &cand[a + 1..] {
                    let (bi, bj) = (&blobs[i], &blobs[j]);
                    let (dx, dy) = ((bj.cx - bi.cx).abs(), (bj.cy - bi.cy).abs());
                    if dx < 0.18 * w as f32 || dx > 0.75 * w as f32 || dy > 0.35 * dx {
                        continue;
                    }
                    let (l, r) = if bi.cx < bj.cx { (i, j) } else { (j, i) };
                    let s = symmetry(
                        &comps.labels,
                        w,
                        h,
                        &[bi.label, bj.label],
                        (blobs[l].cx, blobs[l].cy),
                        (blobs[r].cx, blobs[r].cy),
                    );
                    if s > sym {
                        sym = s;
                        eyes = Some((vec![l], vec![r]));
                    }
                }
            }
        }
        let Some((le, re)) = eyes.filter(|_| sym >= 0.5 * self.cfg.min_symmetry) else {
            return fallback(g.skin, g.seed, g.threshold, tagged, sym);
        };
        let (Some(cl), Some(cr)) = (class_centre(&le), class_centre(&re)) else {
            return fallback(g.skin, g.seed, g.threshold, tagged, sym);
        };
        let de = ((cr.0 - cl.0).powi(2) + (cr.1 - cl.1).powi(2))
            .sqrt()
            .max(4.0);
        let eye_line = (cl.1 + cr.1) * 0.5;
        let mid_x = (cl.0 + cr.0) * 0.5;
        // 3. Nose vs mouth on the vertical distance; a lone blob goes to the nearer of the two
        // expected heights (nostrils ≈ 0.6·d_e, mouth ≈ 1.05·d_e below the eyes).
        let nm: Vec<usize> = nm_idx
            .iter()
            .copied()
            .filter(|&i| !le.contains(&i) && !re.contains(&i))
            .filter(|&i| {
                let rel = (blobs[i].cy - eye_line) / de;
                (0.3..=1.7).contains(&rel) && (blobs[i].cx - mid_x).abs() < 0.8 * de
            })
            .collect();
        let (mut nose_i, mut mouth_i) = (Vec::new(), Vec::new());
        if nm.len() >= 2 {
            let yv: Vec<f32> = nm.iter().map(|&i| blobs[i].cy).collect();
            let (t0, b0) = match tracked {
                Some(t) => (centre_y(local(t.nose)), centre_y(local(t.mouth))),
                None => (
                    yv.iter().cloned().fold(f32::INFINITY, f32::min),
                    yv.iter().cloned().fold(f32::NEG_INFINITY, f32::max),
                ),
            };
            for (&i, &c) in nm.iter().zip(&two_means(&yv, t0, b0)) {
                if c == 0 {
                    nose_i.push(i)
                } else {
                    mouth_i.push(i)
                }
            }
        }
        // k-means always makes two classes; where they contradict the face's proportions
        // (nostrils ≈ 0.6·d_e, mouth ≈ 1.05·d_e below the eyes) each blob goes to the nearer.
        let rel_of = |idx: &[usize]| class_centre(idx).map(|c| (c.1 - eye_line) / de);
        let plausible = rel_of(&nose_i).is_some_and(|r| (0.3..0.9).contains(&r))
            && rel_of(&mouth_i).is_some_and(|r| (0.75..1.7).contains(&r));
        if !plausible {
            nose_i.clear();
            mouth_i.clear();
            for &i in &nm {
                let rel = (blobs[i].cy - eye_line) / de;
                if (rel - 0.6).abs() < (rel - 1.05).abs() {
                    nose_i.push(i)
                } else {
                    mouth_i.push(i)
                }
            }
        }
        for (idx, organ) in [
            (&le, Organ::EyeL),
            (&re, Organ::EyeR),
            (&nose_i, Organ::Nose),
            (&mouth_i, Organ::Mouth),
        ] {
            for &i in idx.iter() {
                tagged[i].1 = Some(organ);
            }
        }
        let nose_c = class_centre(&nose_i).unwrap_or((mid_x, eye_line + 0.6 * de));
        let mouth_c = class_centre(&mouth_i).unwrap_or((mid_x, eye_line + 1.05 * de));
        let found_all = !nose_i.is_empty() && !mouth_i.is_empty();
        // Local region growing around each class centre, luminance only, smaller threshold.
        let initial = [
            (
                Organ::EyeL,
                centred(cl.0, cl.1 - 0.1 * de, 0.85 * de, 0.8 * de),
            ),
            (
                Organ::EyeR,
                centred(cr.0, cr.1 - 0.1 * de, 0.85 * de, 0.8 * de),
            ),
            (
                Organ::Nose,
                centred(nose_c.0, nose_c.1, 0.75 * de, 0.45 * de),
            ),
            (
                Organ::Mouth,
                centred(mouth_c.0, mouth_c.1, 1.15 * de, 0.6 * de),
            ),
        ];
        let mut local_feat = Mask::new(w, h);
        let mut windows = OrganWindows::default();
        for (organ, win) in initial {
            let win = win.clamp_to(w, h);
            let shrunk = self
                .local_features(k, &c.y, &g.skin, win, &mut local_feat)
                .unwrap_or(win);
            // The shrunk window hugs the dark feature pixels; corners and lids lie on its edge.
            let padded = match organ {
                Organ::EyeL | Organ::EyeR => pad(shrunk, 0.12 * de, 0.1 * de),
                Organ::Nose => pad(shrunk, 0.1 * de, 0.08 * de),
                Organ::Mouth => pad(shrunk, 0.12 * de, 0.12 * de),
            };
            // Never smaller than the organ itself can be at this eye distance.
            let (min_w, min_h) = match organ {
                Organ::EyeL | Organ::EyeR => (0.8 * de, 0.65 * de),
                Organ::Nose => (0.6 * de, 0.4 * de),
                Organ::Mouth => (1.05 * de, 0.5 * de),
            };
            *windows.get_mut(organ) = ofs(at_least(padded, min_w, min_h));
        }
        // Eye windows include the brow: reach at least 0.45·d_e above the eye class centre.
        for (organ, c_) in [(Organ::EyeL, cl), (Organ::EyeR, cr)] {
            let r = windows.get_mut(organ);
            let brow_top = (crop.top as f32 + c_.1 - 0.45 * de) as i32;
            *r = union(*r, Rect::new(r.left, brow_top, r.right, r.bottom));
        }
        // The nose window may not run up into the eye windows: shrink it vertically.
        let eye_bottom = windows.eye_l.bottom.max(windows.eye_r.bottom);
        if windows.nose.top <= eye_bottom {
            let min_h = (0.25 * de) as i32;
            windows.nose.top = (eye_bottom + 1).min(windows.nose.bottom - min_h);
        }
        // A blob window whose centre lies outside its prior window (grown by a quarter) found
        // something else (hair, a shadow, a collar): take the prior; else the union of both.
        let mut source = "blobs";
        if let Some(angle) = prior_angle.filter(|_| self.cfg.use_prior) {
            let prior = geometry_windows(&head, angle);
            let mut rejected = 0;
            for o in ORGANS {
                let (b, p) = (windows.get(o), prior.get(o));
                let grown = pad(p, 0.25 * p.width() as f32, 0.25 * p.height() as f32);
                let (cx, cy) = (
                    (b.left + b.right) as f32 * 0.5,
                    (b.top + b.bottom) as f32 * 0.5,
                );
                *windows.get_mut(o) = if grown.contains(cx, cy) {
                    union(b, p)
                } else {
                    rejected += 1;
                    p
                };
            }
            if rejected > 0 {
                source = "blobs+prior";
            }
        }
        let full = Rect::new(0, 0, planes.y.width as i32 - 1, planes.y.height as i32 - 1);
        for o in ORGANS {
            let r = windows.get_mut(o);
            *r = r.clamp_to(full.width() as u32, full.height() as u32);
        }
        self.prev = Some((windows, head));
        Localization {
            windows,
            source,
            crop,
            skin: g.skin,
            seed: g.seed,
            threshold: g.threshold,
            blobs: tagged,
            symmetry: sym,
            local_features: local_feat,
            complete: found_all,
        }
    }

    /// Grow skin inside `win` from a periphery skin pixel on luminance, keep the non-skin
    /// components that reach the window's central part, and shrink the window onto them.
    fn local_features(
        &self,
        k: &dyn Kernels,
        y: &Plane,
        skin: &Mask,
        win: Rect,
        acc: &mut Mask,
    ) -> Option<Rect> {
        if win.width() < 3 || win.height() < 3 {
            return None;
        }
        let sub = crop_plane(y, &win);
        let (w, h) = (sub.width, sub.height);
        // The seed: the median-luma periphery pixel that the global growing called skin.
        let mut periphery: Vec<(f32, i32, i32)> = Vec::new();
        for yy in 0..h as i32 {
            for xx in 0..w as i32 {
                if xx != 0 && yy != 0 && xx != w as i32 - 1 && yy != h as i32 - 1 {
                    continue;
                }
                let (gx, gy) = (xx + win.left, yy + win.top);
                if skin.get(gx as u32, gy as u32) {
                    periphery.push((sub.get(xx as u32, yy as u32), xx, yy));
                }
            }
        }
        if periphery.is_empty() {
            return None;
        }
        let mid = periphery.len() / 2;
        periphery.select_nth_unstable_by(mid, |a, b| a.0.total_cmp(&b.0));
        let (sy, sx, syy) = periphery[mid];
        let planes = ColorPlanes {
            y: sub.clone(),
            u: Plane::new(w, h),
            v: Plane::new(w, h),
            hue: Plane::new(w, h),
            sat: Plane::new(w, h),
        };
        let m = k.grow_mask(
            &planes,
            &GrowParams {
                seed: [sy, 0.0, 0.0],
                weights: [1.0, 0.0, 0.0],
                threshold: self.cfg.local_threshold,
            },
            None,
        );
        let comps = k.label_components(&m, false);
        let seed_label = comps.labels[(syy as u32 * w + sx as u32) as usize];
        let mut non_skin = Mask::new(w, h);
        for (d, &l) in non_skin.data.iter_mut().zip(&comps.labels) {
            *d = (l != seed_label) as u8;
        }
        let fc = k.label_components(&non_skin, true);
        let core = Rect::new(
            (w as f32 * 0.2) as i32,
            (h as f32 * 0.2) as i32,
            (w as f32 * 0.8) as i32,
            (h as f32 * 0.8) as i32,
        );
        let keep: Vec<u32> = fc
            .blobs
            .iter()
            .filter(|b| {
                b.area >= 2
                    && !(b.bbox.right < core.left
                        || b.bbox.left > core.right
                        || b.bbox.bottom < core.top
                        || b.bbox.top > core.bottom)
            })
            .map(|b| b.label)
            .collect();
        let mut feat = Plane::new(y.width, y.height);
        for yy in 0..h {
            for xx in 0..w {
                if keep.contains(&fc.labels[(yy * w + xx) as usize]) {
                    let (gx, gy) = (xx + win.left as u32, yy + win.top as u32);
                    feat.data[(gy * y.width + gx) as usize] = 1.0;
                    acc.set(gx, gy, true);
                }
            }
        }
        shrink_window(k, &feat, win)
    }
}
