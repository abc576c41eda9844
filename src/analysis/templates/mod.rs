//! Shape estimation by deformable templates (thesis §3.4) and the points it yields: the
//! iBUG-68 landmarks the templates measure (`IBUG_MAP`) and the 27 fiducial points of §5.2
//! (`FIDUCIALS`). `FeatureFitter` keeps the previous frame's fits for tracking.
//!
//! Every energy is evaluated by `Kernels::score_probes` for a whole batch of candidate
//! parameter vectors at once (`search::pattern_search`), the iris by `Kernels::hough_circles`.

pub mod brow;
pub mod chin;
pub mod eye;
pub mod fields;
pub mod geom;
pub mod json;
pub mod mouth;
pub mod nose;
pub mod search;
pub mod temporal;

use crate::gpu::{ColorPlanes, Kernels, Mask, Rect};
use brow::BrowFit;
use chin::ChinFit;
use eye::{EyeFit, Iris, Lids};
use fields::{FaceFields, LUMA};
use geom::Frame;
use mouth::MouthFit;
use nose::{Leaf, NoseSide};
use std::collections::BTreeMap;

/// Everything the templates found in one frame, image coordinates. Index 0 is the image's
/// left (the person's right) for eyes, brows, nostrils and nose sides.
#[derive(Clone, Debug)]
pub struct FeatureSet {
    pub eyes: [EyeFit; 2],
    pub brows: [Option<BrowFit>; 2],
    pub mouth: Option<MouthFit>,
    pub nostrils: [Option<Leaf>; 2],
    pub sides: [Option<NoseSide>; 2],
    pub chin: Option<ChinFit>,
    /// Hair line above the forehead at the five fiducial columns (see `FIDUCIALS`).
    pub hairline: [(f32, f32); 5],
    /// Eye-line orientation and iris distance.
    pub angle: f32,
    pub ipd: f32,
    /// Whether the irises came from the tracking-restricted Hough space.
    pub tracked: bool,
    pub stats: FitStats,
    /// The iBUG-68 points and the fiducials after temporal smoothing (`temporal`): what
    /// `analyze` reports. Fiducial i has id 100 + i in the smoother.
    pub points: BTreeMap<u32, (f32, f32)>,
    pub fiducial_points: Vec<Option<(f32, f32)>>,
}

/// Where each iBUG-68 point comes from. Fractions along curves are in units of the template's
/// half-width (u = ±1 at the corners); the mouth and chin fractions are the mean positions of
/// the reference points on all shared clips relative to the mouth corners (generic anatomy,
/// 10 people), the brow and lid ones split the curves evenly.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Src {
    /// Eye `eye`, upper (true) or lower lid at u = frac * w; ±1 are the corners.
    Lid(usize, bool, f32),
    /// Brow `brow`, fraction t from its image-left end.
    Brow(usize, f32),
    /// Bottom of nostril `side`.
    Nostril(usize),
    /// Between the two nostril bottoms (the nose base).
    NoseBase,
    /// Nose side `side` at fraction t from its lower end.
    NoseSide(usize, f32),
    /// Mouth curve (0 outer upper, 1 inner upper, 2 inner lower, 3 outer lower) at u = frac * l.
    Lip(usize, f32),
    /// Chin: side (-1 / +1) and fraction t from the chin point to the end point.
    Chin(f32, f32),
}

