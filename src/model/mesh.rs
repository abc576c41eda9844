//! The generic face mesh (`assets/face_model/`, MediaPipe's canonical face model, Apache-2.0),
//! refined around the eyes and the mouth, with the map from the template curves and iBUG-68
//! points to its feature vertices, its spring graph and the regions of thesis Table 4.1.
//!
//! Model coordinates are MediaPipe's: centimetre-ish units, x towards the image's right (the
//! subject's left), y up, z towards the camera.

use std::collections::HashMap;

use anyhow::{bail, Result};
use glam::{Vec2, Vec3};

const GENERIC_OBJ: &str = include_str!("../../assets/face_model/canonical_face_model.obj");

/// Table 4.1's regions. `Other` is what belongs to none (the face outline, the nose bridge's
/// sides towards the ears); it counts in the whole face only.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Region {
    EyeLeft,
    EyeRight,
    BrowLeft,
    BrowRight,
    Nose,
    Mouth,
    Forehead,
    Cheek,
    Other,
}

impl Region {
    pub const TABLE: [Region; 8] = [
        Region::EyeLeft,
        Region::EyeRight,
        Region::BrowLeft,
        Region::BrowRight,
        Region::Nose,
        Region::Mouth,
        Region::Forehead,
        Region::Cheek,
    ];

    pub fn label(self) -> &'static str {
        match self {
            Region::EyeLeft => "eye (l)",
            Region::EyeRight => "eye (r)",
            Region::BrowLeft => "eyebrow (l)",
            Region::BrowRight => "eyebrow (r)",
            Region::Nose => "nose",
            Region::Mouth => "mouth",
            Region::Forehead => "forehead",
            Region::Cheek => "cheek",
            Region::Other => "other",
        }
    }
}

/// A template curve of the feature shapes and the mesh vertices along it, in order. The iBUG
/// points of `ibug` sit on `vertices` (each one of them); the vertices between two of them are
/// placed on the fitted curve by their arc-length fraction on the generic model.
#[derive(Clone, Debug)]
pub struct Contour {
    pub name: &'static str,
    pub vertices: Vec<u32>,
    /// iBUG-68 indices in curve order, all of them in `vertices`; the first and last are the
    /// curve's ends.
    pub ibug: Vec<usize>,
}

// The point-to-vertex tables are the analysis's (it reports named points from the net's
// vertices); the model's landmarks are the same vertices.
pub use crate::analysis::mediapipe::{FIDUCIAL_TO_MEDIAPIPE, IBUG_TO_MEDIAPIPE};

/// The template curves in MediaPipe vertices (before refinement inserts midpoints).
fn generic_contours() -> Vec<Contour> {
    let c = |name, v: &[u32], ibug: &[usize]| Contour {
        name,
        vertices: v.to_vec(),
        ibug: ibug.to_vec(),
    };
    vec![
        c(
            "upper lid (l)",
            &[33, 246, 161, 160, 159, 158, 157, 173, 133],
            &[36, 37, 38, 39],
        ),
        c(
            "lower lid (l)",
            &[133, 155, 154, 153, 145, 144, 163, 7, 33],
            &[39, 40, 41, 36],
        ),
        c(
            "upper lid (r)",
            &[362, 398, 384, 385, 386, 387, 388, 466, 263],
            &[42, 43, 44, 45],
        ),
        c(
            "lower lid (r)",
            &[263, 249, 390, 373, 374, 380, 381, 382, 362],
            &[45, 46, 47, 42],
        ),
        c("brow (l)", &[70, 63, 105, 66, 107], &[17, 18, 19, 20, 21]),
        c(
            "brow (r)",
            &[336, 296, 334, 293, 300],
            &[22, 23, 24, 25, 26],
        ),
        c("nose base", &[98, 97, 2, 326, 327], &[31, 32, 33, 34, 35]),
        c(
            "outer upper lip",
            &[61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291],
            &[48, 49, 50, 51, 52, 53, 54],
        ),
        c(
            "outer lower lip",
            &[291, 375, 321, 405, 314, 17, 84, 181, 91, 146, 61],
            &[54, 55, 56, 57, 58, 59, 48],
        ),
        c(
            "inner upper lip",
            &[78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308],
            &[60, 61, 62, 63, 64],
        ),
        c(
            "inner lower lip",
            &[308, 324, 318, 402, 317, 14, 87, 178, 88, 95, 78],
            &[64, 65, 66, 67, 60],
        ),
        c(
            "chin",
            &[
                172, 136, 150, 149, 176, 148, 152, 377, 400, 378, 379, 365, 397,
            ],
            &[4, 5, 6, 7, 8, 9, 10, 11, 12],
        ),
    ]
}

