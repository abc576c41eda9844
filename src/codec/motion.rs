//! Motion coding (thesis §6.1 item 6): a frame's mesh as the head's pose (translation, scale,
//! roll and the turns, about the reference mesh's centre) applied to the reference mesh plus a
//! deformation in a small basis — four action units both ends derive, or (after Tao & Huang's
//! PCA of animation parameters) a person-specific PCA of the tracked vertex displacements —
//! each quantized and Exp-Golomb coded. Every frame is coded on its own (no prediction from
//! the previous one), so a lost packet costs that frame alone.

use glam::{Vec2, Vec3};

use super::pca::Basis;

/// Pose parameters a frame carries: translation x, y, log scale, roll, yaw, pitch.
pub const POSE: usize = 6;

/// The head's pose relative to the reference: p' = c + t + s·R·(p − c), R = R_z(roll)·
/// R_y(yaw)·R_x(pitch) on the mesh's 3-D points (image x right, y down, depth z), projected
/// orthographically. With yaw = pitch = 0 it is the similarity of thesis §4.2; the turns are
/// the "true 3-D global motion" its §4.5 asks for.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct HeadPose {
    pub t: Vec2,
    pub ln_s: f32,
    pub angle: f32,
    pub yaw: f32,
    pub pitch: f32,
}

impl HeadPose {
    fn rotation(&self) -> glam::Mat3 {
        glam::Mat3::from_rotation_z(self.angle)
            * glam::Mat3::from_rotation_y(self.yaw)
            * glam::Mat3::from_rotation_x(self.pitch)
    }

    /// A 3-D point about the 3-D centre `c`.
    pub fn apply3(&self, c: Vec3, p: Vec3) -> Vec3 {
        c + self.t.extend(0.0) + self.ln_s.exp() * (self.rotation() * (p - c))
    }

    /// A point of the centre's depth.
    pub fn apply(&self, c: Vec2, p: Vec2) -> Vec2 {
        self.apply3(c.extend(0.0), p.extend(0.0)).truncate()
    }

    /// The reference-frame point whose image is `p`, given its depth offset `dz` from the
    /// centre (a 2×2 solve: the depth is the model's, only x and y are unknown).
    pub fn invert_with_depth(&self, c: Vec2, p: Vec2, dz: f32) -> Vec2 {
        let r = self.rotation();
        let s = self.ln_s.exp();
        let rhs = (p - c - self.t) / s - Vec2::new(r.z_axis.x, r.z_axis.y) * dz;
        let (a, b, cc, d) = (r.x_axis.x, r.y_axis.x, r.x_axis.y, r.y_axis.y);
        let det = a * d - b * cc;
        if det.abs() < 1e-6 {
            return c + rhs;
        }
        c + Vec2::new(d * rhs.x - b * rhs.y, -cc * rhs.x + a * rhs.y) / det
    }

    pub fn invert(&self, c: Vec2, p: Vec2) -> Vec2 {
        self.invert_with_depth(c, p, 0.0)
    }

    /// Least-squares similarity taking `from` onto `to` about `c` (Umeyama, 2-D).
    pub fn fit(c: Vec2, from: &[Vec2], to: &[Vec2]) -> HeadPose {
        Self::fit_weighted(c, from, to, None)
    }

