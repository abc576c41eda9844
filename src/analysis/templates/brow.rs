//! Eyebrows (§3.4.2): in a window above the fitted eye (placed by face proportions), the
//! vertical integral projection of the luminance (eq. 3.22) gives the brow's two ends as the
//! two most significant opposite gradients; per column, the horizontal projection of a narrow
//! strip (eq. 3.23) gives the brow's upper and lower edge the same way. The width is checked
//! against the previous frame's.

use super::fields::{derivative, opposite_gradients, smooth, FaceFields, LUMA};
use super::geom::Frame;

#[derive(Clone, Debug, PartialEq)]
pub struct BrowFit {
    /// The local frame of the search (origin at the eye centre, along the eye line).
    pub frame: Frame,
    /// Local u of the brow's ends.
    pub u0: f32,
    pub u1: f32,
    /// Per column from u0 to u1 (1 px apart): local v of the upper and lower edge.
    pub top: Vec<f32>,
    pub bottom: Vec<f32>,
    /// Spacing of the columns in u.
    pub step: f32,
    /// True when the width came from this frame (false: the previous frame's ends were kept).
    pub width_ok: bool,
}

impl BrowFit {
    pub fn affine(&self, s: f32, dx: f32, dy: f32) -> Self {
        Self {
            frame: self.frame.affine(s, dx, dy),
            u0: self.u0 * s,
            u1: self.u1 * s,
            top: self.top.iter().map(|v| v * s).collect(),
            bottom: self.bottom.iter().map(|v| v * s).collect(),
            step: self.step * s,
            width_ok: self.width_ok,
        }
    }
    /// Point at fraction t in [0, 1] from u0 to u1, a fraction `depth` from the upper (0) to
    /// the lower (1) edge, crop coordinates.
    pub fn point(&self, t: f32, depth: f32) -> (f32, f32) {
        let n = self.top.len();
        if n == 0 {
            return self.frame.to_image(self.u0, 0.0);
        }
        let i = ((t.clamp(0.0, 1.0) * (n - 1) as f32).round() as usize).min(n - 1);
        // Median of a few columns: single columns are noisy.
        let lo = i.saturating_sub(1);
        let hi = (i + 1).min(n - 1);
        let mut tops: Vec<f32> = self.top[lo..=hi].to_vec();
        let mut bots: Vec<f32> = self.bottom[lo..=hi].to_vec();
        tops.sort_by(f32::total_cmp);
        bots.sort_by(f32::total_cmp);
        let (t0, b0) = (tops[tops.len() / 2], bots[bots.len() / 2]);
        let u = self.u0 + i as f32 * self.step;
        self.frame.to_image(u, t0 + depth * (b0 - t0))
    }
}

/// `eye` = (centre x, y, upper lid height) of the fitted eye in crop coordinates, `angle` the
/// eye line, `ipd` the distance between the irises, `outward` -1 for the image-left eye and +1
/// for the right. `prev` = previous frame's (u0, u1) for the width check.
pub fn fit_brow(
    f: &FaceFields,
    eye: (f32, f32, f32),
    angle: f32,
    ipd: f32,
    outward: f32,
    prev: Option<(f32, f32)>,
) -> Option<BrowFit> {
    let frame = Frame::new(eye.0, eye.1, angle);
    // Anthropometric window: reference brows sit 0.3–0.5 IPD above the iris centres and span
    // about 0.6 IPD, centred a little outward of the eye.
    let shift = 0.06 * ipd * outward;
    let (u_lo, u_hi) = (shift - 0.5 * ipd, shift + 0.5 * ipd);
    let (v_lo, v_hi) = (-0.65 * ipd, -(eye.2.max(0.1 * ipd)) - 0.03 * ipd);
    if v_hi - v_lo < 4.0 || u_hi - u_lo < 6.0 {
        return None;
    }
    let g = f.grid(LUMA, &frame, (u_lo, u_hi), (v_lo, v_hi));
    let (nu, nv) = (g[0].len(), g.len());
    let cols: Vec<f32> = (0..nu).map(|i| (0..nv).map(|j| g[j][i]).sum()).collect();
    let d = derivative(&smooth(&smooth(&cols)));
    let min_w = (0.3 * ipd).round() as usize;
    let (mut a, mut b) = opposite_gradients(&d, min_w.max(3))?;
    let mut width_ok = true;
    if let Some((p0, p1)) = prev {
        let (w_prev, w_now) = (p1 - p0, (b - a) as f32);
        if (w_now - w_prev).abs() > 0.25 * w_prev {
            // Width verification (§3.4.2): an implausible jump keeps the previous ends.
            a = ((p0 - u_lo).round().max(0.0) as usize).min(nu - 1);
            b = ((p1 - u_lo).round().max(0.0) as usize).min(nu - 1);
            width_ok = false;
            if b <= a {
                return None;
            }
        }
    }
    let min_h = ((0.04 * ipd).round() as usize).max(1);
    // The brow band over its whole width first (eq. 3.23 over [a, b]); each column's edges
    // are then searched near it, so a column at the thin end cannot jump to the lid or hair.
    let rows: Vec<f32> = (0..nv).map(|j| g[j][a..=b].iter().sum()).collect();
    let (bt, bb) = opposite_gradients(&derivative(&smooth(&rows)), min_h)?;
    let slack = ((0.08 * ipd).round() as usize).max(2);
    let (j0, j1) = (bt.saturating_sub(slack), (bb + slack).min(nv - 1));
    let mut top = Vec::with_capacity(b - a + 1);
    let mut bottom = Vec::with_capacity(b - a + 1);
    for i in a..=b {
        let strip: Vec<f32> = (j0..=j1)
            .map(|j| {
                let (l, r) = (i.saturating_sub(1), (i + 1).min(nu - 1));
                (l..=r).map(|ii| g[j][ii]).sum()
            })
            .collect();
        let dd = derivative(&smooth(&strip));
        let (t, bo) = opposite_gradients(&dd, min_h).map_or((bt, bb), |(t, bo)| (t + j0, bo + j0));
        top.push(v_lo + t as f32);
        bottom.push(v_lo + bo as f32);
    }
    Some(BrowFit {
        frame,
        u0: u_lo + a as f32,
        u1: u_lo + b as f32,
        top,
        bottom,
        step: 1.0,
        width_ok,
    })
}
