//! Mouth (§3.4.3): corners from integral projections of the lip hue (Figs. 3.19–3.21), the
//! open / closed decision from the valley of the hue projection across the lips (Fig. 3.22),
//! then the open (four parabolas, eqs. 3.24–3.27) or closed (three, eqs. 3.28–3.30) template:
//! the region energy (3.31–3.34 / 3.36–3.39) on hue, then the edge energy (3.35 / 3.40), and the
//! confidence criteria (3.41–3.44); a rejected fit falls back to the previous frame's.

use super::fields::{derivative, opposite_gradients, smooth, FaceFields, EDGE, HUE, LUMA};
use super::geom::{parabola, push_curve, push_region, Frame};
use super::search::{pattern_search, Range};
use crate::gpu::{Kernels, ProbeBatch, SlotSum};

/// Closed-mouth criterion 2 (eq. 3.44): the thesis's T = 0.5 on a hue scale we read as the six
/// HSV sectors (0..6, red at 0, so at most 3 from red); our lip hue is 0..1 for 0..3 sectors.
pub const CLOSED_HUE_T: f32 = 0.5 / 3.0;

/// Anatomical bounds of the outer lip heights, in mouth half-widths: the upper lip's top
/// (h1) and the lower lip's bottom (-h4), both (min, max). The reference mouths of the shared
/// clips have them at 0.33 ± 0.17 and 0.51 ± 0.23.
pub const LIP_TOP: (f32, f32) = (0.06, 0.75);
pub const LIP_BOTTOM: (f32, f32) = (-1.0, -0.12);

/// Weight of the hue against the luminance when finding the mouth line.
pub const ROW_HUE_WEIGHT: f32 = 0.5;

#[derive(Clone, Debug, PartialEq)]
pub struct MouthFit {
    /// Origin at the corners' midpoint, u along the mouth; crop coordinates.
    pub frame: Frame,
    /// Half the corner distance (the parabolas pass through (±l, 0)).
    pub l: f32,
    pub open: bool,
    /// Signed heights above the corner line: open h1 > h2 >= h3 > h4 (outer top, inner top,
    /// inner bottom, outer bottom); closed h1 > h2 > h3 (top, lip line, bottom), h[3] = h[2].
    pub h: [f32; 4],
    /// Whether this frame's fit passed eqs. 3.41–3.44 (false: the previous fit was used, or
    /// there was none).
    pub accepted: bool,
    /// Region energy E_1 and edge energy E_2 of the result.
    pub e_region: f32,
    pub e_edge: f32,
}

impl MouthFit {
    pub fn affine(&self, s: f32, dx: f32, dy: f32) -> Self {
        Self {
            frame: self.frame.affine(s, dx, dy),
            l: self.l * s,
            h: self.h.map(|h| h * s),
            ..self.clone()
        }
    }
    pub fn curve_point(&self, curve: usize, u: f32) -> (f32, f32) {
        self.frame
            .to_image(u, parabola(self.h[curve.min(3)], self.l, u))
    }
    /// The outer lower curve (h4 open, h3 closed).
    pub fn lower(&self) -> usize {
        if self.open {
            3
        } else {
            2
        }
    }
    /// The inner lower curve (h3 open, the lip line closed).
    pub fn inner_lower(&self) -> usize {
        if self.open {
            2
        } else {
            1
        }
    }
}

fn flat(g: &[Vec<f32>]) -> bool {
    let n = g.iter().map(Vec::len).sum::<usize>().max(1) as f32;
    let m = g.iter().flatten().sum::<f32>() / n;
    let var = g.iter().flatten().map(|v| (v - m).powi(2)).sum::<f32>() / n;
    var.sqrt() < 0.01
}

/// Region slots from `base`: open A_u, A_o, A_l; closed A_u, A_l.
#[allow(clippy::too_many_arguments)]
fn regions(
    base: u32,
    frame: &Frame,
    l: f32,
    h: &[f32],
    open: bool,
    layer: u32,
    b: &mut ProbeBatch,
    bounds: (u32, u32),
) {
    let bands: Vec<(usize, usize)> = if open {
        vec![(0, 1), (1, 2), (2, 3)]
    } else {
        vec![(0, 1), (1, 2)]
    };
    let (top, bot) = (h[0].max(0.0), h[if open { 3 } else { 2 }].min(0.0));
    for (slot, (a, c)) in bands.into_iter().enumerate() {
        let (ha, hc) = (h[a], h[c]);
        push_region(
            b,
            frame,
            (-l, l),
            (-top, -bot),
            |u, v| v >= parabola(ha, l, u) && v < parabola(hc, l, u),
            layer,
            base + slot as u32,
            bounds,
        );
    }
}