pub const IBUG_MAP: [(u32, Src); 56] = [
    (4, Src::Chin(-1.0, 0.95)),
    (5, Src::Chin(-1.0, 0.79)),
    (6, Src::Chin(-1.0, 0.57)),
    (7, Src::Chin(-1.0, 0.31)),
    (8, Src::Chin(1.0, 0.0)),
    (9, Src::Chin(1.0, 0.31)),
    (10, Src::Chin(1.0, 0.57)),
    (11, Src::Chin(1.0, 0.79)),
    (12, Src::Chin(1.0, 0.95)),
    (17, Src::Brow(0, 0.0)),
    (18, Src::Brow(0, 0.25)),
    (19, Src::Brow(0, 0.5)),
    (20, Src::Brow(0, 0.75)),
    (21, Src::Brow(0, 1.0)),
    (22, Src::Brow(1, 0.0)),
    (23, Src::Brow(1, 0.25)),
    (24, Src::Brow(1, 0.5)),
    (25, Src::Brow(1, 0.75)),
    (26, Src::Brow(1, 1.0)),
    (31, Src::NoseSide(0, 0.0)),
    (32, Src::Nostril(0)),
    (33, Src::NoseBase),
    (34, Src::Nostril(1)),
    (35, Src::NoseSide(1, 0.0)),
    (36, Src::Lid(0, true, -1.0)),
    (37, Src::Lid(0, true, -1.0 / 3.0)),
    (38, Src::Lid(0, true, 1.0 / 3.0)),
    (39, Src::Lid(0, true, 1.0)),
    (40, Src::Lid(0, false, 1.0 / 3.0)),
    (41, Src::Lid(0, false, -1.0 / 3.0)),
    (42, Src::Lid(1, true, -1.0)),
    (43, Src::Lid(1, true, -1.0 / 3.0)),
    (44, Src::Lid(1, true, 1.0 / 3.0)),
    (45, Src::Lid(1, true, 1.0)),
    (46, Src::Lid(1, false, 1.0 / 3.0)),
    (47, Src::Lid(1, false, -1.0 / 3.0)),
    (48, Src::Lip(0, -1.0)),
    (49, Src::Lip(0, -0.645)),
    (50, Src::Lip(0, -0.277)),
    (51, Src::Lip(0, 0.0)),
    (52, Src::Lip(0, 0.271)),
    (53, Src::Lip(0, 0.645)),
    (54, Src::Lip(0, 1.0)),
    (55, Src::Lip(3, 0.653)),
    (56, Src::Lip(3, 0.284)),
    (57, Src::Lip(3, 0.0)),
    (58, Src::Lip(3, -0.311)),
    (59, Src::Lip(3, -0.664)),
    (60, Src::Lip(1, -0.831)),
    (61, Src::Lip(1, -0.28)),
    (62, Src::Lip(1, 0.0)),
    (63, Src::Lip(1, 0.274)),
    (64, Src::Lip(1, 0.836)),
    (65, Src::Lip(2, 0.265)),
    (66, Src::Lip(2, 0.0)),
    (67, Src::Lip(2, -0.297)),
];

/// The 27 fiducial points (§5.2: brows, eye corners, nose sides, mouth corners, hair
/// contour), in this fixed order; "l"/"r" are the image's.
/// A brow narrower than this fraction of the other is refitted to the other's mirrored width.
const BROW_SYMMETRY: f32 = 0.7;

pub const FIDUCIALS: [&str; 27] = [
    "brow_l_outer",
    "brow_l_top",
    "brow_l_inner",
    "brow_r_inner",
    "brow_r_top",
    "brow_r_outer",
    "eye_l_outer",
    "eye_l_inner",
    "eye_r_inner",
    "eye_r_outer",
    "eye_l_top",
    "eye_l_bottom",
    "eye_r_top",
    "eye_r_bottom",
    "nose_l_top",
    "nose_l_wing",
    "nose_r_wing",
    "nose_r_top",
    "mouth_l",
    "mouth_r",
    "lip_top",
    "lip_bottom",
    "hair_l_outer",
    "hair_l",
    "hair_centre",
    "hair_r",
    "hair_r_outer",
];

impl FeatureSet {
    pub fn point(&self, src: Src) -> Option<(f32, f32)> {
        match src {
            Src::Lid(e, upper, frac) => {
                let l = &self.eyes[e].lids;
                Some(l.lid_point(upper, frac * l.w))
            }
            Src::Brow(b, t) => self.brows[b]
                .as_ref()
                .map(|br| br.point(t, BROW_TAIL_DEPTH * (2.0 * t - 1.0).powi(2))),
            Src::Nostril(s) => self.nostrils[s].map(|n| n.bottom(&self.eye_frame())),
            Src::NoseBase => match self.nostrils {
                [Some(a), Some(b)] => {
                    let (p, q) = (a.bottom(&self.eye_frame()), b.bottom(&self.eye_frame()));
                    Some((0.5 * (p.0 + q.0), 0.5 * (p.1 + q.1)))
                }
                _ => None,
            },
            Src::NoseSide(s, t) => self.sides[s].map(|n| n.point(t)),
            Src::Lip(c, frac) => self.mouth.as_ref().map(|m| {
                let curve = match c {
                    0 => 0,
                    1 => 1,
                    2 => m.inner_lower(),
                    _ => m.lower(),
                };
                m.curve_point(curve, frac * m.l)
            }),
            Src::Chin(side, t) => self.chin.map(|c| c.point(side, t)),
        }
    }

