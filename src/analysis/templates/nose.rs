//! Nose (§3.4.4): nostrils by the twisted-pair ("leaf") template ρ² = a² cos(sθ)
//! (eqs. 3.45–3.50), initialised from the dark blob's extent and principal axis and mirrored
//! across the face's centre line where one is missed; nose sides by a parabola from the
//! nostril's outer end upwards (eqs. 3.51–3.55).

use super::fields::{FaceFields, EDGE, LUMA};
use super::geom::{push_curve, push_region, Frame};
use super::search::{pattern_search, Range};
use crate::gpu::{Kernels, Mask, ProbeBatch, SlotSum};

/// One nostril: the leaf's origin (its medial end), orientation φ (towards its tip), width a
/// and shape s, crop coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Leaf {
    pub ox: f32,
    pub oy: f32,
    pub phi: f32,
    pub a: f32,
    pub s: f32,
    /// True when the blob of this side was found (false: mirrored from the other side).
    pub found: bool,
}

impl Leaf {
    pub fn affine(&self, s: f32, dx: f32, dy: f32) -> Self {
        Self {
            ox: self.ox * s + dx,
            oy: self.oy * s + dy,
            a: self.a * s,
            ..*self
        }
    }
    fn frame(&self) -> Frame {
        Frame::new(self.ox, self.oy, self.phi)
    }
    fn params(&self) -> [f32; 5] {
        [self.ox, self.oy, self.phi, self.a, self.s]
    }
    fn with(&self, p: &[f32]) -> Self {
        Self {
            ox: p[0],
            oy: p[1],
            phi: p[2],
            a: p[3],
            s: p[4],
            found: self.found,
        }
    }
    /// The leaf's boundary (eqs. 3.45–3.47), `n` points, crop coordinates.
    pub fn outline(&self, n: usize) -> Vec<(f32, f32)> {
        let f = self.frame();
        let lim = std::f32::consts::FRAC_PI_2 / self.s;
        (0..=n)
            .map(|i| {
                let th = -lim + 2.0 * lim * i as f32 / n as f32;
                let rho = self.a * (self.s * th).cos().max(0.0).sqrt();
                f.to_image(rho * th.cos(), rho * th.sin())
            })
            .collect()
    }
    /// The centroid of the leaf's area.
    pub fn centre(&self) -> (f32, f32) {
        let pts = self.outline(48);
        let n = pts.len() as f32;
        (
            pts.iter().map(|p| p.0).sum::<f32>() / n,
            pts.iter().map(|p| p.1).sum::<f32>() / n,
        )
    }
    /// The leaf's lowest point across `eye_frame`'s axis (the bottom of the nostril), where
    /// the iBUG nose-base points sit.
    pub fn bottom(&self, eye_frame: &Frame) -> (f32, f32) {
        self.outline(48)
            .into_iter()
            .max_by(|a, b| {
                eye_frame
                    .to_local(a.0, a.1)
                    .1
                    .total_cmp(&eye_frame.to_local(b.0, b.1).1)
            })
            .unwrap_or((self.ox, self.oy))
    }
    /// Side of the leaf's axis facing image-up: +1 for the +θ half, -1 for the -θ half.
    fn up_side(&self) -> f32 {
        // The +θ normal is (-sin φ, cos φ); it faces up when its y is negative.
        if self.phi.cos() < 0.0 {
            1.0
        } else {
            -1.0
        }
    }
}

fn inside_leaf(a: f32, s: f32, u: f32, v: f32) -> bool {
    let rho2 = u * u + v * v;
    let th = v.atan2(u);
    let c = (s * th).cos();
    th.abs() <= std::f32::consts::FRAC_PI_2 / s && rho2 <= a * a * c
}

fn leaf_probes(l: &Leaf, b: &mut ProbeBatch, bounds: (u32, u32)) {
    let f = l.frame();
    let up = l.up_side();
    let (a, s) = (l.a, l.s);
    // A_r: the upper half of the leaf (eq. 3.49).
    push_region(
        b,
        &f,
        (0.0, a),
        (-a, a),
        |u, v| v * up >= 0.0 && inside_leaf(a, s, u, v),
        LUMA,
        0,
        bounds,
    );
    let lim = std::f32::consts::FRAC_PI_2 / s;
    // B_r, sampled by angle: ~0.5 px steps along a curve of length ~2.5 a.
    let n = ((5.0 * a).ceil() as usize).clamp(8, 400);
    for i in 0..=n {
        let th = -lim + 2.0 * lim * i as f32 / n as f32;
        let rho = a * (s * th).cos().max(0.0).sqrt();
        let (x, y) = f.to_image(rho * th.cos(), rho * th.sin());
        b.push(x, y, EDGE, 1);
    }
}

