//! Fitting the person's model to a frame (thesis ch. 4): the global adaptation from the four
//! eye corners and the two nostril centres (§4.2), then the local adaptation (§4.3): the feature
//! vertices placed on the template curves, and the other vertices by the spring mesh, coarse
//! (dynamic mesh, `Kernels::relax_dm`) then fine (energy-oriented mesh: the thesis's sequential
//! largest-force order in `eom`, or graph-coloured parallel sweeps in `Kernels::relax_eom`).

pub mod eom;
pub mod global;

use std::collections::BTreeMap;
use std::time::Instant;

use glam::{Vec2, Vec3};

use super::displacement;
use super::individual::FaceModel;
use super::mesh::Region;
use crate::gpu::cpu::relax;
use crate::gpu::{ColourSets, DmParams, EomParams, Kernels, Plane, Rect, SpringMesh};
pub use global::Pose;

/// Thesis Fig. 4.5's constants: m = gamma = 1.2, k1 = 1, k2 = 9, the EOM stopped when the
/// largest force is under 0.05. The Euler step is ours (the thesis gives none): 0.1 is well
/// inside explicit Euler's stability limit for these stiffnesses. The DM's stop is ours too: the
/// thesis's "v and a under 60" is in units it does not state, and at this step it stops after
/// the first step (the coarse pass would do nothing); under 1 px per unit time the coarse pass
/// brings the large movement near and the EOM finishes (`facecall synth --dm-threshold` to
/// compare).
pub const DM: DmParams = DmParams {
    mass: 1.2,
    damping: 1.2,
    k1: 1.0,
    k2: 9.0,
    dt: 0.1,
    v_threshold: 1.0,
    a_threshold: 1.0,
    max_steps: 3000,
};

pub const EOM: EomParams = EomParams {
    k1: 1.0,
    k2: 9.0,
    force_threshold: 0.05,
    max_step: 1.0,
    max_rounds: 400,
};

/// Our addition to the thesis's mesh: every node tied to where the rigid head (the global pose)
/// puts it by a zero-length spring, as skin is to the skull in Terzopoulos & Waters' layered
/// face (the thesis's [70]). Without it the springs spread a feature's motion over the whole
/// face (a mouth opening drags the nose); with it the motion dies out over a few springs.
/// 0 gives the thesis's mesh (`facecall synth --anchor 0`).
pub const ANCHOR: f32 = 0.0;

/// The nose alone tied to the rigid head: it is cartilage on bone and moves with the skull,
/// and it has too little texture to hold the energy-oriented mesh, whose many small moves
/// otherwise drift it frame after frame (`facecall synth --nose-anchor 0`: the thesis's mesh).
pub const NOSE_ANCHOR: f32 = 0.2;

/// How the fine pass orders its moves.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EomOrder {
    /// The thesis: always the free node with the largest force that can move (CPU).
    Sequential,
    /// One graph colour at a time, all its nodes at once (the GPU kernel, or its CPU twin).
    Coloured,
}

