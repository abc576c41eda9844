//! Analysis: head tracking (§3.2) and facial-organ localization (§3.3), frame by frame.

pub mod camera;
pub mod detect;
pub mod eval;
pub mod head;
pub mod landmark_net;
pub mod locate;
pub mod mediapipe;
pub mod overlay;
pub mod templates;
mod tracked;

use crate::gpu::{ColorPlanes, Kernels, Rect};
use head::{HeadConfig, HeadObservation, HeadTracker};
use locate::{Localization, LocateConfig, Locator, OrganWindows};
use std::collections::BTreeMap;

/// Where the face's points come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LandmarkSource {
    /// The learned face-mesh regressor (`landmark_net`): the default.
    #[default]
    Net,
    /// The thesis's deformable templates (§3.4, `templates`).
    Templates,
}

impl std::str::FromStr for LandmarkSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "net" => Ok(Self::Net),
            "templates" => Ok(Self::Templates),
            _ => Err(format!("landmarks: \"net\" or \"templates\", not {s:?}")),
        }
    }
}

static DEFAULT_SOURCE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// The source every `Analyzer` made from now on starts with (the CLI's `--tracker`).
pub fn set_default_landmarks(source: LandmarkSource) {
    DEFAULT_SOURCE.store(
        source == LandmarkSource::Templates,
        std::sync::atomic::Ordering::Relaxed,
    );
}

fn default_landmarks() -> LandmarkSource {
    if DEFAULT_SOURCE.load(std::sync::atomic::Ordering::Relaxed) {
        LandmarkSource::Templates
    } else {
        LandmarkSource::Net
    }
}

/// A frame's points, whichever source measured them: what the mesh adaptation, the codec and
/// the overlays use.
#[derive(Clone, Debug)]
pub struct Landmarks {
    /// iBUG-68 index -> image position, after temporal smoothing.
    pub points: BTreeMap<u32, (f32, f32)>,
    /// The 27 fiducials of §5.2 in `templates::FIDUCIALS` order.
    pub fiducials: Vec<Option<(f32, f32)>>,
    /// The net's 468 vertices (smoothed like the points), when the net measured them.
    pub mesh: Option<landmark_net::MeshFit>,
}

/// The per-frame record written by `facecall analyze --json` (DESIGN.md, "Contracts").
#[derive(Clone, Debug, serde::Serialize)]
pub struct FrameRecord {
    pub frame: u64,
    pub face: bool,
    pub head: Option<[i32; 4]>,
    /// Where the head box came from: "detector" (acquired this frame), "mesh" (the net's
    /// tracked points), and with the thesis stages also "tracked", "skin", "motion"; "none".
    pub head_source: &'static str,
    // The thesis stages' fields (§3.2–3.3): absent unless they ran (`--thesis-stages`, or
    // the templates), and `windows` / `motion_head` also where nothing was found.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub windows: Option<WindowsJson>,
    /// Where the windows came from: "blobs", "tracked", "geometry" or "none".
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loc: Option<&'static str>,
    /// Eye-pair symmetry confidence (eq. 3.13).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub symmetry: Option<f32>,
    /// The head box of the thesis's motion-silhouette method alone (§3.2), for comparison.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub motion_head: Option<[i32; 4]>,
    /// Estimated camera pan / tilt since the previous frame (radians).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera: Option<[f32; 2]>,
    /// Template parameters per organ with confidences (§3.4).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shapes: Option<serde_json::Value>,
    /// iBUG-68 points the templates measured, keyed by index.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub points: Option<serde_json::Value>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub iris: Option<serde_json::Value>,
    /// The 27 fiducial points of §5.2 in `templates::FIDUCIALS` order (null where missing).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fiducials: Option<serde_json::Value>,
    /// The adapted face mesh (with `--model`): `{"pose": {...}, "vertices": [[x, y, z], ...],
    /// "stats": {...}}`, image coordinates, z towards the camera in pixels.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mesh: Option<serde_json::Value>,
    /// The mesh's landmark vertices, iBUG-68 indices (with `--model`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mesh_points: Option<serde_json::Value>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct WindowsJson {
    pub eye_l: [i32; 4],
    pub eye_r: [i32; 4],
    pub nose: [i32; 4],
    pub mouth: [i32; 4],
}

