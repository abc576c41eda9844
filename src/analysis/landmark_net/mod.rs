//! Learned face-mesh landmarks beside the thesis's templates: MediaPipe's face-mesh regressor
//! (Kartynnik et al. 2019, Apache-2.0, `assets/face_landmark/`) run by our own interpreter
//! (`gpu::cpu::net`) or its WGSL twin, wherever `Kernels::run_net` routes it. It regresses the 468 vertices of the canonical mesh facecall's face model is
//! built on, from a 192×192 crop rotated upright; tracking crops each frame from the previous
//! frame's points, as MediaPipe does, and starts from the Viola–Jones head box.
//!
//! Why it exists: the hand-made template energies of §3.4 reach an NME of 0.14 on the shared
//! clips (issue 3's note), four times the bar, and their failures (the mouth placed on the nose,
//! the chin 30 px high) are what the codec's quality then pays for. `--landmarks templates`
//! keeps the thesis's path measurable.

pub mod iris;

use crate::gpu::cpu::net::{self, Graph};
use crate::gpu::{Kernels, Rect};
use anyhow::{Context, Result};
use std::borrow::Cow;
use std::sync::OnceLock;

/// Input side of the network.
pub const INPUT: usize = 192;
pub const VERTICES: usize = 468;
/// MediaPipe's crop: the points' box (or the detection's) times 1.5, squared on its long side,
/// rotated so the outer eye corners (vertices 33 and 263) lie level.
const ROI_SCALE: f32 = 1.5;
const EYE_R: usize = 33;
const EYE_L: usize = 263;
/// A Viola–Jones box is tighter than MediaPipe's detection box (brows to mouth, not to chin).
const BOX_SCALE: f32 = 1.6;
/// Face-presence probability under which the fit is dropped.
pub const MIN_PRESENCE: f32 = 0.5;
/// Frames the tracked crop is kept without a face in it, tried again each frame, before the
/// tracker gives up (and the head box must restart it).
const GRACE_FRAMES: u32 = 2;

/// Where each iBUG-68 point sits relative to its MediaPipe vertex (`analysis::mediapipe::IBUG_TO_MEDIAPIPE`),
/// in the eye frame: x along the outer-eye-corner line, y across it (down), in units of that
/// distance. The two schemes annotate differently (iBUG's brow points sit lower and further
/// out, its nose-base ends further in, its chin lower), the same way on every face.
///
/// Measured, not guessed: the median over the ten single-face shared clips of each clip's mean
/// offset from the reference points (`tools/ibug_offsets.py`). Fitted on nine clips and scored on
/// the tenth, in turn, the NME over the points goes 0.0440 -> 0.0352; no clip got worse.
#[rustfmt::skip]
pub const IBUG_OFFSETS: [[f32; 2]; 68] = [
    [-0.037, 0.220], [-0.022, 0.060], [0.004, 0.085], [-0.033, -0.083],
    [-0.038, -0.034], [-0.001, 0.026], [-0.035, 0.005], [-0.059, 0.014],
    [-0.000, 0.036], [0.061, 0.019], [0.035, 0.023], [-0.007, 0.045],
    [0.032, -0.031], [0.037, -0.081], [-0.003, 0.086], [0.015, 0.053],
    [0.024, 0.211], [0.003, 0.042], [0.024, 0.019], [0.056, 0.009],
    [0.061, 0.018], [0.037, 0.063], [-0.036, 0.059], [-0.061, 0.015],
    [-0.048, 0.000], [-0.014, 0.005], [0.003, 0.034], [-0.000, 0.039],
    [0.002, -0.004], [0.009, -0.028], [0.005, 0.015], [0.034, -0.005],
    [0.006, 0.000], [0.001, 0.025], [0.001, -0.002], [-0.044, -0.011],
    [0.031, 0.026], [0.041, 0.013], [0.015, 0.022], [-0.015, 0.018],
    [-0.001, 0.012], [0.018, 0.014], [0.015, 0.013], [-0.008, 0.012],
    [-0.036, -0.001], [-0.033, 0.015], [-0.016, 0.010], [0.006, 0.008],
    [0.000, 0.016], [-0.005, 0.026], [0.012, 0.015], [0.004, 0.023],
    [-0.006, 0.017], [0.012, 0.030], [-0.001, 0.011], [-0.042, 0.041],
    [-0.007, 0.013], [-0.004, 0.015], [0.000, 0.013], [0.035, 0.039],
    [0.006, 0.022], [-0.014, 0.007], [-0.003, 0.012], [0.014, 0.008],
    [-0.009, 0.017], [0.008, 0.012], [-0.002, 0.020], [-0.012, 0.011],
];

