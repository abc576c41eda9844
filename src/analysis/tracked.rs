//! The default per-frame analysis: the face-mesh net tracks the face and decides whether there
//! is one; the Viola–Jones detector only proposes where to look when nothing is tracked.
//!
//! Why: with the net as the tracker, the thesis's motion silhouette, skin map, region growing
//! and organ windows (§3.2–3.3) run every frame and change nothing that is sent or shown
//! (66 ms a frame at 640×360 on this project's CPU, three quarters of it there). They stay
//! available (`Analyzer::set_thesis_stages`, `--thesis-stages`). And the detector fires on
//! text and logos while the net's face presence does not, so the net decides: a frame shows a
//! face when the net's presence in its crop is at least `landmark_net::MIN_PRESENCE`, and a
//! face appears only where two fits agree (`MeshTracker::acquire`). The hysteresis is the
//! tracker's: its crop survives a few frames without a face before the detector is asked.

use super::landmark_net::{FaceMeshNet, MeshFit};
use super::{analysis_planes, mesh_box, Analyzer, FrameAnalysis, FrameRecord, StageTimes};
use crate::gpu::cpu::color::luma;
use crate::gpu::{ColorPlanes, Kernels, Plane, Rect};
use std::time::Instant;

/// When the detector runs while no face is tracked: every frame, thoroughly, for half a second
/// after one is lost, else a quick upright search ten times a second to notice one entering.
pub(super) struct DetectorSchedule {
    idle: u32,
    reacquire: u32,
    every: u32,
}

impl DetectorSchedule {
    pub fn new(fps: f32) -> Self {
        let fps = if fps.is_finite() && fps > 0.0 {
            fps
        } else {
            25.0
        };
        let reacquire = (0.5 * fps).round().max(1.0) as u32;
        Self {
            // Nothing was lost at the start: the quick search.
            idle: reacquire,
            reacquire,
            every: (0.1 * fps).round().max(1.0) as u32,
        }
    }

    /// Whether to run the detector this frame, and whether thoroughly (`HeadTracker::detect`);
    /// `tracking`: a face is tracked.
    pub fn due(&mut self, tracking: bool) -> Option<bool> {
        if tracking {
            self.idle = 0;
            return None;
        }
        let n = self.idle;
        self.idle = self.idle.saturating_add(1);
        if n < self.reacquire {
            Some(true)
        } else {
            (n - self.reacquire)
                .is_multiple_of(self.every)
                .then_some(false)
        }
    }
}

/// The analysis planes computed only inside `region` (with a margin so the blur there matches
/// the whole frame's), zero elsewhere: the face is a tenth of a webcam frame.
fn planes_in(k: &dyn Kernels, rgba: &[u8], w: u32, h: u32, region: Rect) -> ColorPlanes {
    let r = region.clamp_to(w, h);
    if r.is_empty() {
        return zero_planes(w, h);
    }
    let (cw, ch) = (r.width() as u32, r.height() as u32);
    let mut sub = Vec::with_capacity((cw * ch * 4) as usize);
    for y in 0..ch {
        let start = (((r.top as u32 + y) * w + r.left as u32) * 4) as usize;
        sub.extend_from_slice(&rgba[start..start + (cw * 4) as usize]);
    }
    let (p, _) = analysis_planes(k.for_crops(), &sub, cw, ch);
    let paste = |src: &Plane| {
        let mut out = Plane::new(w, h);
        for y in 0..ch {
            let dst = ((r.top as u32 + y) * w + r.left as u32) as usize;
            out.data[dst..dst + cw as usize]
                .copy_from_slice(&src.data[(y * cw) as usize..((y + 1) * cw) as usize]);
        }
        out
    };
    ColorPlanes {
        y: paste(&p.y),
        u: paste(&p.u),
        v: paste(&p.v),
        hue: paste(&p.hue),
        sat: paste(&p.sat),
    }
}

fn zero_planes(w: u32, h: u32) -> ColorPlanes {
    ColorPlanes {
        y: Plane::new(w, h),
        u: Plane::new(w, h),
        v: Plane::new(w, h),
        hue: Plane::new(w, h),
        sat: Plane::new(w, h),
    }
}

/// The region of the planes a fit's consumers read: the mesh's box grown by an eighth of its
/// size (the irises' crops lie inside the mesh, the adaptation's within 4 px of the model it
/// fitted to these points) plus the blur's reach.
fn face_region(fit: &MeshFit) -> Rect {
    let b = mesh_box(&fit.vertices);
    let m = (b.width().max(b.height()) / 8) + 8;
    Rect::new(b.left - m, b.top - m, b.right + m, b.bottom + m)
}

