//! Global adaptation (thesis §4.2): rotation about z from the eye line, x scale from the
//! eye-to-eye distance, y scale from the eyes-to-nostrils distance, z scale their mean, and the
//! translation that puts the model's eye centre on the measured one.

use glam::{Vec2, Vec3};

/// Model (x right, y up, z towards the camera) to image (x right, y down, z towards the camera).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Pose {
    /// Rotation about the viewing axis, radians, image convention (clockwise on screen).
    pub angle: f32,
    pub sx: f32,
    pub sy: f32,
    pub sz: f32,
    /// Image position of the model's eye centre.
    pub tx: f32,
    pub ty: f32,
    /// The model's eye centre (what the translation aligns).
    pub centre: [f32; 3],
}

impl Pose {
    pub fn project(&self, p: Vec3) -> Vec3 {
        let c = Vec3::from_array(self.centre);
        let d = p - c;
        let (x, y) = (d.x * self.sx, -d.y * self.sy);
        let (s, co) = self.angle.sin_cos();
        Vec3::new(
            self.tx + co * x - s * y,
            self.ty + s * x + co * y,
            d.z * self.sz,
        )
    }

    /// The inverse of `project` for an image point with model depth `z` (enrollment).
    pub fn unproject(&self, p: Vec2, z: f32) -> Vec3 {
        let (s, co) = self.angle.sin_cos();
        let (dx, dy) = (p.x - self.tx, p.y - self.ty);
        let (x, y) = (co * dx + s * dy, -s * dx + co * dy);
        Vec3::from_array(self.centre)
            + Vec3::new(x / self.sx, -y / self.sy, 0.0)
            + Vec3::new(0.0, 0.0, z - self.centre[2])
    }
}

/// `model` and `image`: eye corners 36, 39, 42, 45 and the two nostril centres. None when the
/// points are degenerate (coincident eyes, nostrils on the eye line).
pub fn estimate(model: &[Vec2; 6], image: &[Vec2; 6]) -> Option<Pose> {
    let eyes = |p: &[Vec2; 6]| ((p[0] + p[1]) * 0.5, (p[2] + p[3]) * 0.5);
    let (ml, mr) = eyes(model);
    let (il, ir) = eyes(image);
    let m_eye_d = ml.distance(mr);
    let i_eye_d = il.distance(ir);
    let angle = (ir.y - il.y).atan2(ir.x - il.x);
    let m_centre = (ml + mr) * 0.5;
    let i_centre = (il + ir) * 0.5;
    let m_nose = (model[4] + model[5]) * 0.5;
    let i_nose = (image[4] + image[5]) * 0.5;
    // The eyes-to-nostrils distance across the eye line (after removing the roll).
    let m_drop = m_centre.y - m_nose.y;
    let (s, c) = angle.sin_cos();
    let d = i_nose - i_centre;
    let i_drop = -s * d.x + c * d.y;
    let sx = i_eye_d / m_eye_d;
    let sy = i_drop / m_drop;
    if !(sx.is_finite() && sy.is_finite() && sx > 1e-3 && sy > 1e-3) {
        return None;
    }
    Some(Pose {
        angle,
        sx,
        sy,
        sz: 0.5 * (sx + sy),
        tx: i_centre.x,
        ty: i_centre.y,
        centre: [m_centre.x, m_centre.y, 0.0],
    })
}
