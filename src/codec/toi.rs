//! Textures of interest (thesis §5.2–5.3): nine areas placed from the fiducial points of the
//! first-frame (reference) mesh, each normalized to a fixed grid by the piecewise-affine map
//! of eqs. 5.1–5.4, and active-texture detection by the correlation with the reference (eq. 5.5).

use glam::Vec2;

use crate::gpu::kernels::{Kernels, WarpSample};

/// The nine areas, image-left before image-right.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Area {
    Forehead,
    Glabella,
    CrowLeft,
    CrowRight,
    NasoLeft,
    NasoRight,
    Mouth,
    EyeLeft,
    EyeRight,
}

pub const AREAS: [Area; 9] = [
    Area::Forehead,
    Area::Glabella,
    Area::CrowLeft,
    Area::CrowRight,
    Area::NasoLeft,
    Area::NasoRight,
    Area::Mouth,
    Area::EyeLeft,
    Area::EyeRight,
];

impl Area {
    pub fn name(self) -> &'static str {
        match self {
            Area::Forehead => "forehead",
            Area::Glabella => "glabella",
            Area::CrowLeft => "crows-feet L",
            Area::CrowRight => "crows-feet R",
            Area::NasoLeft => "nasolabial L",
            Area::NasoRight => "nasolabial R",
            Area::Mouth => "mouth",
            Area::EyeLeft => "eye L",
            Area::EyeRight => "eye R",
        }
    }

    /// The thesis's normalized size (width, height) at its 550×700 frames.
    pub fn thesis_size(self) -> (u32, u32) {
        match self {
            Area::Forehead => (90, 50),
            Area::Glabella => (30, 30),
            Area::CrowLeft | Area::CrowRight => (40, 40),
            Area::NasoLeft | Area::NasoRight => (40, 80),
            Area::Mouth => (80, 50),
            Area::EyeLeft | Area::EyeRight => (80, 40),
        }
    }

    /// The thesis's correlation thresholds (§5.6: the mean correlation at a visible change over
    /// its five training sequences).
    pub fn threshold(self) -> f32 {
        match self {
            Area::Forehead => 0.8,
            Area::Glabella => 0.85,
            Area::CrowLeft | Area::CrowRight => 0.7,
            Area::NasoLeft | Area::NasoRight => 0.5,
            Area::Mouth => 0.45,
            Area::EyeLeft | Area::EyeRight => 0.35,
        }
    }

    /// The thesis's number of eigen textures.
    pub fn bases(self) -> usize {
        match self {
            Area::Glabella | Area::CrowLeft | Area::CrowRight => 12,
            _ => 25,
        }
    }

    /// The image-left area whose basis an image-right one mirrors (§5.4: the mirrored texture
    /// of one side trains the other), or None for an area with its own basis.
    pub fn mirror_of(self) -> Option<Area> {
        match self {
            Area::CrowRight => Some(Area::CrowLeft),
            Area::NasoRight => Some(Area::NasoLeft),
            Area::EyeRight => Some(Area::EyeLeft),
            _ => None,
        }
    }

    /// Position in `AREAS` (the declaration order).
    pub fn index(self) -> usize {
        self as usize
    }
}

/// An area placed on the reference frame: its image rectangle [x0, y0, x1, y1) and grid.
#[derive(Clone, Debug, PartialEq)]
pub struct Placement {
    pub area: Area,
    pub rect: [f32; 4],
    /// Grid width and height, both even (the 4:1:1 chroma halves them).
    pub size: [u32; 2],
}