/// The iBUG-68 points of a fitted mesh: each MediaPipe vertex moved by its `IBUG_OFFSETS`.
pub fn ibug_points(v: &[[f32; 3]]) -> Vec<(f32, f32)> {
    let (a, b) = (v[EYE_R], v[EYE_L]);
    let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
    crate::analysis::mediapipe::IBUG_TO_MEDIAPIPE
        .iter()
        .zip(IBUG_OFFSETS)
        .map(|(&m, [u, w])| {
            let p = v[m as usize];
            // (ex, ey) is the frame's x axis times the unit; (-ey, ex) its y axis (down).
            (p[0] + u * ex - w * ey, p[1] + u * ey + w * ex)
        })
        .collect()
}

/// The bounding box [x0, y0, x1, y1] of some points.
pub fn bounds(p: impl Iterator<Item = (f32, f32)>) -> [f32; 4] {
    p.fold([f32::MAX, f32::MAX, f32::MIN, f32::MIN], |b, (x, y)| {
        [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)]
    })
}

/// A square crop of the image: centre, side and the rotation of its x axis (radians).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Roi {
    pub cx: f32,
    pub cy: f32,
    pub size: f32,
    pub angle: f32,
}

impl Roi {
    /// From a head box (and the detector's in-plane angle).
    pub fn from_box(r: &Rect, angle: f32) -> Roi {
        Roi {
            cx: 0.5 * (r.left + r.right) as f32,
            cy: 0.5 * (r.top + r.bottom) as f32,
            size: BOX_SCALE * r.width().max(r.height()) as f32,
            angle,
        }
    }

    /// From a frame's fitted vertices, for the next frame.
    pub fn from_points(p: &[[f32; 3]]) -> Roi {
        let [x0, y0, x1, y1] = bounds(p.iter().map(|q| (q[0], q[1])));
        let (a, b) = (p[EYE_R], p[EYE_L]);
        Roi {
            cx: 0.5 * (x0 + x1),
            cy: 0.5 * (y0 + y1),
            size: ROI_SCALE * (x1 - x0).max(y1 - y0),
            angle: (b[1] - a[1]).atan2(b[0] - a[0]),
        }
    }

    /// Crop coordinates (0..INPUT, pixel k spanning [k, k+1)) to image coordinates (pixel
    /// centres at whole numbers, as every point facecall reports).
    fn to_image(self, u: f32, v: f32) -> (f32, f32) {
        let s = self.size / INPUT as f32;
        let (lx, ly) = ((u - 0.5 * INPUT as f32) * s, (v - 0.5 * INPUT as f32) * s);
        let (sin, cos) = self.angle.sin_cos();
        (self.cx + cos * lx - sin * ly, self.cy + sin * lx + cos * ly)
    }
}

/// One frame's fit: the 468 vertices in image pixels (z in pixels, towards the camera
/// negative as in MediaPipe) and the face-presence probability.
#[derive(Clone, Debug)]
pub struct MeshFit {
    pub vertices: Vec<[f32; 3]>,
    pub presence: f32,
    pub roi: Roi,
    /// The irises (image left, right) as [x, y, r], when the Hough found them (`iris`).
    pub irises: [Option<[f32; 3]>; 2],
}

pub struct FaceMeshNet {
    /// The shipped graph is borrowed from `gpu::cpu::net`, which `RoutedKernels::calibrate`
    /// also times; a graph parsed from other bytes is owned.
    graph: Cow<'static, Graph>,
}