impl From<&OrganWindows> for WindowsJson {
    fn from(w: &OrganWindows) -> Self {
        Self {
            eye_l: w.eye_l.to_array(),
            eye_r: w.eye_r.to_array(),
            nose: w.nose.to_array(),
            mouth: w.mouth.to_array(),
        }
    }
}

/// Milliseconds a frame spent in each stage.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    /// Colour planes and the low-pass filter.
    pub planes: f32,
    /// Camera estimation, compensated difference, opening, fusion, closing, silhouette.
    pub motion: f32,
    pub skin: f32,
    pub detect: f32,
    /// Organ localization (region growing, blobs, windows).
    pub locate: f32,
    /// The points: the face-mesh net and its irises, or the deformable templates (§3.4), and
    /// the fiducial points (§5.2).
    pub templates: f32,
    /// Model adaptation, global + DM + EOM (ch. 4), with `--model`.
    pub adapt: f32,
}

impl StageTimes {
    pub fn add(&mut self, o: &StageTimes) {
        self.planes += o.planes;
        self.motion += o.motion;
        self.skin += o.skin;
        self.detect += o.detect;
        self.locate += o.locate;
        self.templates += o.templates;
        self.adapt += o.adapt;
    }

    pub fn scaled(&self, f: f32) -> StageTimes {
        StageTimes {
            planes: self.planes * f,
            motion: self.motion * f,
            skin: self.skin * f,
            detect: self.detect * f,
            locate: self.locate * f,
            templates: self.templates * f,
            adapt: self.adapt * f,
        }
    }
}

impl std::fmt::Display for StageTimes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "planes {:.1} ms, motion {:.1} ms, skin {:.1} ms, detector {:.1} ms, localization {:.1} ms, points (net or templates) {:.1} ms, adaptation {:.1} ms",
            self.planes, self.motion, self.skin, self.detect, self.locate, self.templates, self.adapt
        )
    }
}

/// Everything one frame produced, for the JSON record and the debug overlays.
pub struct FrameAnalysis {
    pub times: StageTimes,
    pub record: FrameRecord,
    /// The low-passed colour planes; without the thesis stages only around the face (zero
    /// elsewhere), which is all the irises and the mesh adaptation read.
    pub planes: ColorPlanes,
    /// The §3.2 head tracking (with the thesis stages).
    pub head: Option<HeadObservation>,
    pub loc: Option<Localization>,
    /// The templates' fit (with `LandmarkSource::Templates`).
    pub features: Option<templates::FeatureSet>,
    pub landmarks: Option<Landmarks>,
}

/// The colour planes the analysis works on, and the unfiltered luminance: §3.3 low-passes Y,
/// U and V first so the colours of a region look uniform (hue and saturation stay raw).
pub fn analysis_planes(
    k: &dyn Kernels,
    rgba: &[u8],
    w: u32,
    h: u32,
) -> (ColorPlanes, crate::gpu::Plane) {
    let raw = k.color_planes(rgba, w, h);
    let planes = ColorPlanes {
        y: k.gaussian_blur(&raw.y, 1.0),
        u: k.gaussian_blur(&raw.u, 1.0),
        v: k.gaussian_blur(&raw.v, 1.0),
        hue: raw.hue,
        sat: raw.sat,
    };
    (planes, raw.y)
}

/// Frames a face is kept without a detection (≈ 0.3 s at 25–30 fps).
const HOLD_FRAMES: u32 = 8;

/// Whether the held head box still shows a face's skin in its centre (a head bowed or turned
/// away shows hair). Frames without chrominance (grey sources) cannot tell: they pass.
fn still_skin(skin: &crate::gpu::Mask, planes: &ColorPlanes, r: &Rect) -> bool {
    let (w, h) = (skin.width as i32, skin.height as i32);
    let (cx, cy, hw, hh) = (
        (r.left + r.right) / 2,
        (r.top + r.bottom) / 2,
        r.width() / 4,
        r.height() / 4,
    );
    let (mut n, mut on, mut chroma) = (0u32, 0u32, 0f32);
    for y in (cy - hh).max(0)..=(cy + hh).min(h - 1) {
        for x in (cx - hw).max(0)..=(cx + hw).min(w - 1) {
            let i = (y * w + x) as usize;
            n += 1;
            on += skin.data[i] as u32;
            chroma += (planes.u.data[i] - 128.0).abs() + (planes.v.data[i] - 128.0).abs();
        }
    }
    n > 0 && (chroma / (n as f32) < 2.0 || on as f32 >= 0.25 * n as f32)
}