    /// Origin between the irises, u along the eye line.
    pub fn eye_frame(&self) -> Frame {
        let (a, b) = (&self.eyes[0].iris, &self.eyes[1].iris);
        Frame::new(0.5 * (a.x + b.x), 0.5 * (a.y + b.y), self.angle)
    }

    /// The iBUG-68 points the templates measured (DESIGN.md "Contracts").
    pub fn ibug68(&self) -> BTreeMap<u32, (f32, f32)> {
        IBUG_MAP
            .iter()
            .filter_map(|&(i, s)| self.point(s).map(|p| (i, p)))
            .filter(|(_, p)| p.0.is_finite() && p.1.is_finite())
            .collect()
    }

    /// The 27 fiducial points in `FIDUCIALS` order; None where a template is missing.
    pub fn fiducials(&self) -> Vec<Option<(f32, f32)>> {
        let brow = |b: usize, t: f32| self.brows[b].as_ref().map(|br| br.point(t, 0.0));
        let lid = |e: usize, up: bool, f: f32| self.point(Src::Lid(e, up, f));
        let side = |s: usize, t: f32| self.point(Src::NoseSide(s, t));
        vec![
            brow(0, 0.0),
            brow(0, 0.5),
            brow(0, 1.0),
            brow(1, 0.0),
            brow(1, 0.5),
            brow(1, 1.0),
            lid(0, true, -1.0),
            lid(0, true, 1.0),
            lid(1, true, -1.0),
            lid(1, true, 1.0),
            lid(0, true, 0.0),
            lid(0, false, 0.0),
            lid(1, true, 0.0),
            lid(1, false, 0.0),
            side(0, 1.0),
            side(0, 0.5),
            side(1, 0.5),
            side(1, 1.0),
            self.point(Src::Lip(0, -1.0)),
            self.point(Src::Lip(0, 1.0)),
            self.point(Src::Lip(0, 0.0)),
            self.point(Src::Lip(3, 0.0)),
            Some(self.hairline[0]),
            Some(self.hairline[1]),
            Some(self.hairline[2]),
            Some(self.hairline[3]),
            Some(self.hairline[4]),
        ]
    }

    /// Positions p -> p * s + (dx, dy), lengths times s (crop <-> image coordinates).
    fn affine(&self, s: f32, dx: f32, dy: f32) -> Self {
        let t2 = |p: (f32, f32)| (p.0 * s + dx, p.1 * s + dy);
        Self {
            eyes: self.eyes.map(|e| EyeFit {
                iris: e.iris.affine(s, dx, dy),
                lids: e.lids.affine(s, dx, dy),
                ..e
            }),
            brows: self.brows.clone().map(|b| b.map(|b| b.affine(s, dx, dy))),
            mouth: self.mouth.as_ref().map(|m| m.affine(s, dx, dy)),
            nostrils: self.nostrils.map(|n| n.map(|n| n.affine(s, dx, dy))),
            sides: self.sides.map(|n| n.map(|n| n.affine(s, dx, dy))),
            chin: self.chin.map(|c| c.affine(s, dx, dy)),
            hairline: self.hairline.map(t2),
            ipd: self.ipd * s,
            points: self.points.iter().map(|(&i, &p)| (i, t2(p))).collect(),
            fiducial_points: self.fiducial_points.iter().map(|p| p.map(t2)).collect(),
            ..*self
        }
    }
}

/// Where the iBUG brow points sit between the brow's upper (0) and lower (1) edge: on the
/// upper edge in the middle, lower towards the ends, where the brow tapers and the iBUG
/// contour runs along its centre (`depth = BROW_TAIL_DEPTH * (2t - 1)^2`).
pub const BROW_TAIL_DEPTH: f32 = 0.6;

/// What one frame's fit cost: `score_probes` calls (one dispatch each on the GPU), the
/// candidate parameter vectors and the probes they sampled, and the Hough calls.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct FitStats {
    pub dispatches: usize,
    pub candidates: usize,
    pub probes: usize,
    pub hough: usize,
}