impl FaceMeshNet {
    /// The network shipped in the binary, parsed once.
    pub fn embedded() -> Result<&'static FaceMeshNet> {
        static NET: OnceLock<std::result::Result<FaceMeshNet, String>> = OnceLock::new();
        NET.get_or_init(|| {
            net::face_mesh()
                .and_then(|g| FaceMeshNet::from_graph(Cow::Borrowed(g)))
                .map_err(|e| format!("{e:#}"))
        })
        .as_ref()
        .map_err(|e| anyhow::anyhow!("the face-mesh network: {e}"))
    }

    pub fn parse(bytes: &[u8]) -> Result<FaceMeshNet> {
        FaceMeshNet::from_graph(Cow::Owned(Graph::parse(bytes)?))
    }

    fn from_graph(graph: Cow<'static, Graph>) -> Result<FaceMeshNet> {
        let s = graph.input_shape();
        anyhow::ensure!(
            (s.h, s.w, s.c) == (INPUT, INPUT, 3),
            "the face-mesh network takes {s:?}, expected {INPUT}x{INPUT}x3"
        );
        Ok(FaceMeshNet { graph })
    }

    /// The tensor graph, for `Kernels::run_net`.
    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// Runs the network on an input tensor (192×192×3, RGB in 0..1) on `k`'s route for the
    /// net: the raw landmark vector (crop pixels) and the presence logit.
    pub fn infer(&self, k: &dyn Kernels, input: &[f32]) -> Result<(Vec<f32>, f32)> {
        let out = k.run_net(&self.graph, input)?;
        let logit = out
            .iter()
            .find(|o| o.len() == 1)
            .context("the network has no presence output")?[0];
        let lm = out
            .into_iter()
            .find(|o| o.len() == 3 * VERTICES)
            .context("the network has no 1404-value output")?;
        Ok((lm, logit))
    }

    /// Fits the mesh in `roi` of an RGBA frame, the network run on `k`.
    pub fn fit(&self, k: &dyn Kernels, rgba: &[u8], w: u32, h: u32, roi: &Roi) -> Result<MeshFit> {
        anyhow::ensure!(
            w > 0 && h > 0 && rgba.len() == (w as usize) * (h as usize) * 4,
            "face-mesh net: a {w}x{h} frame of {} bytes",
            rgba.len()
        );
        anyhow::ensure!(
            [roi.cx, roi.cy, roi.size, roi.angle]
                .iter()
                .all(|v| v.is_finite())
                && roi.size > 0.0,
            "face-mesh net: crop {roi:?}"
        );
        let input = crop(rgba, w, h, roi);
        let (lm, logit) = self.infer(k, &input)?;
        let s = roi.size / INPUT as f32;
        let vertices = lm
            .chunks_exact(3)
            .map(|p| {
                let (x, y) = roi.to_image(p[0], p[1]);
                [x, y, p[2] * s]
            })
            .collect();
        Ok(MeshFit {
            vertices,
            presence: 1.0 / (1.0 + (-logit).exp()),
            roi: *roi,
            irises: [None, None],
        })
    }
}

/// The network's input: the ROI resampled bilinearly to 192×192, RGB in 0..1, the border
/// replicated.
pub fn crop(rgba: &[u8], w: u32, h: u32, roi: &Roi) -> Vec<f32> {
    let (w, h) = (w as usize, h as usize);
    let mut out = Vec::with_capacity(INPUT * INPUT * 3);
    if w == 0 || h == 0 || rgba.len() < w * h * 4 {
        out.resize(INPUT * INPUT * 3, 0.0);
        return out;
    }
    // `Roi::to_image` is affine: the image position of crop pixel (u, v) is the crop's origin
    // plus u and v times two steps, computed once.
    let (ox, oy) = roi.to_image(0.5, 0.5);
    let (ux, uy) = roi.to_image(1.5, 0.5);
    let (vx, vy) = roi.to_image(0.5, 1.5);
    let (du, dv) = ((ux - ox, uy - oy), (vx - ox, vy - oy));
    let (xmax, ymax) = ((w - 1) as f32, (h - 1) as f32);
    let px = |i: usize, c: usize| rgba[i * 4 + c] as f32;
    for v in 0..INPUT {
        let (rx, ry) = (ox + v as f32 * dv.0, oy + v as f32 * dv.1);
        for u in 0..INPUT {
            let x = (rx + u as f32 * du.0).clamp(0.0, xmax);
            let y = (ry + u as f32 * du.1).clamp(0.0, ymax);
            // Non-negative after the clamp, so truncation is the floor.
            let (x0, y0) = (x as usize, y as usize);
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (fx, fy) = (x - x0 as f32, y - y0 as f32);
            let (a, b, c, d) = (y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1);
            for ch in 0..3 {
                let top = px(a, ch) * (1.0 - fx) + px(b, ch) * fx;
                let bot = px(c, ch) * (1.0 - fx) + px(d, ch) * fx;
                out.push((top * (1.0 - fy) + bot * fy) * (1.0 / 255.0));
            }
        }
    }
    out
}