pub struct Analyzer {
    head: HeadTracker,
    locator: Locator,
    fitter: templates::FeatureFitter,
    source: LandmarkSource,
    mesh_tracker: landmark_net::MeshTracker,
    net_smoother: templates::temporal::PointSmoother,
    since_confirmed: Option<u32>,
    last_angle: f32,
    size: (u32, u32),
    thesis_stages: bool,
    detector: tracked::DetectorSchedule,
}

impl Analyzer {
    pub fn new(width: u32, height: u32) -> Self {
        Self::with_config(
            HeadConfig::for_size(width, height),
            LocateConfig::default(),
            width,
            height,
        )
    }

    pub fn with_config(head: HeadConfig, loc: LocateConfig, width: u32, height: u32) -> Self {
        Self {
            head: HeadTracker::new(head),
            locator: Locator::new(loc),
            fitter: templates::FeatureFitter::default(),
            source: default_landmarks(),
            mesh_tracker: Default::default(),
            net_smoother: templates::temporal::PointSmoother::new(
                25.0,
                templates::temporal::OneEuroParams::for_net(),
            ),
            since_confirmed: None,
            last_angle: 0.0,
            size: (width, height),
            thesis_stages: false,
            detector: tracked::DetectorSchedule::new(25.0),
        }
    }

    /// The source's frame rate (for the temporal smoothing of the points).
    pub fn set_frame_rate(&mut self, fps: f32) {
        self.fitter.set_frame_rate(fps);
        self.detector = tracked::DetectorSchedule::new(fps);
        self.net_smoother = templates::temporal::PointSmoother::new(fps, self.net_smoother.params);
    }

    /// Smoothing of the reported points (`templates::temporal`).
    pub fn set_smoothing(&mut self, p: templates::temporal::OneEuroParams) {
        self.fitter.set_smoothing(p);
        self.net_smoother.params = p;
        self.net_smoother.reset();
    }

    pub fn set_landmarks(&mut self, source: LandmarkSource) {
        self.source = source;
    }

    /// The net's fit of this frame, smoothed: the crop tracks the previous frame's points, the
    /// head box (re)starts it.
    fn net_landmarks(
        &mut self,
        k: &dyn Kernels,
        planes: &ColorPlanes,
        rgba: &[u8],
        head: Option<(&Rect, f32)>,
    ) -> Option<Landmarks> {
        let (w, h) = self.size;
        let net = match landmark_net::FaceMeshNet::embedded() {
            Ok(n) => n,
            Err(e) => {
                tracing::error!("{e:#}");
                return None;
            }
        };
        let fit = match self.mesh_tracker.step(k, net, rgba, w, h, head) {
            Ok(Some(f)) => f,
            Ok(None) => {
                self.net_smoother.reset();
                return None;
            }
            Err(e) => {
                tracing::error!("face-mesh network: {e:#}");
                return None;
            }
        };
        Some(self.net_points(k, planes, fit))
    }

    /// A fit's points: the iBUG-68 points, the fiducials and the vertices, smoothed over time,
    /// and the irises found in its eyes.
    fn net_points(
        &mut self,
        k: &dyn Kernels,
        planes: &ColorPlanes,
        mut fit: landmark_net::MeshFit,
    ) -> Landmarks {
        let v = &fit.vertices;
        let at = |i: u32| (v[i as usize][0], v[i as usize][1]);
        let mut pts: BTreeMap<u32, (f32, f32)> = landmark_net::ibug_points(v)
            .into_iter()
            .enumerate()
            .map(|(i, p)| (i as u32, p))
            .collect();
        for (i, &m) in mediapipe::FIDUCIAL_TO_MEDIAPIPE.iter().enumerate() {
            pts.insert(100 + i as u32, at(m));
        }
        // The vertices ride along in the smoother (ids from 1000) so the mesh and the points
        // agree.
        for (i, p) in v.iter().enumerate() {
            pts.insert(1000 + i as u32, (p[0], p[1]));
        }
        let eye = |a: u32, b: u32| {
            let (p, q) = (at(a), at(b));
            (0.5 * (p.0 + q.0), 0.5 * (p.1 + q.1))
        };
        let (l, r) = (eye(33, 133), eye(362, 263));
        let ipd = ((l.0 - r.0).powi(2) + (l.1 - r.1).powi(2)).sqrt();
        if self.net_smoother.params.min_cutoff.is_finite() {
            self.net_smoother.apply(&mut pts, ipd);
        }
        for (i, p) in fit.vertices.iter_mut().enumerate() {
            if let Some(&(x, y)) = pts.get(&(1000 + i as u32)) {
                p[0] = x;
                p[1] = y;
            }
        }
        let fiducials = (0..templates::FIDUCIALS.len() as u32)
            .map(|i| pts.get(&(100 + i)).copied())
            .collect();
        pts.retain(|&i, _| i < 100);
        fit.irises = landmark_net::iris::irises(k, planes, &fit.vertices)
            .map(|i| i.map(|i| [i.x, i.y, i.r]));
        Landmarks {
            points: pts,
            fiducials,
            mesh: Some(fit),
        }
    }