fn region_energy(open: bool, s: &[SlotSum]) -> f32 {
    if s.iter().any(|x| x.n < 2.0) {
        return f32::INFINITY;
    }
    if open {
        let (u, o, l) = (&s[0], &s[1], &s[2]);
        let e_hue = u.mean() + l.mean();
        let e_mean = -(u.mean() - o.mean()).abs() - (l.mean() - o.mean()).abs()
            + u.std()
            + o.std()
            + l.std();
        let e_var =
            (u.std() - o.std()).abs() + (o.std() - l.std()).abs() + (l.std() - u.std()).abs();
        e_hue + e_mean + e_var
    } else {
        let (u, l) = (&s[0], &s[1]);
        let e_hue = u.mean() + l.mean();
        let e_mean = (u.mean() - l.mean()).abs() + u.std() + l.std();
        let e_var = (l.std() - u.std()).abs();
        e_hue + e_mean + e_var
    }
}

/// The curves in order, each lip at least `MIN_LIP` thick (the closed-mouth edge energy
/// otherwise collapses both lip curves onto the two sides of the dark line between the lips).
fn ordered(h: &[f32], open: bool, l: f32) -> bool {
    let lip = MIN_LIP * l;
    if open {
        h[0] > h[1] + lip && h[1] >= h[2] && h[2] > h[3] + lip && h[0] > 0.0 && h[3] < 0.0
    } else {
        h[0] > h[1] + lip && h[1] > h[2] + lip && h[0] > 0.0 && h[2] < 0.0
    }
}

/// Thinnest lip, in mouth half-widths (reference lips: 0.21 upper, 0.37 lower).
pub const MIN_LIP: f32 = 0.1;