impl Placement {
    pub fn texels(&self) -> usize {
        (self.size[0] * self.size[1]) as usize
    }
    /// Length of the eq. 5.6 vector: Y, then U and V at a quarter of the texels each.
    pub fn dim(&self) -> usize {
        self.texels() * 3 / 2
    }
    /// Image pixels the area covers (how much its errors weigh on the frame).
    pub fn pixels(&self) -> f32 {
        (self.rect[2] - self.rect[0]) * (self.rect[3] - self.rect[1])
    }
    /// Where each texel's centre lies on the reference frame, row by row.
    pub fn texel_centres(&self) -> impl Iterator<Item = Vec2> + '_ {
        let [x0, y0, x1, y1] = self.rect;
        let (gw, gh) = (self.size[0], self.size[1]);
        (0..gh).flat_map(move |j| {
            (0..gw).map(move |i| {
                Vec2::new(
                    x0 + (i as f32 + 0.5) * (x1 - x0) / gw as f32,
                    y0 + (j as f32 + 0.5) * (y1 - y0) / gh as f32,
                )
            })
        })
    }
}

fn even(v: f32) -> u32 {
    ((v / 2.0).round() as u32).max(2) * 2
}

/// Places the nine areas from the reference mesh's iBUG points (`p(i)`) and its top edge.
/// The grids take the thesis's sizes, shrunk to the area's own pixel size where the face is
/// smaller than the thesis's (a texel finer than a source pixel adds dimensions, not detail);
/// the two sides of a pair share the larger grid. None when the points are degenerate.
pub fn place(p: &dyn Fn(usize) -> Vec2, mesh_top: f32) -> Option<Vec<Placement>> {
    let d = p(36).distance(p(45));
    if !(d.is_finite() && d > 4.0) {
        return None;
    }
    let brows: Vec<Vec2> = (17..=26).map(p).collect();
    let brow_top = brows.iter().map(|b| b.y).fold(f32::INFINITY, f32::min);
    let brow_l = brows.iter().map(|b| b.x).fold(f32::INFINITY, f32::min);
    let brow_r = brows.iter().map(|b| b.x).fold(f32::NEG_INFINITY, f32::max);
    let bbox = |r: std::ops::RangeInclusive<usize>| {
        r.map(p).fold(
            (Vec2::splat(f32::INFINITY), Vec2::splat(f32::NEG_INFINITY)),
            |(lo, hi), q| (lo.min(q), hi.max(q)),
        )
    };
    let around = |lo: Vec2, hi: Vec2, grow: f32, aspect: f32| {
        // Centred on the organ, `grow` times its width, height = width * aspect (or the
        // organ's height grown alike, if taller).
        let c = (lo + hi) * 0.5;
        let w = (hi.x - lo.x) * grow;
        let h = (w * aspect).max((hi.y - lo.y) * grow);
        [c.x - w / 2.0, c.y - h / 2.0, c.x + w / 2.0, c.y + h / 2.0]
    };
    let (ml, mh) = bbox(48..=67);
    let (el, eh) = bbox(36..=41);
    let (rl, rh) = bbox(42..=47);
    let mut rects = vec![
        (
            Area::Forehead,
            [
                brow_l,
                (brow_top - 0.45 * d).max(mesh_top),
                brow_r,
                brow_top,
            ],
        ),
        (
            Area::Glabella,
            [p(39).x, brow_top, p(42).x, (p(39).y + p(42).y) * 0.5],
        ),
        (
            Area::CrowLeft,
            [p(0).x.max(p(36).x - 0.3 * d), p(17).y, p(36).x, p(29).y],
        ),
        (
            Area::CrowRight,
            [p(45).x, p(26).y, p(16).x.min(p(45).x + 0.3 * d), p(29).y],
        ),
        (
            Area::NasoLeft,
            [
                p(48).x - 0.15 * d,
                p(31).y - 0.12 * d,
                p(31).x + 0.02 * d,
                p(48).y + 0.15 * d,
            ],
        ),
        (
            Area::NasoRight,
            [
                p(35).x - 0.02 * d,
                p(35).y - 0.12 * d,
                p(54).x + 0.15 * d,
                p(54).y + 0.15 * d,
            ],
        ),
        (Area::Mouth, around(ml, mh, 1.3, 50.0 / 80.0)),
        (Area::EyeLeft, around(el, eh, 1.5, 0.5)),
        (Area::EyeRight, around(rl, rh, 1.5, 0.5)),
    ];
    for (_, r) in &mut rects {
        if !(r.iter().all(|v| v.is_finite()) && r[2] - r[0] >= 2.0 && r[3] - r[1] >= 2.0) {
            return None;
        }
    }
    let scale = |a: Area, r: &[f32; 4]| {
        let (tw, th) = a.thesis_size();
        ((r[2] - r[0]) / tw as f32)
            .max((r[3] - r[1]) / th as f32)
            .min(1.0)
    };
    let mut out: Vec<Placement> = rects
        .iter()
        .map(|&(a, r)| {
            let (tw, th) = a.thesis_size();
            let f = scale(a, &r);
            Placement {
                area: a,
                rect: r,
                size: [even(tw as f32 * f), even(th as f32 * f)],
            }
        })
        .collect();
    for a in AREAS {
        if let Some(left) = a.mirror_of() {
            let (i, j) = (a.index(), left.index());
            let size = [
                out[i].size[0].max(out[j].size[0]),
                out[i].size[1].max(out[j].size[1]),
            ];
            out[i].size = size;
            out[j].size = size;
        }
    }
    Some(out)
}