/// The mesh: positions, texture coordinates, triangles, and what adaptation needs of it.
#[derive(Clone, Debug)]
pub struct FaceMesh {
    pub positions: Vec<Vec3>,
    pub uvs: Vec<Vec2>,
    pub triangles: Vec<[u32; 3]>,
    /// Spring graph: the unique triangle edges, `a < b`.
    pub edges: Vec<[u32; 2]>,
    /// `neighbours[i]`: the vertices joined to i by an edge.
    pub neighbours: Vec<Vec<u32>>,
    /// The face outline (the mesh's one boundary loop), in order.
    pub oval: Vec<u32>,
    pub contours: Vec<Contour>,
    /// Vertex of each iBUG-68 point.
    pub landmarks: [u32; 68],
    pub regions: Vec<Region>,
    /// `(min(a,b), max(a,b)) -> midpoint vertex` of the edges the refinement split, so other
    /// vertex lists (contours, outline) can follow it.
    pub splits: HashMap<(u32, u32), u32>,
}

impl FaceMesh {
    /// The shipped generic model, refined once around the eyes and the mouth.
    pub fn generic() -> Self {
        // Built once: the decoder and the setup parser ask for it per stream.
        static GENERIC: std::sync::OnceLock<FaceMesh> = std::sync::OnceLock::new();
        GENERIC
            .get_or_init(|| {
                // The embedded asset is fixed at build time; tests/model.rs checks it parses,
                // so a failure here is a build defect, not bad input.
                let base = Self::from_obj(GENERIC_OBJ).expect("embedded generic face model parses");
                base.refined()
            })
            .clone()
    }

