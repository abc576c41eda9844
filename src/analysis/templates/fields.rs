//! The image fields the templates read (thesis Fig. 3.12): luminance, inverted saturation,
//! the lip hue and the edge magnitude, cropped to the face once a frame and stacked for
//! `Kernels::score_probes`.

use crate::gpu::{ColorPlanes, FieldStack, Kernels, Plane, Rect};

pub const LUMA: u32 = 0;
pub const INV_SAT: u32 = 1;
pub const HUE: u32 = 2;
pub const EDGE: u32 = 3;

pub struct FaceFields {
    /// The crop in image coordinates; everything below is in crop coordinates: image pixels
    /// relative to the crop's corner, times `scale`.
    pub crop: Rect,
    /// Small faces are resampled up (bilinear) so a template has pixels to work with: at QCIF
    /// an iris is 2 px across.
    pub scale: f32,
    /// Luminance 0..255 (already low-passed by the analysis).
    pub luma: Plane,
    /// Layers LUMA (y / 255), INV_SAT (1 - s), HUE (lip hue, see `lip_hue`), EDGE.
    pub stack: FieldStack,
}

/// `r` of `p` (r must lie inside p).
pub fn crop_plane(p: &Plane, r: &Rect) -> Plane {
    let (w, h) = (r.width().max(0) as u32, r.height().max(0) as u32);
    let mut out = Plane::new(w, h);
    for y in 0..h {
        let src = ((r.top as u32 + y) * p.width + r.left as u32) as usize;
        out.data[(y * w) as usize..((y + 1) * w) as usize]
            .copy_from_slice(&p.data[src..src + w as usize]);
    }
    out
}

/// `crop` of `p` resampled at `scale` pixels per image pixel (bilinear, clamp-to-edge).
fn resample(p: &Plane, crop: &Rect, scale: f32) -> Plane {
    let w = ((crop.width() as f32) * scale).round() as u32;
    let h = ((crop.height() as f32) * scale).round() as u32;
    let mut out = Plane::new(w, h);
    for y in 0..h {
        let sy = crop.top as f32 + y as f32 / scale;
        for x in 0..w {
            let sx = crop.left as f32 + x as f32 / scale;
            let (x0, y0) = (sx.floor(), sy.floor());
            let (fx, fy) = (sx - x0, sy - y0);
            let (x0, y0) = (x0 as i32, y0 as i32);
            let g = |xx: i32, yy: i32| p.get_clamped(xx, yy);
            let top = g(x0, y0) + fx * (g(x0 + 1, y0) - g(x0, y0));
            let bot = g(x0, y0 + 1) + fx * (g(x0 + 1, y0 + 1) - g(x0, y0 + 1));
            out.data[(y * w + x) as usize] = top + fy * (bot - top);
        }
    }
    out
}

/// Hue as the thesis's lip field: the circular distance of the HSV hue from red, scaled to
/// [0, 1] (0 = red). Lips are redder than skin, so "the hue components on the lip regions are
/// usually in small values" (§3.4.3), without the wrap-around at red that raw hue has.
pub fn lip_hue(h: f32) -> f32 {
    let d = h.rem_euclid(1.0);
    2.0 * d.min(1.0 - d)
}

impl FaceFields {
    /// Fields over `crop` (clamped to the frame; None when that leaves nothing).
    pub fn new(k: &dyn Kernels, planes: &ColorPlanes, crop: Rect, scale: f32) -> Option<Self> {
        let crop = crop.clamp_to(planes.y.width, planes.y.height);
        if crop.is_empty() || crop.width() < 8 || crop.height() < 8 {
            return None;
        }
        let scale = scale.clamp(1.0, 4.0);
        let take = |p: Plane| {
            if scale == 1.0 {
                p
            } else {
                let all = Rect::new(0, 0, p.width as i32 - 1, p.height as i32 - 1);
                resample(&p, &all, scale)
            }
        };
        let luma = take(crop_plane(&planes.y, &crop));
        let sat = take(crop_plane(&planes.sat, &crop));
        // The lip-hue transform before any resampling: raw hue wraps at red.
        let mut hue = crop_plane(&planes.hue, &crop);
        for v in &mut hue.data {
            *v = lip_hue(*v);
        }
        let hue = take(hue);
        // Raw hue is noisy pixel to pixel; the other planes were low-passed before.
        let hue = k.gaussian_blur(&hue, 1.0);
        let mut edge = k.sobel_magnitude(&luma);
        // Sobel output is divided by its maximum; rescale so the 98th percentile is 1 and one
        // specular highlight does not flatten every other edge.
        let mut order = edge.data.clone();
        let n98 = (order.len() * 98 / 100).min(order.len() - 1);
        let p98 = *order.select_nth_unstable_by(n98, f32::total_cmp).1;
        if p98 > 0.0 {
            for v in &mut edge.data {
                *v = (*v / p98).min(1.5);
            }
        }
        let y01 = Plane::from_vec(
            luma.width,
            luma.height,
            luma.data.iter().map(|v| v / 255.0).collect(),
        );
        let inv_sat = Plane::from_vec(
            sat.width,
            sat.height,
            sat.data.iter().map(|v| 1.0 - v).collect(),
        );
        let stack = FieldStack::from_planes(&[&y01, &inv_sat, &hue, &edge])?;
        Some(Self {
            crop,
            scale,
            luma,
            stack,
        })
    }