/// The warp table of every texel of `placements` (concatenated in order) on the reference mesh
/// (`vertices`, `triangles`): the containing triangle and barycentric weights, or for a texel
/// outside the mesh the triangle it is least outside of, extended affinely.
pub fn warp_table(
    placements: &[Placement],
    vertices: &[Vec2],
    triangles: &[[u32; 3]],
) -> Vec<WarpSample> {
    let tris: Vec<([u32; 3], [Vec2; 3], f32)> = triangles
        .iter()
        .filter(|t| t.iter().all(|&i| (i as usize) < vertices.len()))
        .filter_map(|t| {
            let q = t.map(|i| vertices[i as usize]);
            let area = (q[1] - q[0]).perp_dot(q[2] - q[0]);
            (area.abs() > 1e-6).then_some((*t, q, area))
        })
        .collect();
    let mut out = Vec::new();
    for q in placements.iter().flat_map(|pl| pl.texel_centres()) {
        let mut best = (f32::NEG_INFINITY, WarpSample::default());
        for (t, v, area) in &tris {
            let w1 = (q - v[0]).perp_dot(v[2] - v[0]) / area;
            let w2 = (v[1] - v[0]).perp_dot(q - v[0]) / area;
            let w0 = 1.0 - w1 - w2;
            let worst = w0.min(w1).min(w2);
            if worst > best.0 {
                best = (
                    worst,
                    WarpSample {
                        v: *t,
                        w: [w0, w1, w2],
                    },
                );
                if worst >= 0.0 {
                    break;
                }
            }
        }
        out.push(best.1);
    }
    out
}

/// Eq. 5.6 vectors of every area from the warped texels (Y, U, V per texel, the table's order):
/// Y of every texel, then U and V averaged over 2×2 texels.
pub fn vectors(placements: &[Placement], yuv: &[[f32; 3]]) -> Vec<Vec<f32>> {
    let mut at = 0;
    placements
        .iter()
        .map(|pl| {
            let (gw, gh) = (pl.size[0] as usize, pl.size[1] as usize);
            let t = &yuv[at..at + gw * gh];
            at += gw * gh;
            let mut v = Vec::with_capacity(pl.dim());
            v.extend(t.iter().map(|p| p[0]));
            for c in [1usize, 2] {
                let at = |i: usize| t[i][c];
                for j in (0..gh).step_by(2) {
                    for i in (0..gw).step_by(2) {
                        let s = at(j * gw + i)
                            + at(j * gw + i + 1)
                            + at((j + 1) * gw + i)
                            + at((j + 1) * gw + i + 1);
                        v.push(s * 0.25);
                    }
                }
            }
            v
        })
        .collect()
}