    /// `fit` with a weight per point (None: all 1).
    pub fn fit_weighted(c: Vec2, from: &[Vec2], to: &[Vec2], weights: Option<&[f32]>) -> HeadPose {
        let wt = |i: usize| weights.map_or(1.0, |w| w.get(i).copied().unwrap_or(0.0));
        let n = (0..from.len().min(to.len())).map(wt).sum::<f32>().max(1e-6);
        let mf = from
            .iter()
            .enumerate()
            .map(|(i, p)| (*p - c) * wt(i))
            .sum::<Vec2>()
            / n;
        let mt = to
            .iter()
            .enumerate()
            .map(|(i, p)| (*p - c) * wt(i))
            .sum::<Vec2>()
            / n;
        let (mut a, mut b, mut var) = (0.0f32, 0.0f32, 0.0f32);
        for (i, (p, q)) in from.iter().zip(to).enumerate() {
            let (d, e) = (*p - c - mf, *q - c - mt);
            let w = wt(i);
            a += w * d.dot(e);
            b += w * d.perp_dot(e);
            var += w * d.length_squared();
        }
        if var <= 1e-9 {
            return HeadPose {
                t: mt - mf,
                ..Default::default()
            };
        }
        let angle = b.atan2(a);
        let s = (a * a + b * b).sqrt() / var;
        let (sn, co) = angle.sin_cos();
        let rot = Vec2::new(co * mf.x - sn * mf.y, sn * mf.x + co * mf.y);
        HeadPose {
            t: mt - s * rot,
            ln_s: s.max(1e-6).ln(),
            angle,
            ..Default::default()
        }
    }
}

/// Where the deformation basis comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MotionBasis {
    /// Person-specific PCA of the tracked meshes' deformations; travels in the setup.
    Pca,
    /// The four action units of `au_basis`, derived by both ends from the reference mesh.
    ActionUnits,
}

/// What the decoder needs to rebuild a frame's mesh: the reference vertices (image positions),
/// the pose quantizer steps, the deformation basis and its coefficient step.
#[derive(Clone, Debug, PartialEq)]
pub struct MotionCoder {
    pub reference: Vec<Vec2>,
    pub centre: Vec2,
    /// Steps of translation (px), log scale, roll and the turns (rad).
    pub pose_step: [f32; 4],
    pub basis: Basis,
    /// Coefficient step (the basis rows are unit vectors over all 2V coordinates).
    pub step: f32,
    /// Weights of the pose fit: the upper face, which talking and smiling leave rigid (the
    /// jaw and the lips would pull the scale and the roll).
    pub rigid: Vec<f32>,
    pub kind: MotionBasis,
    /// Depth offsets of the reference vertices from their mean (the turns rotate them).
    pub dz: Vec<f32>,
}

/// The action-unit deformation basis: the displacement fields of `model::synth::deform`'s
/// four expressions (eyes closing, brows up, smile, mouth opening) on the reference mesh,
/// orthonormalized in that order. Both ends derive it from the reference mesh alone, so it
/// costs the setup nothing; `sigma` is each field's size at full strength.
pub fn au_basis(reference: &[Vec2], depth: &[f32]) -> Basis {
    let mut model = crate::model::FaceModel::generic();
    let n = reference.len().min(model.positions.len()).min(depth.len());
    // Model space is y-up: flip the image's y so "up" means up.
    for i in 0..n {
        model.positions[i] = glam::Vec3::new(reference[i].x, -reference[i].y, depth[i]);
    }
    let modes = [
        crate::model::synth::Expression {
            eyes_closed: 1.0,
            ..Default::default()
        },
        crate::model::synth::Expression {
            brows_up: 1.0,
            ..Default::default()
        },
        crate::model::synth::Expression {
            smile: 1.0,
            ..Default::default()
        },
        crate::model::synth::Expression {
            mouth_open: 1.0,
            ..Default::default()
        },
    ];
    let mut rows: Vec<Vec<f32>> = Vec::new();
    let mut sigma = Vec::new();
    for e in &modes {
        let moved = crate::model::synth::deform(&model, e);
        let mut f: Vec<f32> = moved
            .iter()
            .zip(&model.positions)
            .take(reference.len())
            .flat_map(|(a, b)| [a.x - b.x, -(a.y - b.y)])
            .collect();
        f.resize(reference.len() * 2, 0.0);
        let size = f.iter().map(|v| v * v).sum::<f32>().sqrt();
        for r in &rows {
            let dot: f32 = r.iter().zip(&f).map(|(a, b)| a * b).sum();
            for (v, a) in f.iter_mut().zip(r) {
                *v -= dot * a;
            }
        }
        let norm = f.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm > 1e-3 * size.max(1e-6) {
            rows.push(f.iter().map(|v| v / norm).collect());
            sigma.push(size * 0.5);
        }
    }
    Basis {
        mean: vec![0.0; reference.len() * 2],
        rows,
        sigma,
    }
}