    /// Parses a MediaPipe-indexed OBJ (see `obj::parse`).
    pub fn from_obj(text: &str) -> Result<Self> {
        let obj = super::obj::parse(text)?;
        if obj.corners.len() % 3 != 0 {
            bail!("face model OBJ: only triangles are supported");
        }
        let n = obj.positions.len();
        if n < 468 {
            bail!("face model has {n} vertices, the MediaPipe topology needs 468");
        }
        let uvs = obj.vertex_uvs();
        let triangles = obj.triangles();
        let positions = obj.positions;
        if triangles.iter().flatten().any(|&i| i as usize >= n) {
            bail!("face model OBJ indexes a vertex it does not have");
        }
        let mut mesh = Self {
            positions,
            uvs,
            triangles,
            edges: Vec::new(),
            neighbours: Vec::new(),
            oval: Vec::new(),
            contours: generic_contours(),
            landmarks: IBUG_TO_MEDIAPIPE,
            regions: Vec::new(),
            splits: HashMap::new(),
        };
        mesh.rebuild()?;
        Ok(mesh)
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Edges, neighbours, outline and regions from the triangles and positions.
    fn rebuild(&mut self) -> Result<()> {
        let n = self.positions.len();
        let mut count: HashMap<(u32, u32), u32> = HashMap::new();
        for t in &self.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *count.entry((a.min(b), a.max(b))).or_insert(0) += 1;
            }
        }
        let mut edges: Vec<[u32; 2]> = count.keys().map(|&(a, b)| [a, b]).collect();
        edges.sort_unstable();
        let mut neighbours = vec![Vec::new(); n];
        for &[a, b] in &edges {
            neighbours[a as usize].push(b);
            neighbours[b as usize].push(a);
        }
        // The outline: the boundary edges (used by one triangle) chained into a loop.
        let mut next: HashMap<u32, Vec<u32>> = HashMap::new();
        for (&(a, b), &c) in &count {
            if c == 1 {
                next.entry(a).or_default().push(b);
                next.entry(b).or_default().push(a);
            }
        }
        let Some(&start) = next.keys().min() else {
            bail!("face model has no outline");
        };
        let mut oval = vec![start];
        let (mut prev, mut cur) = (u32::MAX, start);
        while let Some(&nx) = next.get(&cur).and_then(|v| {
            v.iter()
                .find(|&&x| x != prev && (x != start || oval.len() > 2))
        }) {
            if nx == start {
                break;
            }
            oval.push(nx);
            prev = cur;
            cur = nx;
            if oval.len() > n {
                bail!("face model outline does not close");
            }
        }
        self.edges = edges;
        self.neighbours = neighbours;
        self.oval = oval;
        self.regions = self.classify();
        Ok(())
    }

    fn lm(&self, i: usize) -> Vec3 {
        self.positions[self.landmarks[i] as usize]
    }

    /// Regions by position relative to the landmarks, in order of precedence: eyes, brows,
    /// nose, mouth, forehead, cheeks.
    fn classify(&self) -> Vec<Region> {
        let eye_l = (self.lm(36) + self.lm(39)) * 0.5;
        let eye_r = (self.lm(42) + self.lm(45)) * 0.5;
        let eye_w = self.lm(39).distance(self.lm(36));
        let brow_y = (self.lm(19).y + self.lm(24).y) * 0.5;
        let mouth_c = (self.lm(48) + self.lm(54)) * 0.5;
        let mouth_w = self.lm(54).distance(self.lm(48));
        let nose_top = (eye_l.y + brow_y) * 0.5;
        let nose_bottom = self.lm(33).y;
        let nose_half = self.lm(35).x - self.lm(33).x;
        let ellipse = |p: Vec3, c: Vec3, a: f32, b: f32| {
            let d = (p - c).truncate() / Vec2::new(a, b);
            d.length_squared() <= 1.0
        };
        let outline: std::collections::HashSet<u32> = self.oval.iter().copied().collect();
        self.positions
            .iter()
            .enumerate()
            .map(|(i, &p)| {
                if outline.contains(&(i as u32)) {
                    Region::Other
                } else if ellipse(p, eye_l, 0.85 * eye_w, 0.5 * eye_w) {
                    Region::EyeLeft
                } else if ellipse(p, eye_r, 0.85 * eye_w, 0.5 * eye_w) {
                    Region::EyeRight
                } else if p.y > eye_l.y
                    && p.y <= brow_y + 0.3 * eye_w
                    && (p.x - eye_l.x).abs() < 1.0 * eye_w
                {
                    Region::BrowLeft
                } else if p.y > eye_r.y
                    && p.y <= brow_y + 0.3 * eye_w
                    && (p.x - eye_r.x).abs() < 1.0 * eye_w
                {
                    Region::BrowRight
                } else if p.y <= nose_top
                    && p.y >= nose_bottom - 0.1 * eye_w
                    && p.x.abs() <= 1.15 * nose_half
                {
                    Region::Nose
                } else if ellipse(p, mouth_c, 0.75 * mouth_w, 0.5 * mouth_w) {
                    Region::Mouth
                } else if p.y > brow_y + 0.3 * eye_w {
                    Region::Forehead
                } else if p.y < eye_l.y && p.y > mouth_c.y - 0.5 * mouth_w {
                    Region::Cheek
                } else {
                    Region::Other
                }
            })
            .collect()
    }

    /// One red-green refinement of the triangles in the eye and mouth regions (each split in
    /// four at its edge midpoints, their neighbours in two or three so the mesh stays
    /// conforming): the thesis's model is densest there (~190 vertices an eye, ~310 the mouth).
    pub fn refined(&self) -> Self {
        let dense = |r: Region| matches!(r, Region::EyeLeft | Region::EyeRight | Region::Mouth);
        let mut out = self.clone();
        // The triangles spanning an eye or the mouth opening (all corners on its rim) stay
        // whole: a vertex inside an opening would be neither skin nor feature (it has no true
        // position once the eye closes or the mouth opens).
        let rims: Vec<std::collections::HashSet<u32>> = [
            ["upper lid (l)", "lower lid (l)"],
            ["upper lid (r)", "lower lid (r)"],
            ["inner upper lip", "inner lower lip"],
        ]
        .iter()
        .map(|names| {
            self.contours
                .iter()
                .filter(|c| names.contains(&c.name))
                .flat_map(|c| c.vertices.iter().copied())
                .collect()
        })
        .collect();
        let in_opening = |t: &[u32; 3]| rims.iter().any(|r| t.iter().all(|v| r.contains(v)));
        let mut mark: Vec<bool> = self
            .triangles
            .iter()
            .map(|t| {
                !in_opening(t)
                    && t.iter()
                        .filter(|&&v| dense(self.regions[v as usize]))
                        .count()
                        >= 2
            })
            .collect();
        // Green triangles with all three edges split become red; repeat to closure.
        let key = |a: u32, b: u32| (a.min(b), a.max(b));
        loop {
            let mut split: std::collections::HashSet<(u32, u32)> = Default::default();
            for (t, &m) in self.triangles.iter().zip(&mark) {
                if m {
                    for k in 0..3 {
                        split.insert(key(t[k], t[(k + 1) % 3]));
                    }
                }
            }
            let mut changed = false;
            for (t, m) in self.triangles.iter().zip(mark.iter_mut()) {
                if !*m
                    && !in_opening(t)
                    && (0..3).all(|k| split.contains(&key(t[k], t[(k + 1) % 3])))
                {
                    *m = true;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
        let mid = |out: &mut Self, a: u32, b: u32| -> u32 {
            let k = key(a, b);
            if let Some(&m) = out.splits.get(&k) {
                return m;
            }
            let m = out.positions.len() as u32;
            out.positions
                .push((out.positions[a as usize] + out.positions[b as usize]) * 0.5);
            out.uvs
                .push((out.uvs[a as usize] + out.uvs[b as usize]) * 0.5);
            out.splits.insert(k, m);
            m
        };
        for (t, &m) in self.triangles.iter().zip(&mark) {
            if m {
                for k in 0..3 {
                    mid(&mut out, t[k], t[(k + 1) % 3]);
                }
            }
        }
        let mut tris = Vec::with_capacity(self.triangles.len() * 2);
        for t in &self.triangles {
            let ms: Vec<Option<u32>> = (0..3)
                .map(|k| out.splits.get(&key(t[k], t[(k + 1) % 3])).copied())
                .collect();
            match ms.iter().filter(|m| m.is_some()).count() {
                0 => tris.push(*t),
                3 => {
                    let (a, b, c) = (t[0], t[1], t[2]);
                    let (ab, bc, ca) = (ms[0].unwrap_or(a), ms[1].unwrap_or(b), ms[2].unwrap_or(c));
                    tris.extend([[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]);
                }
                1 => {
                    let k = ms.iter().position(|m| m.is_some()).unwrap_or(0);
                    let (a, b, c) = (t[k], t[(k + 1) % 3], t[(k + 2) % 3]);
                    let m = ms[k].unwrap_or(a);
                    tris.extend([[a, m, c], [m, b, c]]);
                }
                _ => {
                    // Two split edges: the unsplit one is k; cut the quad along its shorter
                    // diagonal.
                    let k = ms.iter().position(|m| m.is_none()).unwrap_or(0);
                    let (a, b, c) = (t[k], t[(k + 1) % 3], t[(k + 2) % 3]);
                    let mbc = ms[(k + 1) % 3].unwrap_or(b);
                    let mca = ms[(k + 2) % 3].unwrap_or(c);
                    tris.push([mbc, c, mca]);
                    let p = |v: u32| out.positions[v as usize];
                    if p(a).distance(p(mbc)) < p(b).distance(p(mca)) {
                        tris.extend([[a, b, mbc], [a, mbc, mca]]);
                    } else {
                        tris.extend([[a, b, mca], [b, mbc, mca]]);
                    }
                }
            }
        }
        out.triangles = tris;
        let splits = out.splits.clone();
        let follow = |list: &[u32], closed: bool| -> Vec<u32> {
            let mut v = Vec::with_capacity(list.len() * 2);
            for (i, &a) in list.iter().enumerate() {
                v.push(a);
                let b = if i + 1 < list.len() {
                    list[i + 1]
                } else if closed {
                    list[0]
                } else {
                    break;
                };
                if let Some(&m) = splits.get(&key(a, b)) {
                    v.push(m);
                }
            }
            v
        };
        for c in &mut out.contours {
            c.vertices = follow(&c.vertices, false);
        }
        // Regions were classified on the coarse mesh; `rebuild` re-classifies every vertex.
        if out.rebuild().is_err() {
            return self.clone();
        }
        out
    }

    /// Vertices that adaptation places directly (on the template curves) plus the outline:
    /// the spring mesh's fixed nodes (thesis §4.3.2).
    pub fn fixed_mask(&self) -> Vec<bool> {
        let mut fixed = vec![false; self.len()];
        for c in &self.contours {
            for &v in &c.vertices {
                fixed[v as usize] = true;
            }
        }
        for &v in &self.oval {
            fixed[v as usize] = true;
        }
        fixed
    }

    /// Greedy graph colouring: no two neighbours share a colour, so one colour's nodes can move
    /// at once without reading each other's moving positions.
    pub fn colouring(&self) -> Vec<u32> {
        let n = self.len();
        let mut colour = vec![u32::MAX; n];
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&i| std::cmp::Reverse(self.neighbours[i].len()));
        for i in order {
            let used: Vec<u32> = self.neighbours[i]
                .iter()
                .map(|&j| colour[j as usize])
                .collect();
            colour[i] = (0..).find(|c| !used.contains(c)).unwrap_or(0);
        }
        colour
    }

    /// Per contour vertex, its arc-length fraction between the two iBUG points around it
    /// (`(lo, hi, t)`: iBUG indices and 0..1), measured on `shape` (this topology's vertices:
    /// the generic positions or a person's).
    pub fn contour_fractions(&self, c: &Contour, shape: &[Vec3]) -> Vec<(usize, usize, f32)> {
        let p = |v: u32| shape[v as usize].truncate();
        let anchors: Vec<usize> = c
            .ibug
            .iter()
            .filter_map(|&k| c.vertices.iter().position(|&v| v == self.landmarks[k]))
            .collect();
        let mut arc = vec![0f32; c.vertices.len()];
        for i in 1..c.vertices.len() {
            arc[i] = arc[i - 1] + p(c.vertices[i]).distance(p(c.vertices[i - 1]));
        }
        (0..c.vertices.len())
            .map(|i| {
                let seg = anchors.windows(2).position(|w| i >= w[0] && i <= w[1]);
                match seg {
                    Some(s) => {
                        let (a, b) = (anchors[s], anchors[s + 1]);
                        let t = if arc[b] > arc[a] {
                            (arc[i] - arc[a]) / (arc[b] - arc[a])
                        } else {
                            0.0
                        };
                        (c.ibug[s], c.ibug[s + 1], t)
                    }
                    None => (c.ibug[0], c.ibug[0], 0.0),
                }
            })
            .collect()
    }

    pub fn region_count(&self, r: Region) -> usize {
        self.regions.iter().filter(|&&x| x == r).count()
    }
}
