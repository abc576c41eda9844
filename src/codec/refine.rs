//! Analysis by synthesis of the motion parameters. The tracker's mesh says where the features
//! are; what the decoder draws is the reference texture carried by the coded mesh. So the
//! encoder, which knows the decoder exactly, polishes the pose and the deformation coefficients
//! so the reference face warped by them matches the frame: robust (Huber) Gauss–Newton on the
//! luminance of the face's pixels, with the tracker's coefficients as a prior (PCA-scaled), as
//! an active appearance model is fitted. A block codec's motion search does the same: it looks
//! for the best prediction, not the true motion.

use super::motion::{MotionCoder, POSE};
use crate::gpu::kernels::{Kernels, WarpSample};

pub struct Fitter {
    /// Reference face pixels on the reference mesh, repeated once per parameter set of a
    /// Jacobian (vertex ids offset by the set's index × vertex count).
    batched: Vec<WarpSample>,
    samples: usize,
    sets: usize,
    vertices: usize,
    /// Decoded reference luminance at those pixels.
    template: Vec<f32>,
    /// Prior strength: a coefficient one σ from the tracker's costs as much as every pixel
    /// being this many grey levels worse.
    pub prior_levels: f32,
    pub iterations: usize,
}

/// Pixels of the reference face's bounding box the fit samples, about: the sampling grid
/// widens on large faces so a frame costs the same at any resolution (16 parameters need a few
/// thousand pixels, not the 15 000 a 640×480 face has at every other pixel).
const TARGET_SAMPLES: f32 = 5000.0;

/// A Gauss–Newton step lowering the cost by less than this share is the last.
const CONVERGED: f32 = 0.005;

/// Residuals past this many grey levels count linearly (Huber).
const DELTA: f32 = 10.0;

/// Huber weight for a residual of `r` grey levels.
fn huber(r: f32) -> f32 {
    if r.abs() <= DELTA {
        1.0
    } else {
        DELTA / r.abs()
    }
}

impl Fitter {
    /// `reference`: the coded reference mesh; `rgba`: the decoded reference frame. Pixels are
    /// taken on a grid of `stride` or wider (`TARGET_SAMPLES`).
    pub fn new(
        coder: &MotionCoder,
        triangles: &[[u32; 3]],
        rgba: &[u8],
        width: u32,
        height: u32,
        stride: u32,
    ) -> Self {
        let reference = &coder.reference;
        let v = reference.len();
        let mut base = Vec::new();
        let mut template = Vec::new();
        if rgba.len() != (width * height * 4) as usize {
            return Self {
                batched: Vec::new(),
                samples: 0,
                sets: 0,
                vertices: v,
                template: Vec::new(),
                prior_levels: 2.0,
                iterations: 8,
            };
        }
        let (lo, hi) = reference.iter().fold(
            (
                glam::Vec2::splat(f32::INFINITY),
                glam::Vec2::splat(f32::NEG_INFINITY),
            ),
            |(lo, hi), p| (lo.min(*p), hi.max(*p)),
        );
        let area = ((hi - lo).x * (hi - lo).y).max(0.0);
        let stride = if area.is_finite() {
            stride.max((area / TARGET_SAMPLES).sqrt().round() as u32)
        } else {
            stride
        };
        for t in triangles {
            if t.iter().any(|&i| i as usize >= v) {
                continue;
            }
            let p = t.map(|i| reference[i as usize]);
            crate::render::raster::for_each_pixel(p, width, height, stride, |x, y, w| {
                base.push(WarpSample { v: *t, w });
                let i = ((y * width + x) * 4) as usize;
                template.push(
                    0.299 * rgba[i] as f32
                        + 0.587 * rgba[i + 1] as f32
                        + 0.114 * rgba[i + 2] as f32,
                );
            });
        }
        let sets = POSE + 1 + coder.basis.rows.len();
        let mut batched = Vec::with_capacity(base.len() * sets);
        for s in 0..sets {
            let off = (s * v) as u32;
            batched.extend(base.iter().map(|b| WarpSample {
                v: b.v.map(|i| i + off),
                w: b.w,
            }));
        }
        Self {
            samples: base.len(),
            batched,
            sets,
            vertices: v,
            template,
            prior_levels: 2.0,
            iterations: 8,
        }
    }

    /// Luminance residuals of each parameter set (`sets.len()` ≤ the Jacobian's).
    fn residuals(
        &self,
        k: &dyn Kernels,
        coder: &MotionCoder,
        rgba: &[u8],
        width: u32,
        height: u32,
        sets: &[Vec<f32>],
    ) -> Vec<Vec<f32>> {
        let mut verts = Vec::with_capacity(sets.len() * self.vertices);
        for s in sets {
            verts.extend(coder.mesh_of(s).iter().map(|p| [p.x, p.y]));
        }
        let n = self.samples * sets.len();
        let yuv = k.warp_texture(rgba, width, height, &verts, &self.batched[..n]);
        yuv.chunks(self.samples.max(1))
            .map(|c| {
                c.iter()
                    .zip(&self.template)
                    .map(|(p, t)| p[0] - t)
                    .collect()
            })
            .collect()
    }