/// Frame-to-frame tracking of one face: the crop follows the previous frame's points; the head
/// box restarts it.
#[derive(Default)]
pub struct MeshTracker {
    prev: Option<Roi>,
    /// Frames in a row the tracked crop showed no face.
    misses: u32,
}

impl MeshTracker {
    pub fn reset(&mut self) {
        self.prev = None;
        self.misses = 0;
    }

    /// Whether a crop is being tracked (it may have missed the face the last few frames).
    pub fn tracking(&self) -> bool {
        self.prev.is_some()
    }

    /// The mesh in this frame: from the tracked crop, else from the head box (refined once
    /// from its own points). None when no crop shows a face.
    pub fn step(
        &mut self,
        k: &dyn Kernels,
        net: &FaceMeshNet,
        rgba: &[u8],
        w: u32,
        h: u32,
        head: Option<(&Rect, f32)>,
    ) -> Result<Option<MeshFit>> {
        if let Some(f) = self.track(k, net, rgba, w, h)? {
            return Ok(Some(f));
        }
        self.prev = None;
        match head {
            Some((r, angle)) => self.acquire(k, net, rgba, w, h, r, angle),
            None => Ok(None),
        }
    }

    /// The mesh in the crop the last face's points give; None when the net sees no face there
    /// (the crop is kept for `GRACE_FRAMES` such frames) or nothing is tracked.
    pub fn track(
        &mut self,
        k: &dyn Kernels,
        net: &FaceMeshNet,
        rgba: &[u8],
        w: u32,
        h: u32,
    ) -> Result<Option<MeshFit>> {
        let Some(roi) = self.prev else {
            return Ok(None);
        };
        let f = net.fit(k, rgba, w, h, &roi)?;
        if f.presence < MIN_PRESENCE {
            tracing::debug!("track: no face at presence {:.3}", f.presence);
            self.misses += 1;
            if self.misses > GRACE_FRAMES {
                self.reset();
            }
            return Ok(None);
        }
        self.misses = 0;
        self.prev = Some(Roi::from_points(&f.vertices));
        Ok(Some(f))
    }

    /// Starts tracking from a head box (and its in-plane angle): the net in the box's crop,
    /// then once more in the crop its own points give. None when either sees no face.
    #[allow(clippy::too_many_arguments)]
    pub fn acquire(
        &mut self,
        k: &dyn Kernels,
        net: &FaceMeshNet,
        rgba: &[u8],
        w: u32,
        h: u32,
        head: &Rect,
        angle: f32,
    ) -> Result<Option<MeshFit>> {
        self.reset();
        let first = net.fit(k, rgba, w, h, &Roi::from_box(head, angle))?;
        tracing::debug!("acquire: presence {:.3} in the head box", first.presence);
        if first.presence < MIN_PRESENCE {
            return Ok(None);
        }
        let f = net.fit(k, rgba, w, h, &Roi::from_points(&first.vertices))?;
        if f.presence < MIN_PRESENCE {
            return Ok(None);
        }
        self.prev = Some(Roi::from_points(&f.vertices));
        Ok(Some(f))
    }
}
