//! Template geometry: a local frame (origin, orientation) and the sampled curves and regions
//! the energies integrate over. Local coordinates: u along the organ's axis (the eye line),
//! v perpendicular, positive downwards in the image.

use crate::gpu::ProbeBatch;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    pub ox: f32,
    pub oy: f32,
    pub cos: f32,
    pub sin: f32,
}

impl Frame {
    pub fn new(ox: f32, oy: f32, angle: f32) -> Self {
        Self {
            ox,
            oy,
            cos: angle.cos(),
            sin: angle.sin(),
        }
    }
    #[inline]
    pub fn to_image(&self, u: f32, v: f32) -> (f32, f32) {
        (
            self.ox + u * self.cos - v * self.sin,
            self.oy + u * self.sin + v * self.cos,
        )
    }
    #[inline]
    pub fn to_local(&self, x: f32, y: f32) -> (f32, f32) {
        let (dx, dy) = (x - self.ox, y - self.oy);
        (
            dx * self.cos + dy * self.sin,
            -dx * self.sin + dy * self.cos,
        )
    }
    pub fn angle(&self) -> f32 {
        self.sin.atan2(self.cos)
    }
    /// Positions p -> p * s + (dx, dy); lengths scale by s (for every fit type below).
    pub fn affine(&self, s: f32, dx: f32, dy: f32) -> Self {
        Self {
            ox: self.ox * s + dx,
            oy: self.oy * s + dy,
            ..*self
        }
    }
}

/// The parabola `v = -h (1 - (u / l)^2)` for u in [-l, l]: through (±l, 0), apex at (0, -h)
/// (h > 0 bulges upwards). The lid, lip and chin templates are made of these.
#[inline]
pub fn parabola(h: f32, l: f32, u: f32) -> f32 {
    let t = u / l;
    -h * (1.0 - t * t)
}

/// Spacing of the boundary probes, in pixels (positions are sub-pixel: bilinear samples).
pub const CURVE_STEP: f32 = 0.75;

/// A region's probes are a regular lattice with at most about this many points: the
/// energies are region means, which a lattice estimates without bias at a fraction of the
/// cost (a 3^5 nostril batch otherwise samples every pixel of 243 leaves).
pub const REGION_PROBES: f32 = 400.0;

/// Boundary probes every `CURVE_STEP` along a local curve `u -> (u, v(u))`, u in [u0, u1]
/// (sub-pixel sampling along the boundary, thesis §3.6).
pub fn push_curve(
    batch: &mut ProbeBatch,
    frame: &Frame,
    u0: f32,
    u1: f32,
    v: impl Fn(f32) -> f32,
    layer: u32,
    slot: u32,
) {
    // Arc length from a coarse polyline, then uniform steps in u (the curves are gentle).
    let coarse = 16;
    let mut len = 0.0;
    let mut prev = (u0, v(u0));
    for i in 1..=coarse {
        let u = u0 + (u1 - u0) * i as f32 / coarse as f32;
        let p = (u, v(u));
        len += ((p.0 - prev.0).powi(2) + (p.1 - prev.1).powi(2)).sqrt();
        prev = p;
    }
    let n = ((len / CURVE_STEP).ceil() as usize).clamp(4, 2000);
    for i in 0..=n {
        let u = u0 + (u1 - u0) * i as f32 / n as f32;
        let (x, y) = frame.to_image(u, v(u));
        batch.push(x, y, layer, slot);
    }
}

/// Probes at the pixel centres (every `stride`-th, see `REGION_PROBES`) whose local coordinates satisfy `inside`, within the local
/// box [u0, u1] x [v0, v1]; returns how many were pushed.
#[allow(clippy::too_many_arguments)]
pub fn push_region(
    batch: &mut ProbeBatch,
    frame: &Frame,
    (u0, u1): (f32, f32),
    (v0, v1): (f32, f32),
    inside: impl Fn(f32, f32) -> bool,
    layer: u32,
    slot: u32,
    bounds: (u32, u32),
) -> usize {
    let corners = [(u0, v0), (u1, v0), (u0, v1), (u1, v1)].map(|(u, v)| frame.to_image(u, v));
    let xs = corners.map(|c| c.0);
    let ys = corners.map(|c| c.1);
    let fmin = |a: [f32; 4]| a.iter().cloned().fold(f32::INFINITY, f32::min);
    let fmax = |a: [f32; 4]| a.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let x0 = fmin(xs).floor().max(0.0) as i32;
    let x1 = fmax(xs).ceil().min(bounds.0 as f32 - 1.0) as i32;
    let y0 = fmin(ys).floor().max(0.0) as i32;
    let y1 = fmax(ys).ceil().min(bounds.1 as f32 - 1.0) as i32;
    let area = ((x1 - x0 + 1).max(0) * (y1 - y0 + 1).max(0)) as f32;
    let stride = ((area / REGION_PROBES).sqrt().ceil() as i32).max(1);
    // The lattice is fixed in crop coordinates, so neighbouring candidates sample the same
    // pixels where they overlap.
    let (x0, y0) = (
        x0.div_euclid(stride) * stride,
        y0.div_euclid(stride) * stride,
    );
    let mut n = 0;
    for y in (y0.max(0)..=y1).step_by(stride as usize) {
        for x in (x0.max(0)..=x1).step_by(stride as usize) {
            let (u, v) = frame.to_local(x as f32, y as f32);
            if u >= u0 && u <= u1 && v >= v0 && v <= v1 && inside(u, v) {
                batch.push(x as f32, y as f32, layer, slot);
                n += 1;
            }
        }
    }
    n
}
