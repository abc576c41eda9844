//! Eyes (§3.4.1): the iris by a gradient-based Hough transform for circles, then the lid
//! template (two parabolas, Fig. 3.11) initialised by eq. 3.19, moved by the saturation
//! epoch (eq. 3.20, location only) and fitted by the edge epoch (eq. 3.21: location,
//! orientation, height and width). Tracking narrows the Hough space to the previous iris and
//! starts the lids from the previous fit.

use super::fields::{FaceFields, EDGE, INV_SAT, LUMA};
use super::geom::{parabola, push_curve, push_region, Frame};
use super::search::{pattern_search, Range};
use crate::gpu::{HoughRadii, Kernels, ProbeBatch, Rect, SlotSum};

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Iris {
    /// Centre and radius, crop coordinates.
    pub x: f32,
    pub y: f32,
    pub r: f32,
    /// Smoothed votes over the circumference 2 pi r.
    pub votes: f32,
    /// Mean luminance of the ring around the circle minus that inside, over 255.
    pub contrast: f32,
}

impl Iris {
    pub fn affine(&self, s: f32, dx: f32, dy: f32) -> Self {
        Self {
            x: self.x * s + dx,
            y: self.y * s + dy,
            r: self.r * s,
            ..*self
        }
    }
    pub fn score(&self) -> f32 {
        self.votes * (self.contrast.max(0.0) + 0.02)
    }
}

/// The lid template: centre, orientation, half-width w (centre to corner), upper height h1,
/// lower height h2, crop coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lids {
    pub cx: f32,
    pub cy: f32,
    pub angle: f32,
    pub w: f32,
    pub h1: f32,
    pub h2: f32,
}