    /// Also run the thesis's §3.2–3.3 stages (motion silhouette, skin, region growing, organ
    /// windows) beside the net, for their JSON fields and debug panels; the templates always
    /// run them (they search the windows).
    pub fn set_thesis_stages(&mut self, on: bool) {
        self.thesis_stages = on;
    }

    /// Analyses one frame. With the net (the default) only what feeds the points runs: the
    /// net on its tracked crop, the detector to (re)acquire, the irises; see `tracked`.
    pub fn process(&mut self, k: &dyn Kernels, rgba: &[u8], index: u64) -> FrameAnalysis {
        if self.source == LandmarkSource::Net && !self.thesis_stages {
            return self.process_tracked(k, rgba, index);
        }
        self.process_thesis(k, rgba, index)
    }

    /// Which head to believe: a face detection; else, for a few frames, the last head (the
    /// detector misses turned or blurred faces); else a skin or motion head (confirmed later
    /// only if its feature blobs form a symmetric eye pair with nose and mouth below).
    fn believed_head(
        &self,
        obs: &HeadObservation,
        planes: &ColorPlanes,
    ) -> (Option<Rect>, &'static str) {
        match (obs.detected, self.head.tracked_head(), self.since_confirmed) {
            (Some(d), _, _) => (Some(d), "detector"),
            (None, Some(last), Some(n))
                if n < HOLD_FRAMES && still_skin(&obs.skin, planes, &last) =>
            {
                (Some(last), "tracked")
            }
            _ => (
                obs.skin_head.or(obs.motion_head),
                if obs.skin_head.is_some() {
                    "skin"
                } else {
                    "motion"
                },
            ),
        }
    }