fn leaf_energy(s: &[SlotSum]) -> f32 {
    if s[0].n < 2.0 || s[1].n < 4.0 {
        return f32::INFINITY;
    }
    // Eq. 3.48 with k1 = k2 = 1: dark inside, strong gradient on the border.
    s[0].mean() - s[1].mean()
}

/// Dark blobs of the nose area, one per side of the centre line. `eye_frame` has its origin
/// between the irises; `v_range` is the search band below it (local v). Returns leaves
/// initialised from the blobs (eq. 3.45 init: width from the extent, φ from the principal
/// axis, s = 2).
pub fn nostril_blobs(
    k: &dyn Kernels,
    f: &FaceFields,
    eye_frame: &Frame,
    ipd: f32,
    (v0, v1): (f32, f32),
) -> [Option<Leaf>; 2] {
    let (u0, u1) = (-0.32 * ipd, 0.32 * ipd);
    let g = f.grid(LUMA, eye_frame, (u0, u1), (v0, v1));
    let (nv, nu) = (g.len(), g.first().map_or(0, Vec::len));
    if nv < 3 || nu < 3 {
        return [None, None];
    }
    let mut all: Vec<f32> = g.iter().flatten().cloned().collect();
    all.sort_by(f32::total_cmp);
    let p08 = all[all.len() * 8 / 100];
    let med = all[all.len() / 2];
    let thr = p08.max(med - 0.45 * (med - all[0]));
    let mut m = Mask::new(nu as u32, nv as u32);
    for (j, row) in g.iter().enumerate() {
        for (i, &v) in row.iter().enumerate() {
            if v <= thr {
                m.set(i as u32, j as u32, true);
            }
        }
    }
    let comps = k.for_crops().label_components(&m, true);
    let mut out = [None, None];
    for (side, sign) in [(0usize, -1.0f32), (1, 1.0)] {
        let best = comps
            .blobs
            .iter()
            .filter(|b| {
                let u = u0 + b.cx;
                u * sign > 0.02 * ipd && u.abs() < 0.3 * ipd && b.area >= 2
            })
            .max_by_key(|b| b.area);
        let Some(b) = best else { continue };
        // Principal axis of the blob's pixels (local coordinates).
        let (mut sxx, mut syy, mut sxy, mut n) = (0f32, 0f32, 0f32, 0f32);
        let mut pts = Vec::new();
        for j in b.bbox.top..=b.bbox.bottom {
            for i in b.bbox.left..=b.bbox.right {
                if comps.labels[(j as usize) * nu + i as usize] == b.label {
                    let (du, dv) = (i as f32 - b.cx, j as f32 - b.cy);
                    sxx += du * du;
                    syy += dv * dv;
                    sxy += du * dv;
                    n += 1.0;
                    pts.push((i as f32, j as f32));
                }
            }
        }
        let theta = 0.5 * (2.0 * sxy / n).atan2((sxx - syy) / n);
        // Axis pointing away from the centre line.
        let mut dir = (theta.cos(), theta.sin());
        if dir.0 * sign < 0.0 {
            dir = (-dir.0, -dir.1);
        }
        let proj = |p: &(f32, f32)| (p.0 - b.cx) * dir.0 + (p.1 - b.cy) * dir.1;
        let lo = pts.iter().map(proj).fold(f32::INFINITY, f32::min);
        let hi = pts.iter().map(proj).fold(f32::NEG_INFINITY, f32::max);
        let width = (b.bbox.width() as f32).max(hi - lo + 1.0);
        let (ou, ov) = (u0 + b.cx + lo * dir.0, v0 + b.cy + lo * dir.1);
        let (ox, oy) = eye_frame.to_image(ou, ov);
        let phi = eye_frame.angle() + dir.1.atan2(dir.0);
        out[side] = Some(Leaf {
            ox,
            oy,
            phi,
            a: width.max(2.0),
            s: 2.0,
            found: true,
        });
    }
    out
}

