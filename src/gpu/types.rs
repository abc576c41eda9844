//! Plain data shared by the WGSL kernels and their CPU twins (vello-style: one layout, two
//! implementations). Everything here is row-major, `width * height` long, pixel centres at
//! integer coordinates.

/// A single-channel float image.
#[derive(Clone, Debug, PartialEq)]
pub struct Plane {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl Plane {
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            data: vec![0.0; (width as usize) * (height as usize)],
        }
    }
    pub fn from_vec(width: u32, height: u32, data: Vec<f32>) -> Self {
        assert_eq!(
            data.len(),
            (width as usize) * (height as usize),
            "plane size mismatch"
        );
        Self {
            width,
            height,
            data,
        }
    }
    #[inline]
    pub fn get(&self, x: u32, y: u32) -> f32 {
        self.data[(y * self.width + x) as usize]
    }
    /// Clamp-to-edge read with signed coordinates.
    #[inline]
    pub fn get_clamped(&self, x: i32, y: i32) -> f32 {
        let x = x.clamp(0, self.width as i32 - 1) as u32;
        let y = y.clamp(0, self.height as i32 - 1) as u32;
        self.get(x, y)
    }
}

/// A binary image: every byte is 0 or 1.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mask {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl Mask {
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            data: vec![0; (width as usize) * (height as usize)],
        }
    }
    #[inline]
    pub fn get(&self, x: u32, y: u32) -> bool {
        self.data[(y * self.width + x) as usize] != 0
    }
    #[inline]
    pub fn set(&mut self, x: u32, y: u32, v: bool) {
        self.data[(y * self.width + x) as usize] = v as u8;
    }
    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&v| v != 0).count()
    }
}

/// Inclusive pixel rectangle `[left, top, right, bottom]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct Rect {
    pub left: i32,
    pub top: i32,
    pub right: i32,
    pub bottom: i32,
}

impl Rect {
    pub fn new(left: i32, top: i32, right: i32, bottom: i32) -> Self {
        Self {
            left,
            top,
            right,
            bottom,
        }
    }
    pub fn width(&self) -> i32 {
        self.right - self.left + 1
    }
    pub fn height(&self) -> i32 {
        self.bottom - self.top + 1
    }
    pub fn is_empty(&self) -> bool {
        self.right < self.left || self.bottom < self.top
    }
    pub fn contains(&self, x: f32, y: f32) -> bool {
        x >= self.left as f32
            && x <= self.right as f32
            && y >= self.top as f32
            && y <= self.bottom as f32
    }
    /// Intersect with the image `[0, w-1] x [0, h-1]`.
    pub fn clamp_to(&self, w: u32, h: u32) -> Rect {
        Rect {
            left: self.left.max(0),
            top: self.top.max(0),
            right: self.right.min(w as i32 - 1),
            bottom: self.bottom.min(h as i32 - 1),
        }
    }
    pub fn to_array(&self) -> [i32; 4] {
        [self.left, self.top, self.right, self.bottom]
    }
}

/// The five colour planes of §3.3/§3.4. Y, U, V are BT.601 full-range in 0..255
/// (U, V centred on 128); hue in [0, 1) (0 = red, as HSV), saturation in [0, 1] (HSV: (max-min)/max,
/// 0 where max = 0).
#[derive(Clone, Debug, PartialEq)]
pub struct ColorPlanes {
    pub y: Plane,
    pub u: Plane,
    pub v: Plane,
    pub hue: Plane,
    pub sat: Plane,
}

/// Camera rotation between the previous and current frame for background compensation
/// (thesis eqs. 3.5–3.6). Image coordinates in the equations are relative to the principal
/// point (cx, cy), x right, y down; `f` in pixels; angles in radians.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct CameraMotion {
    pub f: f32,
    pub theta: f32,
    pub alpha: f32,
    pub gamma: f32,
    pub cx: f32,
    pub cy: f32,
}

/// One connected component.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Blob {
    /// The component's label: the smallest linear pixel index (y * width + x) in it.
    pub label: u32,
    pub area: u32,
    /// Centroid (eqs. 3.11–3.12).
    pub cx: f32,
    pub cy: f32,
    pub bbox: Rect,
}

