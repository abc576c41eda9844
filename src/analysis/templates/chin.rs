//! Chin (§3.4.5): two parabolas from the chin point a up to the end points b_l, b_r on the
//! mouth line (Fig. 3.29), with the symmetry term (eq. 3.57) and the boundary gradient
//! (eq. 3.58). b_l, b_r start where the face's skin ends along the mouth line; a between a1 and
//! a2 below the mouth (eqs. 3.59–3.60).

use super::fields::{FaceFields, EDGE};
use super::geom::{push_curve, Frame};
use super::search::{pattern_search, Range};
use crate::gpu::{Kernels, SlotSum};

/// Where the chin point may lie below the mouth, in nose-to-mouth distances (thesis: 0.5, 2).
pub const CHIN_BAND: (f32, f32) = (1.4, 2.8);

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChinFit {
    /// The mouth frame (origin at the mouth centre, u along the mouth), crop coordinates.
    pub frame: Frame,
    /// Local u of b_l and b_r (on v = 0), and the chin point a = (ua, va).
    pub ul: f32,
    pub ur: f32,
    pub ua: f32,
    pub va: f32,
    pub energy: f32,
}

impl ChinFit {
    pub fn affine(&self, s: f32, dx: f32, dy: f32) -> Self {
        Self {
            frame: self.frame.affine(s, dx, dy),
            ul: self.ul * s,
            ur: self.ur * s,
            ua: self.ua * s,
            va: self.va * s,
            energy: self.energy,
        }
    }
    /// Point at fraction t of the way from a (0) to b (1) along the left (side -1) or right
    /// (+1) parabola, crop coordinates.
    pub fn point(&self, side: f32, t: f32) -> (f32, f32) {
        let ub = if side < 0.0 { self.ul } else { self.ur };
        let u = self.ua + t * (ub - self.ua);
        self.frame.to_image(u, self.va * (1.0 - t * t))
    }
}

/// Chin parabola v(u) = va (1 - ((u - ua) / (ub - ua))^2): the chin point is its apex.
fn curve(ua: f32, va: f32, ub: f32) -> impl Fn(f32) -> f32 {
    move |u| {
        let t = (u - ua) / (ub - ua);
        va * (1.0 - t * t)
    }
}

/// `mouth` = the mouth frame and half-width, `nose_dist` = |centre_nose - centre_mouth|,
/// `ends` = initial (u_l, u_r) from the silhouette (None: from the mouth width).
pub fn fit_chin(
    k: &dyn Kernels,
    f: &FaceFields,
    mouth: (&Frame, f32),
    nose_dist: f32,
    ends: Option<(f32, f32)>,
    start: Option<&ChinFit>,
) -> ChinFit {
    let (frame, l) = (*mouth.0, mouth.1);
    let (ul0, ur0) = ends.unwrap_or((-2.3 * l, 2.3 * l));
    // Eqs. 3.59-3.60 bound a to [d/2, 2d]. On the shared clips the chin sits 2.2 d below the
    // mouth (sd 0.3 d) and with a1 = d/2 the gradient term locks onto the lower lip's shadow
    // (chin NME 0.25-0.35 on akiyo and franck), so the band is [1.4 d, 2.8 d].
    let (a1, a2) = (CHIN_BAND.0 * nose_dist, CHIN_BAND.1 * nose_dist);
    let (ua0, va0) = start.map_or((0.0, 2.0 * nose_dist), |c| (c.ua, c.va));
    let va0 = va0.clamp(a1, a2);
    let build = |p: &[f32], b: &mut crate::gpu::ProbeBatch| {
        let (ul, ur, ua, va) = (p[0], p[1], p[2], p[3]);
        if ul < ua - 1.0 && ur > ua + 1.0 {
            push_curve(b, &frame, ul, ua, curve(ua, va, ul), EDGE, 0);
            push_curve(b, &frame, ua, ur, curve(ua, va, ur), EDGE, 1);
        }
    };
    let energy = |p: &[f32], s: &[SlotSum]| {
        let (ul, ur, ua) = (p[0], p[1], p[2]);
        if s[0].n < 4.0 || s[1].n < 4.0 {
            return f32::INFINITY;
        }
        let (lc, rc) = (ua - ul, ur - ua);
        let symm = ((lc - rc) / (lc + rc)).powi(2);
        symm - s[0].mean() - s[1].mean()
    };
    let r = pattern_search(
        k,
        &f.stack,
        2,
        &[ul0, ur0, ua0, va0],
        &[
            Range::new(ul0 - 0.6 * l, (ul0 + 0.6 * l).min(-1.1 * l), 0.2 * l),
            Range::new((ur0 - 0.6 * l).max(1.1 * l), ur0 + 0.6 * l, 0.2 * l),
            Range::new(-0.4 * l, 0.4 * l, 0.15 * l),
            Range::new(a1, a2, 0.15 * nose_dist),
        ],
        10,
        &build,
        &energy,
    );
    ChinFit {
        frame,
        ul: r.params[0],
        ur: r.params[1],
        ua: r.params[2],
        va: r.params[3],
        energy: r.energy,
    }
}