impl Analyzer {
    /// One frame on the net's path: the tracked crop, else (when due) the detector and the
    /// net on its box; the face decided by the net's presence; the irises in the eyes.
    pub(super) fn process_tracked(
        &mut self,
        k: &dyn Kernels,
        rgba: &[u8],
        index: u64,
    ) -> FrameAnalysis {
        let (w, h) = self.size;
        let t0 = Instant::now();
        let (fit, source, detect_ms) = match FaceMeshNet::embedded() {
            Ok(net) => self.track_or_acquire(k, net, rgba),
            Err(e) => {
                tracing::error!("{e:#}");
                (None, "none", 0.0)
            }
        };
        if fit.is_none() {
            self.net_smoother.reset();
        }
        let t1 = Instant::now();
        let planes = match &fit {
            Some(f) => planes_in(k, rgba, w, h, face_region(f)),
            None => zero_planes(w, h),
        };
        let planes_ms = t1.elapsed().as_secs_f32() * 1e3;
        let t2 = Instant::now();
        let landmarks = fit.map(|f| self.net_points(k, &planes, f));
        // The head: the mesh's box grown by an eighth each side (the mesh ends at the jaw
        // line and the hairline, a head box encloses them).
        let head = landmarks.as_ref().and_then(|l| l.mesh.as_ref()).map(|m| {
            let b = mesh_box(&m.vertices);
            let (gx, gy) = (b.width() / 8, b.height() / 8);
            Rect::new(b.left - gx, b.top - gy, b.right + gx, b.bottom + gy).clamp_to(w, h)
        });
        self.head.confirm_head(head);
        // The net's runs and the irises; the detector and the planes are counted apart.
        let points_ms =
            ((t1 - t0).as_secs_f32() * 1e3 - detect_ms).max(0.0) + t2.elapsed().as_secs_f32() * 1e3;
        let record = self.tracked_record(index, head, source, landmarks.as_ref());
        FrameAnalysis {
            times: StageTimes {
                planes: planes_ms,
                detect: detect_ms,
                templates: points_ms,
                ..Default::default()
            },
            record,
            planes,
            head: None,
            loc: None,
            features: None,
            landmarks,
        }
    }

    /// The net's fit this frame, where it came from ("mesh": the tracked crop, "detector": a
    /// new detection), and the detector's milliseconds.
    fn track_or_acquire(
        &mut self,
        k: &dyn Kernels,
        net: &FaceMeshNet,
        rgba: &[u8],
    ) -> (Option<MeshFit>, &'static str, f32) {
        let (w, h) = self.size;
        let report = |e: anyhow::Error| {
            tracing::error!("face-mesh network: {e:#}");
            None
        };
        let fit = self
            .mesh_tracker
            .track(k, net, rgba, w, h)
            .unwrap_or_else(report);
        // A face missed in its crop is looked for there again for a few frames (a hand
        // passing, a blur) before the detector takes over.
        if fit.is_some() || self.mesh_tracker.tracking() {
            self.detector.due(true);
            return (fit, "mesh", 0.0);
        }
        let Some(thorough) = self.detector.due(false) else {
            return (None, "none", 0.0);
        };
        let t = Instant::now();
        let (head, angle) = self.head.detect(&luma(rgba, w, h), thorough);
        let detect_ms = t.elapsed().as_secs_f32() * 1e3;
        let fit = head.and_then(|r| {
            self.mesh_tracker
                .acquire(k, net, rgba, w, h, &r, angle)
                .unwrap_or_else(report)
        });
        (fit, "detector", detect_ms)
    }

    fn tracked_record(
        &self,
        index: u64,
        head: Option<Rect>,
        source: &'static str,
        l: Option<&super::Landmarks>,
    ) -> FrameRecord {
        let mesh = l.and_then(|l| l.mesh.as_ref());
        FrameRecord {
            frame: index,
            face: l.is_some(),
            head: head.map(|r| r.to_array()),
            head_source: if l.is_some() { source } else { "none" },
            windows: None,
            loc: None,
            symmetry: None,
            motion_head: None,
            camera: None,
            shapes: mesh.map(super::net_shapes),
            points: l.map(|l| super::templates::json::point_map(&l.points)),
            iris: mesh.and_then(|m| super::templates::json::iris_pair(m.irises)),
            fiducials: l.map(|l| super::templates::json::fiducial_list(&l.fiducials)),
            mesh: None,
            mesh_points: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_detector_runs_to_reacquire_then_now_and_then() {
        let mut s = DetectorSchedule::new(20.0);
        // At the start nothing was lost: a quick search every 2 frames (0.1 s).
        let start: Vec<_> = (0..6).map(|_| s.due(false)).collect();
        assert_eq!(
            start,
            [Some(false), None, Some(false), None, Some(false), None]
        );
        // Tracking: never.
        assert!((0..50).all(|_| s.due(true).is_none()));
        // Lost: thoroughly every frame for half a second, then quick ones.
        let lost: Vec<_> = (0..14).map(|_| s.due(false)).collect();
        assert!(lost[..10].iter().all(|d| *d == Some(true)), "{lost:?}");
        assert_eq!(lost[10..], [Some(false), None, Some(false), None]);
    }
}