/// Labelled image: `labels[i] == u32::MAX` for background, else the component's label.
/// `blobs` sorted by label.
#[derive(Clone, Debug, PartialEq)]
pub struct Components {
    pub width: u32,
    pub height: u32,
    pub labels: Vec<u32>,
    pub blobs: Vec<Blob>,
}

impl Components {
    /// The pixels of one component as a mask.
    pub fn mask_of(&self, label: u32) -> Mask {
        Mask {
            width: self.width,
            height: self.height,
            data: self.labels.iter().map(|&l| (l == label) as u8).collect(),
        }
    }
}

pub const NO_LABEL: u32 = u32::MAX;

/// Image fields a template energy samples: `layers` planes of `width * height`, stacked
/// (layer-major). Used by `Kernels::score_probes`.
#[derive(Clone, Debug, PartialEq)]
pub struct FieldStack {
    pub width: u32,
    pub height: u32,
    pub layers: u32,
    pub data: Vec<f32>,
}

impl FieldStack {
    /// Stacks same-sized planes; None when they differ in size or there are none.
    pub fn from_planes(planes: &[&Plane]) -> Option<Self> {
        let first = planes.first()?;
        if planes
            .iter()
            .any(|p| p.width != first.width || p.height != first.height)
        {
            return None;
        }
        let mut data = Vec::with_capacity(first.data.len() * planes.len());
        for p in planes {
            data.extend_from_slice(&p.data);
        }
        Some(Self {
            width: first.width,
            height: first.height,
            layers: planes.len() as u32,
            data,
        })
    }

    /// Bilinear sample of one layer at sub-pixel (x, y), clamp-to-edge. The GPU twin
    /// (`probes.wgsl`) does the same arithmetic in the same order.
    #[inline]
    pub fn sample(&self, layer: u32, x: f32, y: f32) -> f32 {
        let (w, h) = (self.width as i32, self.height as i32);
        let xc = x.clamp(0.0, (w - 1) as f32);
        let yc = y.clamp(0.0, (h - 1) as f32);
        let x0 = xc.floor();
        let y0 = yc.floor();
        let fx = xc - x0;
        let fy = yc - y0;
        let (x0, y0) = (x0 as i32, y0 as i32);
        let x1 = (x0 + 1).min(w - 1);
        let y1 = (y0 + 1).min(h - 1);
        let base = (layer as usize) * (w as usize) * (h as usize);
        let at = |xx: i32, yy: i32| self.data[base + (yy * w + xx) as usize];
        let top = at(x0, y0) + fx * (at(x1, y0) - at(x0, y0));
        let bottom = at(x0, y1) + fx * (at(x1, y1) - at(x0, y1));
        top + fy * (bottom - top)
    }
}

/// One sample of a template energy: a sub-pixel position, the field layer to read and the
/// accumulator (region or boundary of the template) it adds to.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Probe {
    pub x: f32,
    pub y: f32,
    pub layer: u32,
    pub slot: u32,
}

/// The samples of many candidate parameter vectors, scored in one call: candidate `c` owns
/// `probes[starts[c]..starts[c + 1]]`; each probe adds to one of `slots` accumulators.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ProbeBatch {
    pub slots: u32,
    pub probes: Vec<Probe>,
    pub starts: Vec<u32>,
}

/// At most this many accumulators per candidate (the GPU kernel keeps them in registers).
pub const MAX_SLOTS: u32 = 8;

impl ProbeBatch {
    pub fn new(slots: u32) -> Self {
        assert!(slots > 0 && slots <= MAX_SLOTS, "1..=8 slots");
        Self {
            slots,
            probes: Vec::new(),
            starts: vec![0],
        }
    }
    pub fn candidates(&self) -> usize {
        self.starts.len().saturating_sub(1)
    }
    #[inline]
    pub fn push(&mut self, x: f32, y: f32, layer: u32, slot: u32) {
        debug_assert!(slot < self.slots);
        self.probes.push(Probe { x, y, layer, slot });
    }
    /// Closes the current candidate (the probes pushed since the last call).
    pub fn end_candidate(&mut self) {
        self.starts.push(self.probes.len() as u32);
    }
}

/// What a slot accumulated: sample count, sum and sum of squares of the sampled values.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SlotSum {
    pub n: f32,
    pub sum: f32,
    pub sum_sq: f32,
}