/// Every area's vectors of one frame: the texels warped from frame k through its vertices.
pub fn extract(
    k: &dyn Kernels,
    placements: &[Placement],
    table: &[WarpSample],
    rgba: &[u8],
    width: u32,
    height: u32,
    vertices: &[[f32; 2]],
) -> Vec<Vec<f32>> {
    vectors(
        placements,
        &k.warp_texture(rgba, width, height, vertices, table),
    )
}

/// The vector of the texture mirrored left-right (each plane flipped).
pub fn mirror(pl: &Placement, x: &[f32]) -> Vec<f32> {
    let (gw, gh) = (pl.size[0] as usize, pl.size[1] as usize);
    let mut out = Vec::with_capacity(x.len());
    let mut flip = |plane: &[f32], w: usize, h: usize| {
        for j in 0..h {
            for i in (0..w).rev() {
                out.push(plane[j * w + i]);
            }
        }
    };
    let n = gw * gh;
    flip(&x[..n], gw, gh);
    flip(&x[n..n + n / 4], gw / 2, gh / 2);
    flip(&x[n + n / 4..], gw / 2, gh / 2);
    out
}

/// Eq. 5.6 back to RGB texels (chroma repeated over its 2×2 texels).
pub fn to_rgb(pl: &Placement, x: &[f32]) -> Vec<[f32; 3]> {
    let (gw, gh) = (pl.size[0] as usize, pl.size[1] as usize);
    let n = gw * gh;
    let mut out = Vec::with_capacity(n);
    for j in 0..gh {
        for i in 0..gw {
            let c = (j / 2) * (gw / 2) + i / 2;
            out.push(crate::gpu::cpu::texture::yuv_to_rgb(
                x[j * gw + i],
                x[n + c],
                x[n + n / 4 + c],
            ));
        }
    }
    out
}

/// Eq. 5.5 on the luminance: the correlation coefficient of two textures of one area (1 for a
/// flat pair, where nothing changed that a correlation could see).
pub fn correlation(pl: &Placement, a: &[f32], b: &[f32]) -> f32 {
    let n = pl.texels();
    let (a, b) = (&a[..n], &b[..n]);
    let inv = 1.0 / n as f64;
    let ma = a.iter().map(|&v| v as f64).sum::<f64>() * inv;
    let mb = b.iter().map(|&v| v as f64).sum::<f64>() * inv;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (x as f64 - ma, y as f64 - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    if saa <= 1e-9 || sbb <= 1e-9 {
        return 1.0;
    }
    (sab / (saa.sqrt() * sbb.sqrt())) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_texel_inside_a_triangle_gets_its_barycentric_weights() {
        let verts = [
            Vec2::new(0.0, 0.0),
            Vec2::new(10.0, 0.0),
            Vec2::new(0.0, 10.0),
        ];
        let pl = Placement {
            area: Area::Glabella,
            rect: [1.0, 1.0, 3.0, 3.0],
            size: [2, 2],
        };
        let t = warp_table(&[pl], &verts, &[[0, 1, 2]]);
        // Texel (0, 0) centre = (1.5, 1.5).
        let p: Vec2 = (0..3).map(|k| verts[t[0].v[k] as usize] * t[0].w[k]).sum();
        assert!((p - Vec2::new(1.5, 1.5)).length() < 1e-5);
        assert!(t[0].w.iter().all(|&w| w >= 0.0));
    }

    #[test]
    fn mirroring_twice_is_the_identity_and_correlation_is_one_for_a_copy() {
        let pl = Placement {
            area: Area::EyeLeft,
            rect: [0.0, 0.0, 8.0, 4.0],
            size: [8, 4],
        };
        let x: Vec<f32> = (0..pl.dim()).map(|i| (i * 7 % 13) as f32).collect();
        assert_eq!(mirror(&pl, &mirror(&pl, &x)), x);
        assert_ne!(mirror(&pl, &x), x);
        assert!((correlation(&pl, &x, &x) - 1.0).abs() < 1e-6);
        let neg: Vec<f32> = x.iter().map(|v| -v).collect();
        assert!((correlation(&pl, &x, &neg) + 1.0).abs() < 1e-6);
    }
}