    pub fn width(&self) -> u32 {
        self.stack.width
    }
    pub fn height(&self) -> u32 {
        self.stack.height
    }
    pub fn bounds(&self) -> (u32, u32) {
        (self.stack.width, self.stack.height)
    }
    pub fn at(&self, layer: u32, x: f32, y: f32) -> f32 {
        self.stack.sample(layer, x, y)
    }
    /// Image -> crop coordinates.
    pub fn to_crop(&self, x: f32, y: f32) -> (f32, f32) {
        (
            (x - self.crop.left as f32) * self.scale,
            (y - self.crop.top as f32) * self.scale,
        )
    }
    /// Crop -> image coordinates.
    pub fn to_image(&self, x: f32, y: f32) -> (f32, f32) {
        (
            x / self.scale + self.crop.left as f32,
            y / self.scale + self.crop.top as f32,
        )
    }
    /// An image rectangle in crop coordinates (the bounding box of its scaled corners).
    pub fn rect_to_crop(&self, r: Rect) -> Rect {
        let (l, t) = self.to_crop(r.left as f32, r.top as f32);
        let (rr, b) = self.to_crop(r.right as f32, r.bottom as f32);
        Rect::new(
            l.floor() as i32,
            t.floor() as i32,
            rr.ceil() as i32,
            b.ceil() as i32,
        )
    }

    /// The field resampled on a local grid (1 px spacing): `out[j][i]` at local
    /// (u0 + i, v0 + j). For projections along a tilted face's axes.
    pub fn grid(
        &self,
        layer: u32,
        frame: &super::geom::Frame,
        (u0, u1): (f32, f32),
        (v0, v1): (f32, f32),
    ) -> Vec<Vec<f32>> {
        let nu = (u1 - u0).max(0.0).round() as usize + 1;
        let nv = (v1 - v0).max(0.0).round() as usize + 1;
        (0..nv)
            .map(|j| {
                (0..nu)
                    .map(|i| {
                        let (x, y) = frame.to_image(u0 + i as f32, v0 + j as f32);
                        self.at(layer, x, y)
                    })
                    .collect()
            })
            .collect()
    }
}

/// [1 2 1] / 4 smoothing of a profile (ends replicated).
pub fn smooth(p: &[f32]) -> Vec<f32> {
    let n = p.len();
    (0..n)
        .map(|i| {
            let a = p[i.saturating_sub(1)];
            let c = p[(i + 1).min(n - 1)];
            0.25 * a + 0.5 * p[i] + 0.25 * c
        })
        .collect()
}

/// Central difference of a profile (0 at the ends).
pub fn derivative(p: &[f32]) -> Vec<f32> {
    let n = p.len();
    (0..n)
        .map(|i| {
            if i == 0 || i + 1 >= n {
                0.0
            } else {
                0.5 * (p[i + 1] - p[i - 1])
            }
        })
        .collect()
}

/// "The two most significant opposite gradients" of a profile (§3.4.2–3.4.3): indices
/// i < j maximising `-d[i] + d[j]` (a fall then a rise: a dark band) with `j - i >= min_gap`.
pub fn opposite_gradients(d: &[f32], min_gap: usize) -> Option<(usize, usize)> {
    let n = d.len();
    if n < min_gap + 2 {
        return None;
    }
    // Best fall at or before each index, for an O(n) scan.
    let mut best_fall = vec![(f32::NEG_INFINITY, 0usize); n];
    for i in 0..n {
        let here = (-d[i], i);
        best_fall[i] = if i > 0 && best_fall[i - 1].0 >= here.0 {
            best_fall[i - 1]
        } else {
            here
        };
    }
    let mut best: Option<(f32, usize, usize)> = None;
    for j in min_gap..n {
        let (f, i) = best_fall[j - min_gap];
        let s = f + d[j];
        if best.is_none_or(|b| s > b.0) {
            best = Some((s, i, j));
        }
    }
    best.filter(|b| b.0 > 0.0).map(|b| (b.1, b.2))
}