/// Where the feature vertices go this frame.
pub enum Targets<'a> {
    /// The template points (iBUG-68 index -> image position): the contour vertices are placed
    /// on the curves through them, the outline follows the global pose.
    Points(&'a BTreeMap<u32, (f32, f32)>),
    /// Known positions of every fixed vertex (a synthetic sequence, thesis Experiment II).
    Known(&'a [Vec2]),
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct AdaptStats {
    pub dm_steps: u32,
    pub eom_rounds: u32,
    pub eom_moves: u32,
    /// Total spring energy after the global pose, the coarse and the fine pass.
    pub energy: [f32; 3],
    pub global_ms: f32,
    pub dm_ms: f32,
    pub eom_ms: f32,
}

/// See `Adapter::prepare`.
pub struct Prepared {
    pub pose: Pose,
    pub global: Vec<Vec2>,
    pub mesh: SpringMesh,
}

/// One frame's adaptation: the pose and every stage's vertex positions in the image.
#[derive(Clone, Debug)]
pub struct AdaptedMesh {
    pub pose: Pose,
    pub global: Vec<Vec2>,
    pub coarse: Vec<Vec2>,
    pub fine: Vec<Vec2>,
    /// The adapted mesh: the fine positions with the pose's depth.
    pub vertices: Vec<Vec3>,
    pub stats: AdaptStats,
}

impl AdaptedMesh {
    /// iBUG-68 index -> the landmark vertex's position.
    pub fn mesh_points(&self, model: &FaceModel) -> BTreeMap<u32, (f32, f32)> {
        model
            .mesh
            .landmarks
            .iter()
            .enumerate()
            .filter_map(|(i, &v)| {
                let p = self.fine.get(v as usize)?;
                Some((i as u32, (p.x, p.y)))
            })
            .collect()
    }
}

pub struct Adapter {
    pub model: FaceModel,
    pub dm: DmParams,
    pub eom: EomParams,
    pub order: EomOrder,
    /// Stiffness of each node's tie to the rigid head (`SpringMesh::anchor_stiffness`).
    pub anchor: f32,
    /// Added to the nose's nodes (`NOSE_ANCHOR`).
    pub nose_anchor: f32,
    fixed: Vec<bool>,
    colours: Vec<u32>,
    fractions: Vec<Vec<(usize, usize, f32)>>,
    /// d_i of eq. 4.7 in model units (scaled by the pose each frame).
    feature_distance: Vec<f32>,
    /// Eqs. 2.5–2.7 from the fixed vertices to the free ones, on the neutral shape.
    spread: displacement::Plan,
    /// The springs in CSR order (`SpringMesh::offsets`, `neighbours`): the topology's, the same
    /// every frame.
    offsets: Vec<u32>,
    springs: Vec<u32>,
    /// The free nodes by colour for the usual fixed set (a frame missing a template regroups).
    sets: ColourSets,
}

impl Adapter {
    pub fn new(model: FaceModel, order: EomOrder) -> Self {
        let mesh = &model.mesh;
        let fixed = mesh.fixed_mask();
        let colours = mesh.colouring();
        let fractions = mesh
            .contours
            .iter()
            // Arc fractions on the person's neutral shape.
            .map(|c| mesh.contour_fractions(c, &model.positions))
            .collect();
        let features: Vec<Vec2> = (0..mesh.len())
            .filter(|&i| fixed[i])
            .map(|i| model.positions[i].truncate())
            .collect();
        let feature_distance = model
            .positions
            .iter()
            .enumerate()
            .map(|(i, p)| {
                if fixed[i] {
                    0.0
                } else {
                    features
                        .iter()
                        .map(|f| f.distance(p.truncate()))
                        .fold(f32::INFINITY, f32::min)
                }
            })
            .collect();
        let flat: Vec<Vec2> = model.positions.iter().map(|p| p.truncate()).collect();
        let spread = displacement::Plan::new(&flat, &fixed);
        let mut offsets = Vec::with_capacity(mesh.len() + 1);
        offsets.push(0);
        let mut springs = Vec::new();
        for nb in &mesh.neighbours {
            springs.extend_from_slice(nb);
            offsets.push(springs.len() as u32);
        }
        let fixed_u32: Vec<u32> = fixed.iter().map(|&f| f as u32).collect();
        let sets = colour_sets(&colours, &fixed_u32);
        Self {
            spread,
            offsets,
            springs,
            sets,
            model,
            dm: DM,
            eom: EOM,
            order,
            anchor: ANCHOR,
            nose_anchor: NOSE_ANCHOR,
            fixed,
            colours,
            fractions,
            feature_distance,
        }
    }

    pub fn fixed(&self) -> &[bool] {
        &self.fixed
    }

    /// The global pose's six points (eye corners 36, 39, 42, 45; the nostril centres as the
    /// midpoints of iBUG 31–32 and 34–35, which bracket each nostril), on the model and through
    /// `image`. Where the frame lacks some nose-base points, the centre of those it has (or 33)
    /// stands for both, on the model and in the image alike. None without the eye corners.
    fn anchors(&self, image: &dyn Fn(usize) -> Option<Vec2>) -> Option<([Vec2; 6], [Vec2; 6])> {
        let model =
            |i: usize| self.model.positions[self.model.mesh.landmarks[i] as usize].truncate();
        let eyes = [36, 39, 42, 45];
        let mut m = [Vec2::ZERO; 6];
        let mut im = [Vec2::ZERO; 6];
        for (k, &i) in eyes.iter().enumerate() {
            m[k] = model(i);
            im[k] = image(i)?;
        }
        let nose = [31, 32, 34, 35];
        if let (Some(a), Some(b), Some(c), Some(d)) = (image(31), image(32), image(34), image(35)) {
            m[4] = (model(31) + model(32)) * 0.5;
            m[5] = (model(34) + model(35)) * 0.5;
            im[4] = (a + b) * 0.5;
            im[5] = (c + d) * 0.5;
            return Some((m, im));
        }
        let have: Vec<usize> = nose
            .iter()
            .copied()
            .filter(|&i| image(i).is_some())
            .collect();
        let have = if have.is_empty() { vec![33] } else { have };
        let mean = |f: &dyn Fn(usize) -> Option<Vec2>| -> Option<Vec2> {
            let mut sum = Vec2::ZERO;
            for &i in &have {
                sum += f(i)?;
            }
            Some(sum / have.len() as f32)
        };
        let (mc, ic) = (mean(&|i| Some(model(i)))?, mean(image)?);
        m[4] = mc;
        m[5] = mc;
        im[4] = ic;
        im[5] = ic;
        Some((m, im))
    }

    /// Adapts the model to a frame whose luminance is `luma`. None when the targets lack the
    /// global pose's six points.
    pub fn adapt(&self, k: &dyn Kernels, luma: &Plane, targets: Targets) -> Option<AdaptedMesh> {
        self.track(k, luma, targets, None)
    }

    /// `adapt` starting the free nodes from the previous frame's local deformation (its fine
    /// positions relative to its pose, carried into this frame's pose), so a tracked face needs
    /// only the frame-to-frame change relaxed.
    pub fn track(
        &self,
        k: &dyn Kernels,
        luma: &Plane,
        targets: Targets,
        prev: Option<&AdaptedMesh>,
    ) -> Option<AdaptedMesh> {
        let t0 = Instant::now();
        let Prepared { pose, global, mesh } = self.prepare(k, luma, targets, prev)?;
        let global_ms = t0.elapsed().as_secs_f32() * 1e3;
        let e0 = relax::total_energy(&mesh, &mesh.positions, self.dm.k1, self.dm.k2);
        let t1 = Instant::now();
        let coarse = k.relax_dm(&mesh, &self.dm);
        let t2 = Instant::now();
        let e1 = relax::total_energy(&mesh, &coarse.positions, self.dm.k1, self.dm.k2);
        let fine = match self.order {
            EomOrder::Sequential => eom::sequential(&mesh, &coarse.positions, &self.eom),
            EomOrder::Coloured => {
                let regrouped;
                let sets = if mesh
                    .fixed
                    .iter()
                    .zip(&self.fixed)
                    .all(|(&a, &b)| (a != 0) == b)
                {
                    &self.sets
                } else {
                    regrouped = colour_sets(&self.colours, &mesh.fixed);
                    &regrouped
                };
                k.relax_eom(&mesh, &coarse.positions, sets, &self.eom)
            }
        };
        let t3 = Instant::now();
        let e2 = relax::total_energy(&mesh, &fine.positions, self.eom.k1, self.eom.k2);
        let to_vec = |v: &[[f32; 2]]| v.iter().map(|p| Vec2::new(p[0], p[1])).collect::<Vec<_>>();
        let fine_v = to_vec(&fine.positions);
        let vertices = fine_v
            .iter()
            .zip(&self.model.positions)
            .map(|(p, m)| Vec3::new(p.x, p.y, pose.project(*m).z))
            .collect();
        Some(AdaptedMesh {
            pose,
            global,
            coarse: to_vec(&coarse.positions),
            fine: fine_v,
            vertices,
            stats: AdaptStats {
                dm_steps: coarse.iterations,
                eom_rounds: fine.iterations,
                eom_moves: fine.moves,
                energy: [e0, e1, e2],
                global_ms,
                dm_ms: (t2 - t1).as_secs_f32() * 1e3,
                eom_ms: (t3 - t2).as_secs_f32() * 1e3,
            },
        })
    }

    /// The global pose, each node's rigid position and the spring system ready to relax (the
    /// fixed nodes at their targets, the free ones carried by eqs. 2.5–2.7): what `track`
    /// relaxes, and what the benches time the relaxations on.
    pub fn prepare(
        &self,
        k: &dyn Kernels,
        luma: &Plane,
        targets: Targets,
        prev: Option<&AdaptedMesh>,
    ) -> Option<Prepared> {
        let lm = &self.model.mesh.landmarks;
        let (model_anchor, image_anchor) = match &targets {
            Targets::Points(pts) => {
                self.anchors(&|i| pts.get(&(i as u32)).map(|&(x, y)| Vec2::new(x, y)))?
            }
            Targets::Known(v) => self.anchors(&|i| v.get(lm[i] as usize).copied())?,
        };
        let pose = global::estimate(&model_anchor, &image_anchor)?;
        let global: Vec<Vec2> = self
            .model
            .positions
            .iter()
            .map(|&p| pose.project(p).truncate())
            .collect();
        let n = global.len();
        // The fixed nodes' targets: the outline from the pose, the contours from the targets.
        let mut start = match prev.filter(|p| p.fine.len() == n) {
            Some(p) => {
                let (ds, dc) = (pose.angle - p.pose.angle).sin_cos();
                let ratio = Vec2::new(pose.sx / p.pose.sx, pose.sy / p.pose.sy);
                global
                    .iter()
                    .zip(p.fine.iter().zip(&p.global))
                    .map(|(g, (f, pg))| {
                        let d = (*f - *pg) * ratio;
                        *g + Vec2::new(dc * d.x - ds * d.y, ds * d.x + dc * d.y)
                    })
                    .collect()
            }
            None => global.clone(),
        };
        let mut fixed = self.fixed.clone();
        let mut target = global.clone();
        match &targets {
            Targets::Known(v) => {
                for i in 0..n {
                    if fixed[i] {
                        target[i] = *v.get(i)?;
                    }
                }
            }
            Targets::Points(pts) => {
                for (c, fr) in self.model.mesh.contours.iter().zip(&self.fractions) {
                    let curve: Option<Vec<Vec2>> = c
                        .ibug
                        .iter()
                        .map(|&i| pts.get(&(i as u32)).map(|&(x, y)| Vec2::new(x, y)))
                        .collect();
                    match curve {
                        Some(curve) => {
                            for (&v, &(lo, hi, t)) in c.vertices.iter().zip(fr) {
                                target[v as usize] = on_curve(&c.ibug, &curve, lo, hi, t);
                            }
                        }
                        // A template the frame lacks leaves its vertices to the springs.
                        None => {
                            for &v in &c.vertices {
                                fixed[v as usize] = false;
                            }
                        }
                    }
                }
                for &v in &self.model.mesh.oval {
                    fixed[v as usize] = true;
                }
            }
        }
        // The free nodes start where the fixed ones' change (since the pose, or since the
        // previous frame) carries them by eqs. 2.5–2.7, so the springs refine instead of
        // dragging nodes across the image's edges (the EOM will not cross them).
        if fixed == self.fixed {
            let mut dv = vec![Vec2::ZERO; n];
            for i in 0..n {
                if fixed[i] {
                    dv[i] = target[i] - start[i];
                    start[i] = target[i];
                }
            }
            self.spread.apply(&mut dv);
            for i in 0..n {
                if !fixed[i] {
                    start[i] += dv[i];
                }
            }
        } else {
            for i in 0..n {
                if fixed[i] {
                    start[i] = target[i];
                }
            }
        }
        let mesh = self.spring_mesh(k, luma, &pose, &global, &start, &fixed)?;
        Some(Prepared { pose, global, mesh })
    }

    /// The spring system of this frame: natural lengths from the person's neutral shape under
    /// the pose, the gradient image of a crop around the mesh, fixed nodes at their targets and
    /// free ones at the pose's positions.
    pub fn spring_mesh(
        &self,
        k: &dyn Kernels,
        luma: &Plane,
        pose: &Pose,
        global: &[Vec2],
        start: &[Vec2],
        fixed: &[bool],
    ) -> Option<SpringMesh> {
        let (lo, hi) = start.iter().chain(global).fold(
            (Vec2::splat(f32::INFINITY), Vec2::splat(f32::NEG_INFINITY)),
            |(lo, hi), p| (lo.min(*p), hi.max(*p)),
        );
        if !lo.is_finite() || !hi.is_finite() || luma.width == 0 || luma.height == 0 {
            return None;
        }
        let margin = 4.0;
        let x0 = (lo.x - margin).floor().clamp(0.0, luma.width as f32 - 1.0) as u32;
        let y0 = (lo.y - margin).floor().clamp(0.0, luma.height as f32 - 1.0) as u32;
        let x1 = (hi.x + margin).ceil().clamp(0.0, luma.width as f32 - 1.0) as u32;
        let y1 = (hi.y + margin).ceil().clamp(0.0, luma.height as f32 - 1.0) as u32;
        let crop = crate::analysis::templates::fields::crop_plane(
            luma,
            &Rect::new(x0 as i32, y0 as i32, x1 as i32, y1 as i32),
        );
        let field = k.for_crops().sobel_magnitude(&crop);
        let rest = (0..self.offsets.len() - 1)
            .flat_map(|i| {
                let nb = &self.springs[self.offsets[i] as usize..self.offsets[i + 1] as usize];
                nb.iter()
                    .map(move |&j| global[i].distance(global[j as usize]))
            })
            .collect();
        let scale = 0.5 * (pose.sx + pose.sy);
        Some(SpringMesh {
            positions: start.iter().map(|p| [p.x, p.y]).collect(),
            fixed: fixed.iter().map(|&f| f as u32).collect(),
            offsets: self.offsets.clone(),
            neighbours: self.springs.clone(),
            rest,
            feature_distance: self.feature_distance.iter().map(|d| d * scale).collect(),
            field,
            field_origin: [x0 as f32, y0 as f32],
            anchors: global.iter().map(|p| [p.x, p.y]).collect(),
            anchor_stiffness: (0..global.len())
                .map(|i| {
                    let nose = self.model.mesh.regions.get(i) == Some(&Region::Nose);
                    self.anchor + if nose { self.nose_anchor } else { 0.0 }
                })
                .collect(),
        })
    }
}

/// The free nodes grouped by colour.
pub fn colour_sets(colours: &[u32], fixed: &[u32]) -> ColourSets {
    let count = colours.iter().copied().max().map_or(0, |m| m + 1);
    let mut offsets = vec![0u32];
    let mut order = Vec::new();
    for c in 0..count {
        order.extend(
            (0..colours.len() as u32)
                .filter(|&i| colours[i as usize] == c && fixed[i as usize] == 0),
        );
        offsets.push(order.len() as u32);
    }
    ColourSets { offsets, order }
}

/// The point at fraction `t` between iBUG points `lo` and `hi` of a curve through `points`
/// (in `ibug` order): a Catmull–Rom segment, so vertices between two measured points follow
/// the parabola's bend instead of its chord.
fn on_curve(ibug: &[usize], points: &[Vec2], lo: usize, hi: usize, t: f32) -> Vec2 {
    let Some(a) = ibug.iter().position(|&i| i == lo) else {
        return points[0];
    };
    let b = ibug.iter().position(|&i| i == hi).unwrap_or(a);
    let p1 = points[a];
    let p2 = points[b];
    if a == b {
        return p1;
    }
    let p0 = if a > 0 { points[a - 1] } else { p1 * 2.0 - p2 };
    let p3 = if b + 1 < points.len() {
        points[b + 1]
    } else {
        p2 * 2.0 - p1
    };
    let (t2, t3) = (t * t, t * t * t);
    0.5 * ((2.0 * p1)
        + (p2 - p0) * t
        + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t2
        + (3.0 * p1 - p0 - 3.0 * p2 + p3) * t3)
}