    /// Every stage of chapter 3, the net (or the templates) on the head they find.
    fn process_thesis(&mut self, k: &dyn Kernels, rgba: &[u8], index: u64) -> FrameAnalysis {
        let (w, h) = self.size;
        let t0 = std::time::Instant::now();
        let (planes, raw_y) = analysis_planes(k, rgba, w, h);
        let planes_ms = t0.elapsed().as_secs_f32() * 1e3;
        let obs = self.head.step(k, &planes, &planes.y, &raw_y);
        let t1 = std::time::Instant::now();
        let (head, source) = self.believed_head(&obs, &planes);
        let prior_angle = match source {
            "detector" => Some(obs.detected_angle),
            "tracked" => Some(self.last_angle),
            _ => None,
        };
        let loc = head.map(|hb| self.locator.locate(k, &planes, hb, prior_angle));
        if source == "detector" {
            self.last_angle = obs.detected_angle;
        }
        let face = match source {
            "detector" | "tracked" => head.is_some(),
            _ => loc
                .as_ref()
                .is_some_and(|l| l.source.starts_with("blobs") && l.complete && l.symmetry >= 0.5),
        };
        self.since_confirmed = match (face, source, self.since_confirmed) {
            (true, "tracked", Some(n)) => Some(n + 1),
            (true, _, _) => Some(0),
            _ => None,
        };
        if !face {
            self.locator.reset();
            self.fitter.reset();
        }
        let t2 = std::time::Instant::now();
        let net = match self.source {
            LandmarkSource::Net => self.net_landmarks(
                k,
                &planes,
                rgba,
                head.filter(|_| face)
                    .as_ref()
                    .map(|hb| (hb, prior_angle.unwrap_or(0.0))),
            ),
            LandmarkSource::Templates => None,
        };
        let features = match (
            head.filter(|_| face && self.source == LandmarkSource::Templates),
            loc.as_ref(),
        ) {
            (Some(hb), Some(l)) => {
                let f = self.fitter.fit(
                    k,
                    &planes,
                    hb,
                    [l.windows.eye_l, l.windows.eye_r],
                    prior_angle.unwrap_or(0.0),
                    Some((&l.skin, l.crop)),
                );
                if f.is_none() {
                    self.fitter.reset();
                }
                f
            }
            _ => None,
        };
        let templates_ms = t2.elapsed().as_secs_f32() * 1e3;
        let landmarks = net.or_else(|| {
            features.as_ref().map(|f| Landmarks {
                points: f.points.clone(),
                fiducials: f.fiducial_points.clone(),
                mesh: None,
            })
        });
        // With the net, its face presence decides: it keeps a face the detector lost (turned,
        // blurred) while its crop shows one, and refuses what the detector took for one.
        let net_decides = self.source == LandmarkSource::Net;
        let (face, head, source) = match (&landmarks, face) {
            (None, true) if net_decides => (false, None, "none"),
            (Some(l), false) => (
                true,
                l.mesh
                    .as_ref()
                    .map(|m| mesh_box(&m.vertices).clamp_to(w, h)),
                "mesh",
            ),
            _ => (face, head, source),
        };
        let head = head.filter(|_| face);
        self.head.confirm_head(head);
        let record = FrameRecord {
            frame: index,
            face,
            head: head.map(|r: Rect| r.to_array()),
            windows: loc
                .as_ref()
                .filter(|_| face)
                .map(|l| WindowsJson::from(&l.windows)),
            head_source: if face { source } else { "none" },
            loc: Some(if face {
                loc.as_ref().map_or("none", |l| l.source)
            } else {
                "none"
            }),
            symmetry: Some(loc.as_ref().map_or(0.0, |l| l.symmetry)),
            motion_head: obs.motion_head.map(|r| r.to_array()),
            camera: Some([obs.camera.alpha, obs.camera.gamma]),
            shapes: match (&features, &landmarks) {
                (Some(f), _) => Some(templates::json::shapes(f)),
                (None, Some(Landmarks { mesh: Some(m), .. })) => Some(net_shapes(m)),
                _ => None,
            },
            points: landmarks
                .as_ref()
                .map(|l| templates::json::point_map(&l.points)),
            iris: match (&features, landmarks.as_ref().and_then(|l| l.mesh.as_ref())) {
                (Some(f), _) => Some(templates::json::iris(f)),
                (None, Some(m)) => templates::json::iris_pair(m.irises),
                _ => None,
            },
            fiducials: landmarks
                .as_ref()
                .map(|l| templates::json::fiducial_list(&l.fiducials)),
            mesh: None,
            mesh_points: None,
        };
        let times = StageTimes {
            planes: planes_ms,
            motion: obs.times_ms[0],
            skin: obs.times_ms[1],
            detect: obs.times_ms[2],
            locate: (t2 - t1).as_secs_f32() * 1e3,
            templates: templates_ms,
            adapt: 0.0,
        };
        FrameAnalysis {
            times,
            record,
            planes,
            head: Some(obs),
            loc,
            features,
            landmarks,
        }
    }
}

/// The record's `shapes` for a net fit: its face presence and crop.
fn net_shapes(m: &landmark_net::MeshFit) -> serde_json::Value {
    serde_json::json!({
        "net": {
            "presence": (m.presence * 1000.0).round() / 1000.0,
            "roi": [m.roi.cx.round(), m.roi.cy.round(), m.roi.size.round(),
                    (m.roi.angle * 1000.0).round() / 1000.0],
        }
    })
}

/// The head box a mesh spans (for frames only the net saw a face in).
pub(crate) fn mesh_box(v: &[[f32; 3]]) -> Rect {
    let [x0, y0, x1, y1] = landmark_net::bounds(v.iter().map(|p| (p[0], p[1])));
    Rect::new(x0 as i32, y0 as i32, x1 as i32, y1 as i32)
}