/// Mirror a leaf across the centre line of `eye_frame` (u -> -u).
pub fn mirror(l: &Leaf, eye_frame: &Frame) -> Leaf {
    let (u, v) = eye_frame.to_local(l.ox, l.oy);
    let (ox, oy) = eye_frame.to_image(-u, v);
    let rel = l.phi - eye_frame.angle();
    let phi = eye_frame.angle() + (rel.sin()).atan2(-rel.cos());
    Leaf {
        ox,
        oy,
        phi,
        found: false,
        ..*l
    }
}

pub fn fit_leaf(k: &dyn Kernels, f: &FaceFields, init: &Leaf) -> (Leaf, f32) {
    let a = init.a;
    let bounds = f.bounds();
    let r = pattern_search(
        k,
        &f.stack,
        2,
        &init.params(),
        &[
            Range::new(init.ox - 0.4 * a, init.ox + 0.4 * a, 0.15 * a),
            Range::new(init.oy - 0.4 * a, init.oy + 0.4 * a, 0.15 * a),
            Range::new(init.phi - 0.6, init.phi + 0.6, 0.2),
            Range::new(0.5 * a, 1.6 * a, 0.15 * a),
            Range::new(1.0, 10.0, 1.0),
        ],
        8,
        &|p, b| leaf_probes(&init.with(p), b, bounds),
        &|_, s| leaf_energy(s),
    );
    (init.with(&r.params), r.energy)
}

/// A nose side: from `ns1` (fixed at the nostril's outer end) up the face to ns2 at distance
/// `len`, bulging outwards by `h` (eqs. 3.51–3.52), in the eye frame's orientation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoseSide {
    pub ns1: (f32, f32),
    pub len: f32,
    pub h: f32,
    /// -1 image-left side, +1 right.
    pub side: f32,
    pub angle: f32,
}

impl NoseSide {
    pub fn affine(&self, s: f32, dx: f32, dy: f32) -> Self {
        Self {
            ns1: (self.ns1.0 * s + dx, self.ns1.1 * s + dy),
            len: self.len * s,
            h: self.h * s,
            ..*self
        }
    }
    /// Point at fraction t in [0, 1] from ns1 to ns2, crop coordinates.
    pub fn point(&self, t: f32) -> (f32, f32) {
        let f = Frame::new(self.ns1.0, self.ns1.1, self.angle);
        let s = 2.0 * t - 1.0;
        f.to_image(self.side * self.h * (1.0 - s * s), -t * self.len)
    }
}

fn side_probes(ns: &NoseSide, b: &mut ProbeBatch, bounds: (u32, u32)) {
    let f = Frame::new(ns.ns1.0, ns.ns1.1, ns.angle);
    let (len, h, side) = (ns.len, ns.h, ns.side);
    let bulge = |v: f32| {
        let s = 2.0 * (-v / len) - 1.0;
        h * (1.0 - s * s)
    };
    // A_r: between the chord ns1-ns2 and the parabola (the bright nose wing, eq. 3.54).
    push_region(
        b,
        &f,
        (-h.abs() - 1.0, h.abs() + 1.0),
        (-len, 0.0),
        |u, v| {
            let x = u * side;
            x >= 0.0 && x <= bulge(v)
        },
        LUMA,
        0,
        bounds,
    );
    push_curve(
        b,
        &Frame::new(ns.ns1.0, ns.ns1.1, ns.angle + std::f32::consts::FRAC_PI_2),
        0.0,
        -len,
        |t| -side * bulge(t),
        EDGE,
        1,
    );
}

pub fn fit_side(
    k: &dyn Kernels,
    f: &FaceFields,
    ns1: (f32, f32),
    side: f32,
    angle: f32,
    ipd: f32,
    start: Option<(f32, f32)>,
) -> (NoseSide, f32) {
    let (len0, h0) = start.unwrap_or((0.3 * ipd, 0.08 * ipd));
    let make = |p: &[f32]| NoseSide {
        ns1,
        len: p[0],
        h: p[1],
        side,
        angle,
    };
    let bounds = f.bounds();
    let r = pattern_search(
        k,
        &f.stack,
        2,
        &[len0, h0],
        &[
            Range::new(0.12 * ipd, 0.6 * ipd, 0.06 * ipd),
            Range::new(0.02 * ipd, 0.25 * ipd, 0.03 * ipd),
        ],
        10,
        &|p, b| side_probes(&make(p), b, bounds),
        &|_, s| {
            if s[0].n < 2.0 || s[1].n < 4.0 {
                f32::INFINITY
            } else {
                // Eq. 3.53: bright wing, strong border.
                -s[0].mean() - s[1].mean()
            }
        },
    );
    (make(&r.params), r.energy)
}