impl SlotSum {
    pub fn mean(&self) -> f32 {
        if self.n > 0.0 {
            self.sum / self.n
        } else {
            0.0
        }
    }
    /// Standard deviation (population).
    pub fn std(&self) -> f32 {
        if self.n > 0.0 {
            let m = self.sum / self.n;
            (self.sum_sq / self.n - m * m).max(0.0).sqrt()
        } else {
            0.0
        }
    }
}

/// A spring mesh over an image (thesis §4.3): nodes in image pixels, springs in CSR order, the
/// normalised gradient image the stiffness reads (eqs. 4.6–4.7), sampled at sub-pixel positions
/// by the two-triangle split of each pixel square (eqs. 4.8–4.11).
#[derive(Clone, Debug, PartialEq)]
pub struct SpringMesh {
    /// Node positions (x, y) in the image.
    pub positions: Vec<[f32; 2]>,
    /// 1 for a fixed node (feature vertex, face outline), 0 for a free one.
    pub fixed: Vec<u32>,
    /// `neighbours[offsets[i]..offsets[i + 1]]` are node i's springs; `offsets.len() == n + 1`.
    pub offsets: Vec<u32>,
    pub neighbours: Vec<u32>,
    /// Natural length of each directed spring, same order as `neighbours`.
    pub rest: Vec<f32>,
    /// d_i of eq. 4.7: distance from node i to the nearest feature vertex (0 on them).
    pub feature_distance: Vec<f32>,
    /// Sobel magnitude normalised to [0, 1] over the field (eq. 4.6's I).
    pub field: Plane,
    /// Image position of the field's pixel (0, 0) (the field is a crop around the face).
    pub field_origin: [f32; 2],
    /// Where each node's skin sits on the rigid head (the global pose's position), and per
    /// node the stiffness of the spring tying it there (0: the thesis's mesh, springs between
    /// nodes only).
    pub anchors: Vec<[f32; 2]>,
    pub anchor_stiffness: Vec<f32>,
}

impl SpringMesh {
    pub fn len(&self) -> usize {
        self.positions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }
    /// Lengths agree, indices are in range and the field is non-empty: what both kernels need.
    pub fn is_consistent(&self) -> bool {
        let n = self.positions.len();
        self.fixed.len() == n
            && self.feature_distance.len() == n
            && self.offsets.len() == n + 1
            && self.offsets.windows(2).all(|w| w[0] <= w[1])
            && self
                .offsets
                .last()
                .is_some_and(|&e| e as usize == self.neighbours.len())
            && self.rest.len() == self.neighbours.len()
            && self.anchors.len() == n
            && self.anchor_stiffness.len() == n
            && self
                .anchor_stiffness
                .iter()
                .all(|k| k.is_finite() && *k >= 0.0)
            && self.neighbours.iter().all(|&j| (j as usize) < n)
            && self.field.width > 0
            && self.field.height > 0
            && self.field.data.len() == (self.field.width * self.field.height) as usize
    }
}

/// Coarse adaptation, the dynamic mesh (eqs. 4.1–4.5, explicit Euler).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DmParams {
    pub mass: f32,
    pub damping: f32,
    /// k1 (minimum stiffness) and k2 (k1 + k2 the maximum), eq. 4.6.
    pub k1: f32,
    pub k2: f32,
    pub dt: f32,
    /// Stop when every node's |v| and |a| are below these.
    pub v_threshold: f32,
    pub a_threshold: f32,
    pub max_steps: u32,
}

/// Fine adaptation, the energy-oriented mesh (eqs. 4.12–4.13 and the two move conditions).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EomParams {
    pub k1: f32,
    pub k2: f32,
    /// Stop when the largest nodal force is below this (the thesis stops at 0.05).
    pub force_threshold: f32,
    /// At most one pixel a move (the thesis's triangle domain).
    pub max_step: f32,
    /// Colour sweeps of the parallel version; moves (in units of node count) of the sequential.
    pub max_rounds: u32,
}

/// What a relaxation did.
#[derive(Clone, Debug, PartialEq)]
pub struct Relaxed {
    pub positions: Vec<[f32; 2]>,
    /// Euler steps (DM), colour sweeps (parallel EOM) or single-node moves (sequential EOM).
    pub iterations: u32,
    pub moves: u32,
}