impl Lids {
    pub fn affine(&self, s: f32, dx: f32, dy: f32) -> Self {
        Self {
            cx: self.cx * s + dx,
            cy: self.cy * s + dy,
            angle: self.angle,
            w: self.w * s,
            h1: self.h1 * s,
            h2: self.h2 * s,
        }
    }
    pub fn frame(&self) -> Frame {
        Frame::new(self.cx, self.cy, self.angle)
    }
    /// Point on the upper (`upper`) or lower lid at local u.
    pub fn lid_point(&self, upper: bool, u: f32) -> (f32, f32) {
        let v = if upper {
            parabola(self.h1, self.w, u)
        } else {
            -parabola(self.h2, self.w, u)
        };
        self.frame().to_image(u, v)
    }
    fn params(&self) -> [f32; 6] {
        [self.cx, self.cy, self.angle, self.w, self.h1, self.h2]
    }
    fn from_params(p: &[f32]) -> Self {
        Self {
            cx: p[0],
            cy: p[1],
            angle: p[2],
            w: p[3],
            h1: p[4],
            h2: p[5],
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EyeFit {
    pub iris: Iris,
    pub lids: Lids,
    /// Mean edge magnitude on the lids after the edge epoch (-E_edge).
    pub edge: f32,
    /// Mean inverted saturation inside the lids after the saturation epoch (-E_sat).
    pub sclera: f32,
}

/// Iris radius search range as fractions of the head-box width (the reference irises of the
/// shared clips lie at 0.027–0.030 of our head boxes).
pub const IRIS_R_RANGE: (f32, f32) = (0.021, 0.037);

/// Hough candidates in `window` (crop coordinates): the strongest circle per position after a
/// 3x3 box sum of the votes, non-maximum suppressed within one maximum radius, best first.
pub fn iris_candidates(
    k: &dyn Kernels,
    f: &FaceFields,
    window: Rect,
    (r_lo, r_hi): (f32, f32),
    keep: usize,
) -> Vec<Iris> {
    let window = window.clamp_to(f.width(), f.height());
    if window.is_empty() || window.width() < 5 || window.height() < 5 {
        return Vec::new();
    }
    let r_lo = r_lo.max(1.0);
    let r_hi = r_hi.max(r_lo + 0.5);
    let count = (((r_hi - r_lo) / 0.5).ceil() as u32 + 1).clamp(2, 16);
    let radii = HoughRadii {
        r_min: r_lo,
        r_step: (r_hi - r_lo) / (count - 1) as f32,
        count,
    };
    // Only the stronger edges vote: the 75th percentile of the window's Sobel magnitudes.
    let mut mags = Vec::with_capacity((window.width() * window.height()) as usize);
    for y in window.top..=window.bottom {
        for x in window.left..=window.right {
            let (gx, gy) = crate::gpu::cpu::hough::sobel_at(&f.luma, x, y);
            mags.push((gx * gx + gy * gy).sqrt());
        }
    }
    let n75 = mags.len() * 3 / 4;
    let thr = mags.select_nth_unstable_by(n75, f32::total_cmp).1.max(16.0);
    let acc = k.hough_circles(&f.luma, window, radii, thr);
    let (ww, wh) = (window.width() as usize, window.height() as usize);
    if acc.len() != ww * wh * count as usize {
        return Vec::new();
    }
    // Best radius per cell by the box-summed votes per unit circumference (the radius is
    // refined afterwards: see `refine_radius`).
    let mut best = vec![(0f32, 0u32); ww * wh];
    for i in 0..count as usize {
        let r = radii.radius(i as u32);
        let plane = &acc[i * ww * wh..(i + 1) * ww * wh];
        for y in 0..wh {
            for x in 0..ww {
                let mut s = 0u32;
                for yy in y.saturating_sub(1)..=(y + 1).min(wh - 1) {
                    for xx in x.saturating_sub(1)..=(x + 1).min(ww - 1) {
                        s += plane[yy * ww + xx];
                    }
                }
                let v = s as f32 / (2.0 * std::f32::consts::PI * r);
                if v > best[y * ww + x].0 {
                    best[y * ww + x] = (v, i as u32);
                }
            }
        }
    }
    let mut order: Vec<usize> = (0..ww * wh).filter(|&i| best[i].0 > 0.0).collect();
    order.sort_by(|&a, &b| best[b].0.total_cmp(&best[a].0));
    let mut out: Vec<Iris> = Vec::new();
    for i in order {
        if out.len() >= keep * 3 {
            break;
        }
        let (x, y) = (
            (window.left + (i % ww) as i32) as f32,
            (window.top + (i / ww) as i32) as f32,
        );
        if out
            .iter()
            .any(|o| (o.x - x).powi(2) + (o.y - y).powi(2) < r_hi * r_hi)
        {
            continue;
        }
        let r = refine_radius(f, x, y, radii.radius(best[i].1), (r_lo, r_hi));
        out.push(Iris {
            x,
            y,
            r,
            votes: best[i].0,
            contrast: contrast(f, x, y, r),
        });
    }
    out.sort_by(|a, b| b.score().total_cmp(&a.score()));
    out.truncate(keep);
    out
}

/// The Hough's radius is coarse and biased small (the blurred border is a band of strong
/// gradients, and the inner part of it votes for smaller circles as well); refine it to the
/// radius with the strongest mean outward derivative of the luminance, sampled every 0.25 px
/// over the lower two thirds of the circle (the upper lid often covers the top).
fn refine_radius(f: &FaceFields, x: f32, y: f32, r0: f32, (r_lo, r_hi): (f32, f32)) -> f32 {
    let mut best = (f32::NEG_INFINITY, r0);
    let mut r = (0.7 * r0).max(r_lo);
    while r <= (1.4 * r0).min(r_hi) + 1e-3 {
        let mut s = 0.0;
        let n = 32;
        for k in 0..n {
            // Angles from -30° to 210° (y down: the sides and the bottom).
            let a = (-30.0 + 240.0 * k as f32 / (n - 1) as f32).to_radians();
            let (c, si) = (a.cos(), a.sin());
            let out = f.at(LUMA, x + (r + 0.5) * c, y + (r + 0.5) * si);
            let inn = f.at(LUMA, x + (r - 0.5) * c, y + (r - 0.5) * si);
            s += out - inn;
        }
        if s > best.0 {
            best = (s, r);
        }
        r += 0.25;
    }
    best.1
}

/// Ring (r..2r) minus disc (0..0.8r) mean luminance, over 255: an iris is darker than the
/// sclera and skin around it.
fn contrast(f: &FaceFields, x: f32, y: f32, r: f32) -> f32 {
    let (mut inside, mut ni, mut ring, mut nr) = (0f32, 0f32, 0f32, 0f32);
    let rr = (2.0 * r).ceil() as i32;
    for dy in -rr..=rr {
        for dx in -rr..=rr {
            let d = ((dx * dx + dy * dy) as f32).sqrt();
            let v = f.at(LUMA, x + dx as f32, y + dy as f32);
            if d <= 0.8 * r {
                inside += v;
                ni += 1.0;
            } else if d >= r && d <= 2.0 * r {
                ring += v;
                nr += 1.0;
            }
        }
    }
    if ni == 0.0 || nr == 0.0 {
        return 0.0;
    }
    ring / nr - inside / ni
}

/// What a plausible iris pair looks like inside a head box from `head_from_detection`: the
/// reference irises of the shared clips lie 0.31 box widths apart, centred across the box.
#[derive(Clone, Copy, Debug)]
pub struct PairPrior {
    pub angle: f32,
    pub max_tilt: f32,
    /// Expected iris distance and the face's centre column, crop coordinates.
    pub distance: f32,
    pub centre_x: f32,
    pub head_width: f32,
}

/// The most plausible pair from the left- and right-eye candidates: strong, dark circles
/// (scores relative to the best candidate), of similar radius, on a line near the prior
/// roll, at the face's proportions.
pub fn pick_pair(left: &[Iris], right: &[Iris], prior: &PairPrior) -> Option<(Iris, Iris, f32)> {
    let all = || left.iter().chain(right);
    let vmax = all().map(|i| i.votes).fold(1e-6f32, f32::max);
    let cmax = all().map(|i| i.contrast).fold(1e-6f32, f32::max);
    let own = |i: &Iris| i.votes / vmax + i.contrast.max(0.0) / cmax;
    let mut best: Option<(f32, Iris, Iris)> = None;
    for a in left {
        for b in right {
            let d = ((b.x - a.x).powi(2) + (b.y - a.y).powi(2)).sqrt();
            let tilt = ((b.y - a.y).atan2(b.x - a.x) - prior.angle).abs();
            if b.x <= a.x
                || tilt > prior.max_tilt
                || d < 0.5 * prior.distance
                || d > 1.6 * prior.distance
            {
                continue;
            }
            let s = own(a) + own(b)
                - 2.0 * tilt
                - 3.0 * (d / prior.distance - 1.0).abs()
                - 4.0 * (0.5 * (a.x + b.x) - prior.centre_x).abs() / prior.head_width
                - (a.r / b.r).ln().abs();
            if best.as_ref().is_none_or(|x| s > x.0) {
                best = Some((s, *a, *b));
            }
        }
    }
    best.map(|(s, a, b)| (a, b, s))
}

fn lid_region(l: &Lids, iris: &Iris, b: &mut ProbeBatch, bounds: (u32, u32)) {
    let frame = l.frame();
    let (ix, iy, ir2) = (iris.x, iris.y, iris.r * iris.r);
    push_region(
        b,
        &frame,
        (-l.w, l.w),
        (-l.h1, l.h2),
        |u, v| {
            let up = parabola(l.h1, l.w, u);
            let lo = -parabola(l.h2, l.w, u);
            if v < up || v > lo {
                return false;
            }
            let (x, y) = frame.to_image(u, v);
            (x - ix).powi(2) + (y - iy).powi(2) > ir2
        },
        INV_SAT,
        0,
        bounds,
    );
}

/// Lid boundary probes closer than this many radii to the iris centre are not measured: the
/// blurred iris border reaches ~1.3 r.
pub const IRIS_EXCLUSION: f32 = 1.4;

/// B_w of eq. 3.21, without the stretches that cross the iris: there the iris's own strong
/// border would pull the corners inwards (measured: both corners ~0.05 eye-distances too far
/// in with it). Those probes go to slot 1, which the energy ignores.
fn lid_boundary(l: &Lids, iris: &Iris, b: &mut ProbeBatch) {
    let frame = l.frame();
    let start = b.probes.len();
    push_curve(b, &frame, -l.w, l.w, |u| parabola(l.h1, l.w, u), EDGE, 0);
    push_curve(b, &frame, -l.w, l.w, |u| -parabola(l.h2, l.w, u), EDGE, 0);
    let r2 = (IRIS_EXCLUSION * iris.r).powi(2);
    for p in &mut b.probes[start..] {
        if (p.x - iris.x).powi(2) + (p.y - iris.y).powi(2) < r2 {
            p.slot = 1;
        }
    }
}

/// -mean edge over the lid boundary outside the iris; a template may not hide more than
/// 40 % of its boundary inside the iris (where nothing is measured).
fn lid_edge_energy(s: &[SlotSum]) -> f32 {
    if s[0].n < 0.6 * (s[0].n + s[1].n) {
        f32::INFINITY
    } else {
        mean_or_inf(&s[0], 4.0)
    }
}

fn mean_or_inf(s: &SlotSum, min_n: f32) -> f32 {
    if s.n < min_n {
        f32::INFINITY
    } else {
        -s.mean()
    }
}

/// Eq. 3.19 from the iris, the two epochs, and the result. `start` replaces the eq. 3.19
/// initialisation when tracking (the previous frame's lids, moved with the iris).
pub fn fit_lids(
    k: &dyn Kernels,
    f: &FaceFields,
    iris: &Iris,
    angle: f32,
    start: Option<Lids>,
) -> EyeFit {
    let r = iris.r;
    let init = start.unwrap_or(Lids {
        cx: iris.x,
        cy: iris.y,
        angle,
        w: 2.2 * r,
        h1: 1.5 * r,
        h2: 0.5 * r,
    });
    let bounds = f.bounds();
    // Saturation epoch: location only (no shrinking, §3.4.1).
    let sat = pattern_search(
        k,
        &f.stack,
        1,
        &init.params(),
        &[
            Range::new(iris.x - 1.5 * r, iris.x + 1.5 * r, 0.5 * r),
            Range::new(iris.y - 1.5 * r, iris.y + 1.5 * r, 0.5 * r),
            Range::fixed(init.angle),
            Range::fixed(init.w),
            Range::fixed(init.h1),
            Range::fixed(init.h2),
        ],
        8,
        &|p, b| lid_region(&Lids::from_params(p), iris, b, bounds),
        &|_, s| mean_or_inf(&s[0], 3.0),
    );
    let moved = Lids::from_params(&sat.params);
    // Edge epoch: everything moves, within anatomical bounds relative to the iris.
    let edge = pattern_search(
        k,
        &f.stack,
        2,
        &moved.params(),
        &[
            // "The location of the template and the size of the template are determined
            // separately" (§3.4.1): the edge epoch may only nudge the saturation epoch's
            // location; free, it slides the template into an eye corner, where both lids'
            // edges are strong (drawn eye: w 9 px for 17).
            Range::new(moved.cx - 0.3 * r, moved.cx + 0.3 * r, 0.15 * r),
            Range::new(moved.cy - 0.3 * r, moved.cy + 0.3 * r, 0.15 * r),
            Range::new(angle - 0.12, angle + 0.12, 0.04),
            Range::new(1.6 * r, 3.8 * r, 0.3 * r),
            Range::new(0.6 * r, 2.2 * r, 0.25 * r),
            Range::new(0.3 * r, 1.6 * r, 0.2 * r),
        ],
        10,
        &|p, b| lid_boundary(&Lids::from_params(p), iris, b),
        &|_, s| lid_edge_energy(s),
    );
    EyeFit {
        iris: *iris,
        lids: Lids::from_params(&edge.params),
        edge: -edge.energy,
        sclera: -sat.energy,
    }
}