/// 1 for the vertices above the reference's nose base (iBUG 33), else 0.
pub fn rigid_weights(reference: &[Vec2]) -> Vec<f32> {
    let lm = crate::model::mesh::IBUG_TO_MEDIAPIPE;
    let Some(base) = reference.get(lm[33] as usize) else {
        return vec![1.0; reference.len()];
    };
    reference
        .iter()
        .map(|p| if p.y < base.y { 1.0 } else { 0.0 })
        .collect()
}

/// The deformation of `mesh` relative to the reference once `pose` is undone: 2V values
/// (`dz`: each vertex's depth offset from the centre).
pub fn deformation(
    reference: &[Vec2],
    dz: &[f32],
    centre: Vec2,
    pose: &HeadPose,
    mesh: &[Vec2],
) -> Vec<f32> {
    mesh.iter()
        .zip(reference)
        .enumerate()
        .flat_map(|(i, (p, r))| {
            let d = pose.invert_with_depth(centre, *p, dz.get(i).copied().unwrap_or(0.0)) - *r;
            [d.x, d.y]
        })
        .collect()
}

/// Exp-Golomb order for values of spread `sigma` in units of `step`.
pub fn golomb_order(sigma: f32, step: f32) -> u8 {
    let r = (sigma / step.max(1e-6)).max(1.0);
    (r.log2() - 0.5).clamp(0.0, 12.0) as u8
}

/// Depth offsets of the reference vertices from their mean.
pub fn depth_offsets(depth: &[f32]) -> Vec<f32> {
    let m = depth.iter().sum::<f32>() / depth.len().max(1) as f32;
    depth.iter().map(|z| z - m).collect()
}

impl MotionCoder {
    /// Trains the deformation basis (uncentred PCA: zero is the reference shape) on the meshes
    /// of `training`, keeping `n` components. With `MotionBasis::ActionUnits` the training
    /// meshes are not used.
    pub fn train(
        reference: Vec<Vec2>,
        depth: &[f32],
        training: &[Vec<Vec2>],
        n: usize,
        step: f32,
        kind: MotionBasis,
    ) -> Self {
        let centre = reference.iter().copied().sum::<Vec2>() / reference.len().max(1) as f32;
        let rigid = rigid_weights(&reference);
        let dz = depth_offsets(depth);
        let basis = match kind {
            MotionBasis::ActionUnits => au_basis(&reference, depth),
            MotionBasis::Pca => {
                let samples: Vec<Vec<f32>> = training
                    .iter()
                    .map(|m| {
                        let pose = HeadPose::fit_weighted(centre, &reference, m, Some(&rigid));
                        deformation(&reference, &dz, centre, &pose, m)
                    })
                    .collect();
                let b = Basis::train(&samples, n, false).unwrap_or(Basis {
                    mean: vec![0.0; reference.len() * 2],
                    rows: Vec::new(),
                    sigma: Vec::new(),
                });
                b.quantized().0
            }
        };
        MotionCoder {
            reference,
            centre,
            pose_step: [0.25, 1.0 / 512.0, 1.0 / 512.0, 1.0 / 256.0],
            basis,
            step,
            rigid,
            kind,
            dz,
        }
    }

    pub fn orders(&self) -> ([u8; POSE], Vec<u8>) {
        // Head motion of a call: ~±10 px, ±5 % scale, ±3° roll, ±10° turns.
        let pose = [
            golomb_order(8.0, self.pose_step[0]),
            golomb_order(8.0, self.pose_step[0]),
            golomb_order(0.03, self.pose_step[1]),
            golomb_order(0.03, self.pose_step[2]),
            golomb_order(0.15, self.pose_step[3]),
            golomb_order(0.15, self.pose_step[3]),
        ];
        let m = self
            .basis
            .sigma
            .iter()
            .map(|&s| golomb_order(s, self.step))
            .collect();
        (pose, m)
    }