    fn cost(&self, r: &[f32], theta: &[f32], prior: &[f32], scale: &[f32]) -> f32 {
        let data: f32 = r
            .iter()
            .map(|&e| {
                let a = e.abs();
                if a <= DELTA {
                    0.5 * e * e
                } else {
                    DELTA * (a - 0.5 * DELTA)
                }
            })
            .sum();
        let lam = 0.5 * self.samples as f32 * self.prior_levels * self.prior_levels;
        data + theta
            .iter()
            .zip(prior)
            .zip(scale)
            .map(|((a, b), s)| lam * ((a - b) / s).powi(2))
            .sum::<f32>()
    }

    /// Polishes `theta` (tx, ty, ln s, roll, yaw, pitch, coefficients; real units) on frame
    /// `rgba`.
    pub fn refine(
        &self,
        k: &dyn Kernels,
        coder: &MotionCoder,
        rgba: &[u8],
        width: u32,
        height: u32,
        theta: &[f32],
    ) -> Vec<f32> {
        let np = theta.len();
        if self.samples == 0 || np + 1 != self.sets {
            return theta.to_vec();
        }
        let prior = theta.to_vec();
        // Prior spreads: none on the in-plane pose (the image fixes it), the turns of a call
        // (±20°), each coefficient's σ.
        let scale: Vec<f32> = (0..np)
            .map(|j| match j {
                0..=3 => f32::INFINITY,
                4 | 5 => TURNS,
                _ => coder.basis.sigma[j - POSE].max(1e-3),
            })
            .collect();
        let lam = self.samples as f32 * self.prior_levels * self.prior_levels;
        let steps: Vec<f32> = (0..np)
            .map(|j| match j {
                0 | 1 => 0.5,
                2 | 3 => 0.004,
                4 | 5 => 0.01,
                _ => (0.05 * scale[j]).max(coder.step),
            })
            .collect();
        let mut theta = theta.to_vec();
        for _ in 0..self.iterations {
            let mut sets = vec![theta.clone()];
            for j in 0..np {
                let mut t = theta.clone();
                t[j] += steps[j];
                sets.push(t);
            }
            let rs = self.residuals(k, coder, rgba, width, height, &sets);
            let r0 = &rs[0];
            let c0 = self.cost(r0, &theta, &prior, &scale);
            // Normal equations with IRLS weights.
            let mut jtj = nalgebra::DMatrix::<f64>::zeros(np, np);
            let mut jtr = nalgebra::DVector::<f64>::zeros(np);
            let cols: Vec<Vec<f32>> = (0..np)
                .map(|j| {
                    rs[j + 1]
                        .iter()
                        .zip(r0)
                        .map(|(a, b)| (a - b) / steps[j])
                        .collect()
                })
                .collect();
            for (q, &e) in r0.iter().enumerate() {
                let w = huber(e) as f64;
                for a in 0..np {
                    let ja = cols[a][q] as f64 * w;
                    jtr[a] += ja * e as f64;
                    for b in a..np {
                        jtj[(a, b)] += ja * cols[b][q] as f64;
                    }
                }
            }
            for a in 0..np {
                for b in 0..a {
                    jtj[(a, b)] = jtj[(b, a)];
                }
                // Levenberg damping keeps a flat direction from running off.
                jtj[(a, a)] = jtj[(a, a)] * 1.05 + 1e-6;
                if scale[a].is_finite() {
                    let s2 = (scale[a] as f64).powi(2);
                    jtj[(a, a)] += lam as f64 / s2;
                    jtr[a] += lam as f64 * (theta[a] - prior[a]) as f64 / s2;
                }
            }
            let Some(delta) = jtj.cholesky().map(|c| c.solve(&(-jtr))) else {
                break;
            };
            // Accept the step, or half of it, only where it lowers the cost.
            let mut accepted = None;
            for frac in [1.0f32, 0.5, 0.25] {
                let t: Vec<f32> = theta
                    .iter()
                    .zip(delta.iter())
                    .map(|(a, d)| a + frac * *d as f32)
                    .collect();
                let r = self.residuals(k, coder, rgba, width, height, std::slice::from_ref(&t));
                let c = self.cost(&r[0], &t, &prior, &scale);
                if c < c0 {
                    theta = t;
                    accepted = Some(c);
                    break;
                }
            }
            // Converged: a step that no longer buys a noticeable share of the cost ends it.
            match accepted {
                Some(c) if c < (1.0 - CONVERGED) * c0 => {}
                _ => break,
            }
        }
        theta
    }
}

/// Prior spread of the head's turns, rad.
const TURNS: f32 = 0.35;
