//! Temporal smoothing of the reported points: a One Euro filter (Casiez, Roussel & Vogel,
//! CHI 2012) per coordinate. The templates are refitted every frame by a discrete search, so
//! a still point hops by a fraction of a pixel to a pixel from frame to frame; the filter
//! removes that jitter while its speed-dependent cutoff lets real motion through with little
//! lag. Not in the thesis (which fitted single frames); the raw fits stay in `shapes`.

use std::collections::BTreeMap;

#[derive(Clone, Copy, Debug)]
pub struct OneEuroParams {
    /// Cutoff (Hz) at rest.
    pub min_cutoff: f32,
    /// Cutoff increase per unit of speed, speed in iris distances per second.
    pub beta: f32,
    /// Cutoff (Hz) of the speed estimate.
    pub d_cutoff: f32,
}

impl Default for OneEuroParams {
    fn default() -> Self {
        Self {
            min_cutoff: 0.5,
            beta: 2.0,
            d_cutoff: 1.0,
        }
    }
}

impl OneEuroParams {
    /// For the face-mesh net, whose raw points already jitter less than the references' (0.51×
    /// on the shared clips): a light filter that lags little (NME 0.0440 against 0.0436 raw,
    /// jitter 0.38×; the templates' filter here gave 0.0523 from its lag).
    pub fn for_net() -> Self {
        Self {
            min_cutoff: 3.0,
            beta: 20.0,
            d_cutoff: 1.0,
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct OneEuro {
    x: f32,
    dx: f32,
}

fn alpha(cutoff: f32, dt: f32) -> f32 {
    let tau = 1.0 / (2.0 * std::f32::consts::PI * cutoff);
    1.0 / (1.0 + tau / dt)
}

impl OneEuro {
    /// `scale` converts pixels to the speed unit of `beta` (1 / iris distance).
    fn step(&mut self, x: f32, dt: f32, p: &OneEuroParams, scale: f32) -> f32 {
        let dx = (x - self.x) / dt;
        let a_d = alpha(p.d_cutoff, dt);
        self.dx += a_d * (dx - self.dx);
        let cutoff = p.min_cutoff + p.beta * (self.dx * scale).abs();
        let a = alpha(cutoff, dt);
        self.x += a * (x - self.x);
        self.x
    }
}

/// Filters keyed by a point id; a point missing for a frame restarts from its next value.
pub struct PointSmoother {
    pub params: OneEuroParams,
    pub dt: f32,
    state: BTreeMap<u32, [OneEuro; 2]>,
}

impl PointSmoother {
    pub fn new(fps: f32, params: OneEuroParams) -> Self {
        Self {
            params,
            dt: 1.0 / fps.clamp(1.0, 240.0),
            state: BTreeMap::new(),
        }
    }

    pub fn reset(&mut self) {
        self.state.clear();
    }

    /// Smooths `points` (id -> (x, y)) in place; `ipd` sets the speed scale.
    pub fn apply(&mut self, points: &mut BTreeMap<u32, (f32, f32)>, ipd: f32) {
        let scale = 1.0 / ipd.max(1.0);
        self.state.retain(|id, _| points.contains_key(id));
        for (id, p) in points.iter_mut() {
            match self.state.get_mut(id) {
                Some([fx, fy]) => {
                    p.0 = fx.step(p.0, self.dt, &self.params, scale);
                    p.1 = fy.step(p.1, self.dt, &self.params, scale);
                }
                None => {
                    self.state.insert(
                        *id,
                        [OneEuro { x: p.0, dx: 0.0 }, OneEuro { x: p.1, dx: 0.0 }],
                    );
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn still_noise_is_damped_and_motion_passes() {
        let mut s = PointSmoother::new(25.0, OneEuroParams::default());
        // A still point with ±0.5 px alternating noise at ipd 50: jitter falls several-fold.
        let mut out = Vec::new();
        for i in 0..50 {
            let mut m =
                BTreeMap::from([(0u32, (100.0 + if i % 2 == 0 { 0.5 } else { -0.5 }, 50.0))]);
            s.apply(&mut m, 50.0);
            out.push(m[&0].0);
        }
        let jitter = out[25..]
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f32::max);
        assert!(jitter < 0.35, "residual jitter {jitter}");
        // A steady motion of 2 ipd/s: the lag after a second stays under 0.2 ipd.
        s.reset();
        let mut last = 0.0;
        for i in 0..25 {
            let x = 100.0 + 4.0 * i as f32;
            let mut m = BTreeMap::from([(0u32, (x, 50.0))]);
            s.apply(&mut m, 50.0);
            last = x - m[&0].0;
        }
        assert!(last.abs() < 10.0, "lag {last} px");
    }
}