pub struct FeatureFitter {
    prev: Option<FeatureSet>,
    smoother: temporal::PointSmoother,
}

impl Default for FeatureFitter {
    fn default() -> Self {
        Self::new(25.0)
    }
}

impl FeatureFitter {
    pub fn new(fps: f32) -> Self {
        Self {
            prev: None,
            smoother: temporal::PointSmoother::new(fps, temporal::OneEuroParams::default()),
        }
    }

    /// The frame rate the smoother assumes.
    pub fn set_frame_rate(&mut self, fps: f32) {
        self.smoother = temporal::PointSmoother::new(fps, self.smoother.params);
    }

    /// Smoothing parameters; `min_cutoff` = infinity reports the raw fits.
    pub fn set_smoothing(&mut self, p: temporal::OneEuroParams) {
        self.smoother.params = p;
        self.smoother.reset();
    }

    pub fn reset(&mut self) {
        self.prev = None;
        self.smoother.reset();
    }

    /// Fits every template inside `head` (image coordinates). `eye_windows` are the organ
    /// windows of the localization (they hold eye and brow), `angle` the face's roll prior,
    /// `skin` the grown skin region and its crop. None when no iris pair is found.
    pub fn fit(
        &mut self,
        k: &dyn Kernels,
        planes: &ColorPlanes,
        head: Rect,
        eye_windows: [Rect; 2],
        angle: f32,
        skin: Option<(&Mask, Rect)>,
    ) -> Option<FeatureSet> {
        let t_start = std::time::Instant::now();
        let kc = k.for_crops();
        search::take_counts();
        let hough_calls = std::cell::Cell::new(0usize);
        // Crop units: small faces are resampled so the head box is >= 200 px wide.
        let scale = (200.0 / head.width().max(1) as f32).clamp(1.0, 3.0);
        let hw = head.width() as f32 * scale;
        let crop = Rect::new(
            head.left - head.width() / 8,
            head.top - head.height() / 10,
            head.right + head.width() / 8,
            head.bottom + head.height() / 5,
        );
        let f = FaceFields::new(kc, planes, crop, scale)?;
        let (cx0, cy0) = (f.crop.left as f32, f.crop.top as f32);
        let prev = self
            .prev
            .as_ref()
            .map(|p| p.affine(f.scale, -cx0 * f.scale, -cy0 * f.scale));
        let to_crop = |r: Rect| f.rect_to_crop(r);
        let r_range = (eye::IRIS_R_RANGE.0 * hw, eye::IRIS_R_RANGE.1 * hw);
        let prior = eye::PairPrior {
            angle,
            max_tilt: 0.35,
            distance: 0.31 * hw,
            centre_x: f.to_crop(0.5 * (head.left + head.right) as f32, 0.0).0,
            head_width: hw,
        };
        let clamp_r = |(a, b): (f32, f32)| {
            (
                a.max(r_range.0),
                b.min(r_range.1).max(a.max(r_range.0) + 0.5),
            )
        };
        let search = |windows: [Rect; 2], rr: [(f32, f32); 2]| {
            let rr = rr.map(clamp_r);
            hough_calls.set(hough_calls.get() + 2);
            let l = eye::iris_candidates(kc, &f, windows[0], rr[0], 5);
            let r = eye::iris_candidates(kc, &f, windows[1], rr[1], 5);
            tracing::debug!(?windows, ?l, ?r, "iris candidates (crop {:?})", f.crop);
            eye::pick_pair(&l, &r, &prior)
        };
        // Tracking: the Hough space around the previous irises first.
        let mut tracked = false;
        let mut pair = None;
        if let Some(p) = &prev {
            let win = |i: &Iris| {
                let m = 2.0 * i.r + 2.0;
                Rect::new(
                    (i.x - m) as i32,
                    (i.y - m) as i32,
                    (i.x + m).ceil() as i32,
                    (i.y + m).ceil() as i32,
                )
            };
            let (a, b) = (&p.eyes[0].iris, &p.eyes[1].iris);
            pair = search(
                [win(a), win(b)],
                [(0.8 * a.r, 1.25 * a.r), (0.8 * b.r, 1.25 * b.r)],
            )
            // A tracked iris that lost its darkness has drifted off the eye: search afresh.
            .filter(|(na, nb, _)| na.contrast > 0.5 * a.contrast && nb.contrast > 0.5 * b.contrast)
            // Nor may tracking leave this frame's eye windows (which follow the detected head).
            .filter(|(na, nb, _)| {
                let (w0, w1) = (to_crop(eye_windows[0]), to_crop(eye_windows[1]));
                w0.contains(na.x, na.y) && w1.contains(nb.x, nb.y)
            });
            tracked = pair.is_some();
        }
        if pair.is_none() {
            // The lower part of each window: its top holds the brow.
            let lower = |r: Rect| {
                let r = to_crop(r);
                Rect::new(r.left, r.top + r.height() * 3 / 10, r.right, r.bottom)
            };
            pair = search([lower(eye_windows[0]), lower(eye_windows[1])], [r_range; 2]);
        }
        let (il, ir, _) = pair?;
        let angle = (ir.y - il.y).atan2(ir.x - il.x);
        let ipd = ((ir.x - il.x).powi(2) + (ir.y - il.y).powi(2)).sqrt();
        // Lids: from eq. 3.19, or from the previous fit moved with its iris.
        let start = |e: usize, iris: &Iris| {
            prev.as_ref().map(|p| {
                let pe = &p.eyes[e];
                let l: Lids = pe.lids.affine(1.0, iris.x - pe.iris.x, iris.y - pe.iris.y);
                Lids { angle, ..l }
            })
        };
        let t_eyes = std::time::Instant::now();
        let eyes = [
            eye::fit_lids(kc, &f, &il, angle, start(0, &il)),
            eye::fit_lids(kc, &f, &ir, angle, start(1, &ir)),
        ];
        let t_brows = std::time::Instant::now();
        let fit_brow = |e: usize, prev_w: Option<(f32, f32)>| {
            let l = &eyes[e].lids;
            brow::fit_brow(
                &f,
                (l.cx, l.cy, l.h1),
                angle,
                ipd,
                if e == 0 { -1.0 } else { 1.0 },
                prev_w,
            )
        };
        let mut brows = [0usize, 1].map(|e| {
            let prev_w = prev
                .as_ref()
                .and_then(|p| p.brows[e].as_ref())
                .map(|b| (b.u0, b.u1));
            fit_brow(e, prev_w)
        });
        // Bilateral check beside the thesis's temporal one: a brow under 70 % of the other's
        // width lost an end (one half of a brow in shadow or light has no edge); it is refitted
        // with the other's mirrored ends as its width reference.
        let widths = [0, 1].map(|e| brows[e].as_ref().map(|b| b.u1 - b.u0));
        for e in 0..2 {
            if let (Some(we), Some(wo), Some(other)) =
                (widths[e], widths[1 - e], brows[1 - e].clone())
            {
                if we < BROW_SYMMETRY * wo {
                    if let Some(b) = fit_brow(e, Some((-other.u1, -other.u0))) {
                        brows[e] = Some(b);
                    }
                }
            }
        }
        let mid = (0.5 * (il.x + ir.x), 0.5 * (il.y + ir.y));
        // The previous mouth moves with the eyes.
        let prev_mid = prev.as_ref().map(|p| {
            let e = p.eye_frame();
            (e.ox, e.oy)
        });
        let prev_mouth = match (&prev, prev_mid) {
            (Some(p), Some(pm)) => p
                .mouth
                .as_ref()
                .map(|m| m.affine(1.0, mid.0 - pm.0, mid.1 - pm.1)),
            _ => None,
        };
        let t_mouth = std::time::Instant::now();
        let mouth = mouth::fit_mouth(kc, &f, mid, angle, ipd, prev_mouth.as_ref());
        let eye_frame = Frame::new(mid.0, mid.1, angle);
        let v_mouth = mouth
            .as_ref()
            .map_or(1.1 * ipd, |m| eye_frame.to_local(m.frame.ox, m.frame.oy).1);
        let t_nose = std::time::Instant::now();
        let found = nose::nostril_blobs(
            kc,
            &f,
            &eye_frame,
            ipd,
            (
                0.5 * ipd,
                (v_mouth - 0.2 * ipd).clamp(0.65 * ipd, 0.95 * ipd),
            ),
        );
        let inits = match found {
            [Some(a), Some(b)] => [Some(a), Some(b)],
            [Some(a), None] => [Some(a), Some(nose::mirror(&a, &eye_frame))],
            [None, Some(b)] => [Some(nose::mirror(&b, &eye_frame)), Some(b)],
            [None, None] => [None, None],
        };
        // Tracking (§3.4.4: "the obtained parameters of the previous frame can be also used as
        // the initial parameters"): start from the previous leaf moved with the eyes, unless
        // this frame's blob lies elsewhere (re-anchor). Re-initialising from the blobs every
        // frame made the nose points jitter 5x the reference's.
        let inits = [0usize, 1].map(|s| {
            let tracked = match (&prev, prev_mid) {
                (Some(p), Some(pm)) => p.nostrils[s]
                    .filter(|l| l.found)
                    .map(|l| l.affine(1.0, mid.0 - pm.0, mid.1 - pm.1)),
                _ => None,
            };
            match (tracked, inits[s]) {
                (Some(t), Some(b)) if b.found => {
                    let (ct, cb) = (t.centre(), b.centre());
                    let d = ((ct.0 - cb.0).powi(2) + (ct.1 - cb.1).powi(2)).sqrt();
                    Some(if d <= 0.5 * b.a.max(t.a) { t } else { b })
                }
                (Some(t), _) => Some(t),
                (None, b) => b,
            }
        });
        let nostrils = inits.map(|i| i.map(|l| nose::fit_leaf(kc, &f, &l).0));
        let sides = [0usize, 1].map(|s| {
            let leaf = nostrils[s]?;
            let sign = if s == 0 { -1.0 } else { 1.0 };
            // ns1: the nostril's outermost point across the face.
            let ns1 = leaf.outline(32).into_iter().max_by(|a, b| {
                let ua = eye_frame.to_local(a.0, a.1).0 * sign;
                let ub = eye_frame.to_local(b.0, b.1).0 * sign;
                ua.total_cmp(&ub)
            })?;
            let start = prev.as_ref().and_then(|p| p.sides[s]).map(|n| (n.len, n.h));
            Some(nose::fit_side(kc, &f, ns1, sign, angle, ipd, start).0)
        });
        let t_chin = std::time::Instant::now();
        let chin = mouth.as_ref().map(|m| {
            let nose_c = match nostrils {
                [Some(a), Some(b)] => {
                    let (p, q) = (a.centre(), b.centre());
                    (0.5 * (p.0 + q.0), 0.5 * (p.1 + q.1))
                }
                _ => eye_frame.to_image(0.0, 0.75 * ipd),
            };
            let nose_dist =
                ((nose_c.0 - m.frame.ox).powi(2) + (nose_c.1 - m.frame.oy).powi(2)).sqrt();
            let ends =
                skin.and_then(|(mask, mcrop)| silhouette_ends(&f, &m.frame, m.l, mask, mcrop));
            let start = prev.as_ref().and_then(|p| p.chin);
            // The nose-to-mouth distance, bounded by face proportions (reference: 0.37 ± 0.06
            // iris distances) so a missed nostril cannot send the chin off the face.
            chin::fit_chin(
                kc,
                &f,
                (&m.frame, m.l),
                nose_dist.clamp(0.25 * ipd, 0.55 * ipd),
                ends,
                start.as_ref(),
            )
        });
        tracing::debug!(
            "templates: irises {:.1} ms, lids {:.1}, brows {:.1}, mouth {:.1}, nose {:.1}, chin {:.1}",
            (t_eyes - t_start).as_secs_f32() * 1e3,
            (t_brows - t_eyes).as_secs_f32() * 1e3,
            (t_mouth - t_brows).as_secs_f32() * 1e3,
            (t_nose - t_mouth).as_secs_f32() * 1e3,
            (t_chin - t_nose).as_secs_f32() * 1e3,
            t_chin.elapsed().as_secs_f32() * 1e3
        );
        let hair_u = [-0.75, -0.35, 0.0, 0.35, 0.75].map(|u: f32| u * ipd);
        let brow_v = brows
            .iter()
            .flatten()
            .map(|b| {
                let (x, y) = b.point(0.5, 0.0);
                eye_frame.to_local(x, y).1
            })
            .fold(-0.4 * ipd, f32::min);
        let hairline = hair_u.map(|u| hair_point(&f, &eye_frame, u, brow_v, ipd, skin));
        let mut set = FeatureSet {
            eyes,
            brows,
            mouth,
            nostrils,
            sides,
            chin,
            hairline,
            angle,
            ipd,
            tracked,
            stats: {
                let (dispatches, candidates, probes) = search::take_counts();
                FitStats {
                    dispatches,
                    candidates,
                    probes,
                    hough: hough_calls.get(),
                }
            },
            points: BTreeMap::new(),
            fiducial_points: Vec::new(),
        }
        .affine(1.0 / f.scale, cx0, cy0);
        let mut pts = set.ibug68();
        for (i, p) in set.fiducials().into_iter().enumerate() {
            if let Some(p) = p {
                pts.insert(100 + i as u32, p);
            }
        }
        if self.smoother.params.min_cutoff.is_finite() {
            self.smoother.apply(&mut pts, set.ipd);
        }
        set.fiducial_points = (0..FIDUCIALS.len() as u32)
            .map(|i| pts.get(&(100 + i)).copied())
            .collect();
        pts.retain(|&i, _| i < 100);
        set.points = pts;
        self.prev = Some(set.clone());
        Some(set)
    }
}

