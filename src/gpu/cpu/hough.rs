//! Twin of `shaders/hough.wgsl`: the gradient-based Hough transform for circles (thesis §3.4.1,
//! after Kimme et al.). Every pixel of the window whose 3x3 Sobel gradient magnitude reaches
//! the threshold votes, for each radius, once: at the point `r` pixels *against* its gradient
//! (a dark disc on a brighter surround, like an iris, has gradients pointing outwards).

use crate::gpu::types::{Plane, Rect};

/// Radii `r_min + i * r_step`, `i < count`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HoughRadii {
    pub r_min: f32,
    pub r_step: f32,
    pub count: u32,
}

impl HoughRadii {
    pub fn radius(&self, i: u32) -> f32 {
        self.r_min + i as f32 * self.r_step
    }
}

/// 3x3 Sobel (gx, gy) at (x, y), clamp-to-edge, unnormalised.
#[inline]
pub fn sobel_at(p: &Plane, x: i32, y: i32) -> (f32, f32) {
    let g = |dx: i32, dy: i32| p.get_clamped(x + dx, y + dy);
    let gx = (g(1, -1) + 2.0 * g(1, 0) + g(1, 1)) - (g(-1, -1) + 2.0 * g(-1, 0) + g(-1, 1));
    let gy = (g(-1, 1) + 2.0 * g(0, 1) + g(1, 1)) - (g(-1, -1) + 2.0 * g(0, -1) + g(1, -1));
    (gx, gy)
}

/// The vote accumulator over the (image-clamped) window: `acc[(i * wh + y) * ww + x]` counts
/// the votes for a circle of radius `radii.radius(i)` centred at window pixel (x, y).
/// Votes landing outside the window are dropped. Empty for an empty window.
pub fn hough_circles(p: &Plane, window: Rect, radii: HoughRadii, grad_threshold: f32) -> Vec<u32> {
    let r = window.clamp_to(p.width, p.height);
    if r.is_empty() || p.data.len() != (p.width * p.height) as usize || radii.count == 0 {
        return Vec::new();
    }
    let (ww, wh) = (r.width(), r.height());
    let mut acc = vec![0u32; (ww * wh) as usize * radii.count as usize];
    for y in r.top..=r.bottom {
        for x in r.left..=r.right {
            let (gx, gy) = sobel_at(p, x, y);
            let mag = (gx * gx + gy * gy).sqrt();
            if mag < grad_threshold || mag <= 0.0 {
                continue;
            }
            let (dx, dy) = (gx / mag, gy / mag);
            for i in 0..radii.count {
                let rad = radii.radius(i);
                let cx = (x as f32 - rad * dx + 0.5).floor() as i32;
                let cy = (y as f32 - rad * dy + 0.5).floor() as i32;
                if cx < r.left || cx > r.right || cy < r.top || cy > r.bottom {
                    continue;
                }
                acc[((i as i32 * wh + (cy - r.top)) * ww + (cx - r.left)) as usize] += 1;
            }
        }
    }
    acc
}