/// Minus the per-column sum of each pixel's distance from the skin colour (the median of the
/// band's outer quarters), in luminance and lip hue: lips, teeth and cavity all stand out.
fn skin_distance_columns(
    f: &FaceFields,
    frame: &Frame,
    us: (f32, f32),
    vs: (f32, f32),
    ipd: f32,
) -> Vec<f32> {
    let gh = f.grid(HUE, frame, us, vs);
    let gl = f.grid(LUMA, frame, us, vs);
    let nu = gh.first().map_or(0, Vec::len);
    let outer = |g: &[Vec<f32>]| {
        let q = ((0.2 * ipd) as usize).max(1).min(nu / 2);
        let mut v: Vec<f32> = g
            .iter()
            .flat_map(|r| r[..q].iter().chain(&r[nu - q..]))
            .cloned()
            .collect();
        v.sort_by(f32::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    let (hs, ls) = (outer(&gh), outer(&gl));
    (0..nu)
        .map(|i| {
            -gh.iter()
                .zip(&gl)
                .map(|(h, l)| 4.0 * ((h[i] - hs).abs() + (l[i] - ls).abs()))
                .sum::<f32>()
        })
        .collect()
}

/// `eyes` = the midpoint between the irises (crop coordinates), `angle` the eye line, `ipd`
/// the iris distance. `prev` is the previous frame's fit, already moved with the face.
pub fn fit_mouth(
    k: &dyn Kernels,
    f: &FaceFields,
    eyes: (f32, f32),
    angle: f32,
    ipd: f32,
    prev: Option<&MouthFit>,
) -> Option<MouthFit> {
    let bounds = f.bounds();
    let eye_frame = Frame::new(eyes.0, eyes.1, angle);
    // Which field separates lips from skin: hue, or luminance on a grey source.
    let probe = f.grid(
        HUE,
        &eye_frame,
        (-0.5 * ipd, 0.5 * ipd),
        (0.7 * ipd, 1.6 * ipd),
    );
    let layer = if flat(&probe) { LUMA } else { HUE };
    // Mouth line: the lowest (reddest) row of the horizontal projection below the eyes.
    let (v_lo, v_hi) = match prev {
        Some(p) => {
            let (_, v) = eye_frame.to_local(p.frame.ox, p.frame.oy);
            // Near the previous mouth, but never outside the face's proportions: unbounded,
            // the window creeps down the chin frame after frame (foreman: 2.2 ipd below).
            let v = v.clamp(0.9 * ipd, 1.45 * ipd);
            (v - 0.2 * ipd, v + 0.2 * ipd)
        }
        None => (0.9 * ipd, 1.45 * ipd),
    };
    // The row search adds the luminance to the lip hue: the gap between the lips is the darkest
    // line of the lower face, while hue alone also dips in the shadow under the nose.
    let g = f.grid(layer, &eye_frame, (-0.35 * ipd, 0.35 * ipd), (v_lo, v_hi));
    let gl = f.grid(LUMA, &eye_frame, (-0.35 * ipd, 0.35 * ipd), (v_lo, v_hi));
    let norm = |p: Vec<f32>| {
        let lo = p.iter().cloned().fold(f32::INFINITY, f32::min);
        let hi = p.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        p.into_iter()
            .map(|v| (v - lo) / (hi - lo).max(1e-6))
            .collect::<Vec<f32>>()
    };
    let rh = norm(g.iter().map(|r| r.iter().sum::<f32>()).collect());
    let rl = norm(gl.iter().map(|r| r.iter().sum::<f32>()).collect());
    let rows = smooth(
        &rh.iter()
            .zip(&rl)
            .map(|(a, b)| ROW_HUE_WEIGHT * a + b)
            .collect::<Vec<_>>(),
    );
    let j = rows
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map(|(j, _)| j)?;
    let vm = v_lo + j as f32;
    // Mouth width: the two most significant opposite gradients of the vertical projection.
    let (u_lo, u_hi) = (-0.75 * ipd, 0.75 * ipd);
    let band = f.grid(
        layer,
        &eye_frame,
        (u_lo, u_hi),
        (vm - 0.15 * ipd, vm + 0.15 * ipd),
    );
    let nu = band[0].len();
    let min_w = (0.5 * ipd).round() as usize;
    let plausible = |ab: &(usize, usize)| (ab.1 - ab.0) as f32 <= 1.35 * ipd;
    let mut cols: Vec<f32> = (0..nu).map(|i| band.iter().map(|r| r[i]).sum()).collect();
    let mut found =
        opposite_gradients(&derivative(&smooth(&smooth(&cols))), min_w).filter(plausible);
    if found.is_none() {
        // The hue projection shows no dark band when the mouth is wide open (teeth and the
        // dark cavity are not "small hue"): project instead how far each pixel is from the
        // skin beside the mouth, in luminance and hue together (not in the thesis).
        cols = skin_distance_columns(
            f,
            &eye_frame,
            (u_lo, u_hi),
            (vm - 0.15 * ipd, vm + 0.15 * ipd),
            ipd,
        );
        found = opposite_gradients(&derivative(&smooth(&smooth(&cols))), min_w).filter(plausible);
    }
    let (mut a, mut b) = found?;
    // The lips thin out towards the corners, so the steepest change of the projection lies
    // inside them (drawn lips: 3 px in at 26-px half-widths): walk out while the projection
    // stays 15 % of the lips' depth below the skin level outside.
    let sm = smooth(&cols);
    let mut outside: Vec<f32> = sm[..a].iter().chain(&sm[b + 1..]).cloned().collect();
    if !outside.is_empty() {
        outside.sort_by(f32::total_cmp);
        let skin = outside[outside.len() / 2];
        let lip = sm[a..=b].iter().cloned().fold(f32::INFINITY, f32::min);
        let thr = skin - 0.15 * (skin - lip);
        while a > 0 && sm[a - 1] < thr {
            a -= 1;
        }
        while b + 1 < nu && sm[b + 1] < thr {
            b += 1;
        }
    }
    // Corners: the horizontal projection of a narrow strip just inside each end.
    let corner = |i: usize, inward: i32| -> (f32, f32) {
        let u = u_lo + i as f32;
        let strip = f.grid(
            layer,
            &eye_frame,
            {
                let (a, b) = (u + inward as f32, u + 3.0 * inward as f32);
                (a.min(b), a.max(b))
            },
            (vm - 0.2 * ipd, vm + 0.2 * ipd),
        );
        let prof = smooth(
            &strip
                .iter()
                .map(|r| r.iter().sum::<f32>())
                .collect::<Vec<_>>(),
        );
        let jj = prof
            .iter()
            .enumerate()
            .min_by(|x, y| x.1.total_cmp(y.1))
            .map_or(prof.len() / 2, |(jj, _)| jj);
        (u, vm - 0.2 * ipd + jj as f32)
    };
    let cl = corner(a, 1);
    let cr = corner(b, -1);
    let (xl, yl) = eye_frame.to_image(cl.0, cl.1);
    let (xr, yr) = eye_frame.to_image(cr.0, cr.1);
    let frame = Frame::new(0.5 * (xl + xr), 0.5 * (yl + yr), angle);
    let l = 0.5 * ((xr - xl).powi(2) + (yr - yl).powi(2)).sqrt();
    if l < 3.0 {
        return None;
    }
    // Open or closed: the hue projection across the lips in a central strip (Fig. 3.22).
    let (pv0, pv1) = (-LIP_TOP.1 * l, -LIP_BOTTOM.0 * l);
    let strip = f.grid(layer, &frame, (-0.15 * l, 0.15 * l), (pv0, pv1));
    let prof = smooth(
        &strip
            .iter()
            .map(|r| r.iter().sum::<f32>())
            .collect::<Vec<_>>(),
    );
    let dp = derivative(&prof);
    // Outer lip edges: the strongest fall above the corner line (skin to lip, going down)
    // and the strongest rise below it.
    let zero = ((-pv0).round() as usize).min(prof.len() - 1);
    let arg = |r: std::ops::Range<usize>, sign: f32| {
        r.clone()
            .max_by(|&a, &b| (sign * dp[a]).total_cmp(&(sign * dp[b])))
            .unwrap_or(r.start)
    };
    let t = arg(0..zero.max(1), -1.0);
    let bo = arg(zero.min(prof.len() - 1)..prof.len(), 1.0)
        .max(t + 2)
        .min(prof.len() - 1);
    let (vt, vb) = (pv0 + t as f32, pv0 + bo as f32);
    let inner = &prof[t..=bo];
    let lip_min = inner.iter().cloned().fold(f32::INFINITY, f32::min);
    let (gi, gmax) = inner
        .iter()
        .enumerate()
        .max_by(|x, y| x.1.total_cmp(y.1))
        .map(|(i, v)| (i, *v))
        .unwrap_or((inner.len() / 2, lip_min));
    let half = 0.5 * (lip_min + gmax);
    let (mut g0, mut g1) = (gi, gi);
    while g0 > 0 && inner[g0 - 1] > half {
        g0 -= 1;
    }
    while g1 + 1 < inner.len() && inner[g1 + 1] > half {
        g1 += 1;
    }
    let edge_drop = prof[t].max(prof[bo]) - lip_min;
    let valley = (g1 - g0 + 1) as f32;
    // Thesis: "beyond two pixels" at ~60-px mouths; scaled with the mouth.
    let open = gi > 0
        && gi + 1 < inner.len()
        && gmax - lip_min > 0.3 * edge_drop.max(1e-3)
        && valley > (2.0f32).max(0.067 * l);
    let h0 = if open {
        [-vt, -(vt + g0 as f32), -(vt + g1 as f32), -vb]
    } else {
        let line = -(vt + gi as f32);
        [-vt, line, -vb, -vb]
    };
    // Tracking (§3.4.3): "the height parameters of the mouth in the previous frame can be
    // used as the initial parameters for the current frame" (same template, scaled to this
    // frame's width).
    let h0 = match prev {
        Some(p) if p.open == open && p.accepted && p.l > 0.0 => p.h.map(|h| h * l / p.l),
        _ => h0,
    };
    let n_curves = if open { 4 } else { 3 };
    let bound = |i: usize| -> (f32, f32) {
        let lower = if open { 3 } else { 2 };
        if i == 0 {
            (LIP_TOP.0 * l, LIP_TOP.1 * l)
        } else if i == lower {
            (LIP_BOTTOM.0 * l, LIP_BOTTOM.1 * l)
        } else {
            (LIP_BOTTOM.0 * l, LIP_TOP.1 * l)
        }
    };
    let h0: Vec<f32> = h0
        .iter()
        .enumerate()
        .map(|(i, &h)| {
            let (lo, hi) = bound(i.min(n_curves - 1));
            h.clamp(lo, hi)
        })
        .collect();
    let mut ranges: Vec<Range> = (0..4)
        .map(|i| {
            if i < n_curves {
                let (lo, hi) = bound(i);
                Range::new(
                    (h0[i] - 0.3 * l).max(lo),
                    (h0[i] + 0.3 * l).min(hi),
                    0.08 * l,
                )
            } else {
                Range::fixed(h0[i])
            }
        })
        .collect();
    let slots_region = if open { 3 } else { 2 };
    let build_r = |p: &[f32], bt: &mut ProbeBatch| {
        if ordered(p, open, l) {
            regions(0, &frame, l, p, open, layer, bt, bounds);
        }
    };
    let e_r = |p: &[f32], s: &[SlotSum]| {
        if ordered(p, open, l) {
            region_energy(open, s)
        } else {
            f32::INFINITY
        }
    };
    let reg = pattern_search(k, &f.stack, slots_region, &h0, &ranges, 8, &build_r, &e_r);
    // Edge epoch: the same heights, tuned on the edge magnitude.
    for (i, r) in ranges.iter_mut().enumerate().take(n_curves) {
        // The closed-mouth region energy (3.36-3.39) has no term against the skin around the
        // lips, so it may shrink a lip to its reddest core; the edge epoch may use the whole
        // anatomical range to find the lip border again.
        let (lo, hi) = bound(i);
        *r = Range::new(lo, hi, 0.08 * l);
    }
    // E_2 (eqs. 3.35 / 3.40) plus E_1: the edge energy alone cannot tell the lip's outer
    // border from the two sides of the dark line between the lips (drawn lips: the curves
    // collapse onto the line), the region term keeps each lip on lip-coloured pixels.
    let build_e = |p: &[f32], bt: &mut ProbeBatch| {
        if ordered(p, open, l) {
            for (c, &h) in p.iter().enumerate().take(n_curves) {
                push_curve(bt, &frame, -l, l, |u| parabola(h, l, u), EDGE, c as u32);
            }
            regions(n_curves as u32, &frame, l, p, open, layer, bt, bounds);
        }
    };
    let e_e = |p: &[f32], s: &[SlotSum]| {
        if !ordered(p, open, l) || s.iter().any(|x| x.n < 2.0) {
            f32::INFINITY
        } else {
            -s[..n_curves].iter().map(SlotSum::mean).sum::<f32>()
                + region_energy(open, &s[n_curves..])
        }
    };
    let edge = pattern_search(
        k,
        &f.stack,
        (n_curves + slots_region as usize) as u32,
        &reg.params,
        &ranges,
        8,
        &build_e,
        &e_e,
    );
    let h = edge.params.clone();
    // Confidence (eqs. 3.41–3.44) on the final heights; means of the hue field, from the
    // region slots the edge epoch scored with them.
    let s = &edge.sums[n_curves..];
    let e_region = e_r(&h, s);
    let accepted = e_region.is_finite()
        && if open {
            (h[0] - h[1]).abs() <= (h[2] - h[3]).abs()
                && s[1].mean() > s[0].mean()
                && s[1].mean() > s[2].mean()
        } else {
            (h[0] - h[1]).abs() <= (h[2] - h[1]).abs()
                && (s[0].mean() - s[1].mean()).abs()
                    <= if layer == HUE { CLOSED_HUE_T } else { 0.5 }
        };
    let fit = MouthFit {
        frame,
        l,
        open,
        h: [h[0], h[1], h[2], h[3]],
        accepted,
        e_region,
        e_edge: edge.energy,
    };
    if !accepted {
        if let Some(p) = prev {
            return Some(MouthFit {
                accepted: false,
                ..p.clone()
            });
        }
    }
    Some(fit)
}