    fn pose_of(theta: &[f32]) -> HeadPose {
        HeadPose {
            t: Vec2::new(theta[0], theta[1]),
            ln_s: theta[2],
            angle: theta[3],
            yaw: theta[4],
            pitch: theta[5],
        }
    }

    /// The mesh (image positions and depth) of a pose and real-valued coefficients.
    pub fn decode3(&self, pose: &HeadPose, coeffs: &[f32]) -> Vec<Vec3> {
        let d = self.basis.reconstruct(coeffs);
        let c = self.centre.extend(0.0);
        self.reference
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let p = (*r + Vec2::new(d[2 * i], d[2 * i + 1])).extend(self.dz[i]);
                pose.apply3(c, p)
            })
            .collect()
    }

    /// The image positions of a pose and real-valued coefficients.
    pub fn decode_real(&self, pose: &HeadPose, coeffs: &[f32]) -> Vec<Vec2> {
        self.decode3(pose, coeffs)
            .iter()
            .map(|p| p.truncate())
            .collect()
    }

    /// Real-valued parameters of a tracked mesh: the pose (its turns 0: a flat mesh does not
    /// show them), then the coefficients.
    pub fn estimate(&self, mesh: &[Vec2]) -> Vec<f32> {
        let pose = HeadPose::fit_weighted(self.centre, &self.reference, mesh, Some(&self.rigid));
        let d = deformation(&self.reference, &self.dz, self.centre, &pose, mesh);
        let mut theta = vec![pose.t.x, pose.t.y, pose.ln_s, pose.angle, 0.0, 0.0];
        theta.extend(self.basis.project(&d, self.basis.rows.len()));
        theta
    }

    /// Quantizes real-valued parameters: the pose first; the coefficients then re-projected
    /// under the quantized pose (so they absorb its rounding) and rounded.
    pub fn quantize(&self, theta: &[f32]) -> ([i32; POSE], Vec<i32>) {
        let q = |v: f32, s: f32| (v / s).round().clamp(-1e6, 1e6) as i32;
        let st = self.pose_step;
        let qp = [
            q(theta[0], st[0]),
            q(theta[1], st[0]),
            q(theta[2], st[1]),
            q(theta[3], st[2]),
            q(theta[4], st[3]),
            q(theta[5], st[3]),
        ];
        let mesh = self.decode_real(&Self::pose_of(theta), &theta[POSE..]);
        let d = deformation(
            &self.reference,
            &self.dz,
            self.centre,
            &self.pose(&qp),
            &mesh,
        );
        let c = self
            .basis
            .project(&d, self.basis.rows.len())
            .iter()
            .map(|&v| q(v, self.step))
            .collect();
        (qp, c)
    }

    pub fn pose(&self, q: &[i32; POSE]) -> HeadPose {
        let st = self.pose_step;
        HeadPose {
            t: Vec2::new(q[0] as f32, q[1] as f32) * st[0],
            ln_s: (q[2] as f32 * st[1]).clamp(-3.0, 3.0),
            angle: q[3] as f32 * st[2],
            yaw: (q[4] as f32 * st[3]).clamp(-1.5, 1.5),
            pitch: (q[5] as f32 * st[3]).clamp(-1.5, 1.5),
        }
    }

    /// The mesh a decoder rebuilds from the quantized values (image positions and depth).
    pub fn decode_mesh(&self, pose: &[i32; POSE], coeffs: &[i32]) -> Vec<Vec3> {
        let y: Vec<f32> = coeffs.iter().map(|&c| c as f32 * self.step).collect();
        self.decode3(&self.pose(pose), &y)
    }

    /// The image positions a decoder rebuilds.
    pub fn decode(&self, pose: &[i32; POSE], coeffs: &[i32]) -> Vec<Vec2> {
        self.decode_mesh(pose, coeffs)
            .iter()
            .map(|p| p.truncate())
            .collect()
    }

    /// Real-valued parameters from `theta` (tx, ty, ln s, roll, yaw, pitch, coefficients).
    pub fn mesh_of(&self, theta: &[f32]) -> Vec<Vec2> {
        self.decode_real(&Self::pose_of(theta), &theta[POSE..])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_similarity_is_recovered_and_inverted() {
        let c = Vec2::new(50.0, 40.0);
        let pts: Vec<Vec2> = (0..20)
            .map(|i| Vec2::new((i * 7 % 23) as f32 * 3.0, (i * 5 % 17) as f32 * 4.0))
            .collect();
        let truth = HeadPose {
            t: Vec2::new(3.5, -2.0),
            ln_s: 0.05f32,
            angle: 0.04,
            ..Default::default()
        };
        let moved: Vec<Vec2> = pts.iter().map(|p| truth.apply(c, *p)).collect();
        let fit = HeadPose::fit(c, &pts, &moved);
        assert!((fit.t - truth.t).length() < 1e-3, "{fit:?}");
        assert!((fit.ln_s - truth.ln_s).abs() < 1e-4 && (fit.angle - truth.angle).abs() < 1e-4);
        for (p, q) in pts.iter().zip(&moved) {
            assert!((fit.invert(c, *q) - *p).length() < 1e-3);
        }
    }

    #[test]
    fn a_turned_point_is_found_again_from_its_depth() {
        let c = Vec2::new(100.0, 80.0);
        let pose = HeadPose {
            t: Vec2::new(2.0, -3.0),
            ln_s: 0.1,
            angle: 0.05,
            yaw: 0.3,
            pitch: -0.2,
        };
        for (p, dz) in [
            (Vec2::new(130.0, 60.0), 12.0),
            (Vec2::new(70.0, 120.0), -20.0),
        ] {
            let q = pose.apply3(c.extend(0.0), p.extend(dz)).truncate();
            assert!((pose.invert_with_depth(c, q, dz) - p).length() < 1e-3);
        }
        // A turn moves a point off the centre's depth sideways, not up or down.
        let yaw = HeadPose {
            yaw: 0.2,
            ..Default::default()
        };
        let q = yaw.apply3(Vec3::ZERO, Vec3::new(0.0, 0.0, 10.0));
        assert!(q.x.abs() > 1.0 && q.y.abs() < 1e-5);
    }

    #[test]
    fn a_deformation_in_the_training_span_is_coded_to_the_step() {
        let reference: Vec<Vec2> = (0..40)
            .map(|i| Vec2::new((i % 8) as f32 * 10.0, (i / 8) as f32 * 10.0))
            .collect();
        // One mode: the bottom row moves down (a mouth opening), at varying strength.
        let mode = |a: f32| -> Vec<Vec2> {
            reference
                .iter()
                .map(|p| *p + Vec2::new(0.0, if p.y >= 40.0 { a } else { 0.0 }))
                .collect()
        };
        let training: Vec<Vec<Vec2>> = (0..20).map(|k| mode(k as f32 * 0.5)).collect();
        let depth = vec![0.0; reference.len()];
        let coder = MotionCoder::train(
            reference.clone(),
            &depth,
            &training,
            4,
            0.5,
            MotionBasis::Pca,
        );
        let target = mode(6.3);
        let (pose, c) = coder.quantize(&coder.estimate(&target));
        let back = coder.decode(&pose, &c);
        let rms = (back
            .iter()
            .zip(&target)
            .map(|(a, b)| a.distance_squared(*b))
            .sum::<f32>()
            / target.len() as f32)
            .sqrt();
        assert!(rms < 0.2, "rms {rms}");
    }
}