fn skin_at(mask: &Mask, mcrop: Rect, x: f32, y: f32) -> Option<bool> {
    let (mx, my) = (x.round() as i32 - mcrop.left, y.round() as i32 - mcrop.top);
    if mx < 0 || my < 0 || mx >= mask.width as i32 || my >= mask.height as i32 {
        return None;
    }
    Some(mask.get(mx as u32, my as u32))
}

/// Walks `at(t0 + i * step)` (crop coordinates) in 1-px steps while `t` stays short of
/// `t1`, and returns the first `t` of two in a row off the skin region (or outside it).
fn skin_edge(
    f: &FaceFields,
    (mask, mcrop): (&Mask, Rect),
    (t0, t1, step): (f32, f32, f32),
    at: impl Fn(f32) -> (f32, f32),
) -> Option<f32> {
    let mut off = 0;
    let mut t = t0;
    while (t1 - t) * step > 0.0 {
        let (x, y) = at(t);
        let (x, y) = f.to_image(x, y);
        match skin_at(mask, mcrop, x, y) {
            Some(true) => off = 0,
            _ => off += 1,
        }
        if off >= 2 {
            return Some(t - step);
        }
        t += step;
    }
    None
}

/// Where the skin region ends along the mouth line on each side (chin end points b_l, b_r):
/// local u, searched from 1.2 to 3.5 mouth half-widths out.
fn silhouette_ends(
    f: &FaceFields,
    frame: &Frame,
    l: f32,
    mask: &Mask,
    mcrop: Rect,
) -> Option<(f32, f32)> {
    let end = |sign: f32| {
        skin_edge(f, (mask, mcrop), (1.2 * l, 3.5 * l, 1.0), |u| {
            frame.to_image(sign * u, 0.0)
        })
        .map(|u| sign * u)
    };
    Some((end(-1.0)?, end(1.0)?))
}

/// The hair line above local column u: going up from the brows, the first place the skin
/// region ends (two pixels in a row), else the strongest darkening upwards of the luminance.
fn hair_point(
    f: &FaceFields,
    eye_frame: &Frame,
    u: f32,
    brow_v: f32,
    ipd: f32,
    skin: Option<(&Mask, Rect)>,
) -> (f32, f32) {
    let (v_start, v_end) = (brow_v - 0.1 * ipd, brow_v - 1.6 * ipd);
    // The last skin pixel above the brows.
    if let Some(v) =
        skin.and_then(|s| skin_edge(f, s, (v_start, v_end, -1.0), |v| eye_frame.to_image(u, v)))
    {
        return eye_frame.to_image(u, v + 1.0);
    }
    let n = (v_start - v_end).round().max(2.0) as usize;
    let prof: Vec<f32> = (0..n)
        .map(|i| {
            let (x, y) = eye_frame.to_image(u, v_start - i as f32);
            f.at(LUMA, x, y)
        })
        .collect();
    let d = fields::derivative(&fields::smooth(&prof));
    let i = d
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map_or(n / 2, |(i, _)| i);
    eye_frame.to_image(u, v_start - i as f32)
}
