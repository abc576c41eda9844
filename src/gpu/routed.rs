//! Each whole-frame kernel on the route that is faster on this machine, measured on its first
//! calls; the organ crops of the localization always on the CPU twins.
//!
//! A dispatch costs an upload, a submission and a read-back whatever its size; on the organ
//! crops (a few thousand to ~100 000 pixels, called dozens of times a frame by the
//! region-growing iteration) that overhead is many times the work. Whole-frame filters are
//! what a GPU is for, but not a software one: lavapipe runs them 3–10× slower than the CPU
//! twins on the same cores (issue 20), so each kind is timed on both routes for its first
//! `TRIALS` calls and then sticks to the faster. The twins are exact (tests/gpu_vs_cpu.rs), so
//! the route changes speed, not results.

use super::cpu::net::{self, Graph};
use super::cpu::CpuKernels;
use super::dispatch::GpuKernels;
use super::kernels::HoughRadii;
use super::kernels::{BlendParams, ColourSets, GrowParams, Kernels, Patch, WarpSample};
use super::types::{
    CameraMotion, ColorPlanes, Components, DmParams, EomParams, FieldStack, Mask, Plane,
    ProbeBatch, Rect, Relaxed, SlotSum, SpringMesh,
};
use std::collections::BTreeMap;
use std::sync::Mutex;
use std::time::Instant;

/// Calls timed on each route before a kernel kind settles on one (the fastest of them
/// counts, so a first call's shader compilation does not).
pub const TRIALS: usize = 3;

/// The face-mesh network's kind in the routing table.
const NET: &str = "face_mesh_net";

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Route {
    Gpu,
    Cpu,
}

/// One kernel kind's timings and, once both routes have `TRIALS`, its choice.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Trial {
    pub gpu_ms: Vec<f32>,
    pub cpu_ms: Vec<f32>,
    pub chosen: Option<Route>,
    /// Chosen by the adapter's type, not timed.
    pub by_adapter: bool,
}

impl Trial {
    fn best(v: &[f32]) -> f32 {
        v.iter().copied().fold(f32::INFINITY, f32::min)
    }

    /// The route of the next call, and whether it is a timed trial.
    fn next(&self) -> (Route, bool) {
        match self.chosen {
            // Timed all the same, for the table `info` prints.
            Some(r) if self.by_adapter && self.cpu_ms.len() < TRIALS => (r, true),
            Some(r) => (r, false),
            None if self.gpu_ms.len() <= self.cpu_ms.len() => (Route::Gpu, true),
            None => (Route::Cpu, true),
        }
    }

    fn record(&mut self, route: Route, ms: f32) {
        match route {
            Route::Gpu => self.gpu_ms.push(ms),
            Route::Cpu => self.cpu_ms.push(ms),
        }
        if self.gpu_ms.len() >= TRIALS && self.cpu_ms.len() >= TRIALS {
            let faster_on_gpu = Self::best(&self.gpu_ms) < Self::best(&self.cpu_ms);
            self.chosen = Some(if faster_on_gpu {
                Route::Gpu
            } else {
                Route::Cpu
            });
        }
    }
}

pub struct RoutedKernels {
    gpu: GpuKernels,
    trials: Mutex<BTreeMap<&'static str, Trial>>,
}

impl RoutedKernels {
    pub fn new(gpu: GpuKernels) -> Self {
        let mut trials = BTreeMap::new();
        // A software adapter runs the network's convolutions on the same cores as the CPU
        // interpreter, without its hand-vectorised loops: 30-60x slower (issue 20's note), and
        // three timed trials of it cost a short clip half a second. Not tried there.
        if gpu.context().adapter_info.device_type == wgpu::DeviceType::Cpu {
            trials.insert(
                NET,
                Trial {
                    chosen: Some(Route::Cpu),
                    by_adapter: true,
                    ..Default::default()
                },
            );
        }
        Self {
            gpu,
            trials: Mutex::new(trials),
        }
    }

    pub fn gpu(&self) -> &GpuKernels {
        &self.gpu
    }

    /// The timings and choices so far, by kernel kind.
    pub fn routing(&self) -> BTreeMap<&'static str, Trial> {
        self.trials.lock().map(|t| t.clone()).unwrap_or_default()
    }

    /// One line per kernel kind: its route (or "measuring") and the best time of each.
    pub fn describe_routing(&self) -> String {
        let lines: Vec<String> = self
            .routing()
            .iter()
            .map(|(kind, t)| {
                let route = match t.chosen {
                    Some(Route::Gpu) => "GPU",
                    Some(Route::Cpu) => "CPU",
                    None => "measuring",
                };
                if t.by_adapter {
                    return format!(
                        "  {kind:<22} {route:<9} (a software adapter: not tried there; CPU {:.2} ms)",
                        Trial::best(&t.cpu_ms)
                    );
                }
                format!(
                    "  {kind:<22} {route:<9} (GPU {:.2} ms, CPU {:.2} ms, best of {}/{})",
                    Trial::best(&t.gpu_ms),
                    Trial::best(&t.cpu_ms),
                    t.gpu_ms.len(),
                    t.cpu_ms.len()
                )
            })
            .collect();
        lines.join("\n")
    }

    /// Settles the frame-level kernels of the thesis stages on a synthetic frame of this size
    /// (what the first frames of an analysis would do), and the shipped face-mesh network on
    /// one crop, so `describe_routing` has them all.
    pub fn calibrate(&self, w: u32, h: u32) {
        let rgba: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let (x, y) = (i % w, i / w);
                [
                    (x * 7 % 256) as u8,
                    (y * 5 % 256) as u8,
                    ((x + y) % 256) as u8,
                    255,
                ]
            })
            .collect();
        let cam = CameraMotion {
            f: 0.866 * w as f32,
            theta: 0.0,
            alpha: 0.002,
            gamma: -0.001,
            cx: 0.5 * w as f32,
            cy: 0.5 * h as f32,
        };
        for _ in 0..2 * TRIALS {
            let planes = self.color_planes(&rgba, w, h);
            let y = self.gaussian_blur(&planes.y, 1.0);
            self.sobel_magnitude(&y);
            self.median(&y, 3);
            let m = self.frame_difference(&planes.y, &y, &cam, 4.0);
            self.close(&self.open(&m, 9), 5);
            self.erode(&m, 3);
            self.dilate(&m, 3);
            self.label_components(&m, true);
        }
        // The face-mesh network, on a smooth pattern (its cost does not depend on the values).
        match net::face_mesh() {
            Ok(g) => {
                let s = g.input_shape();
                let input: Vec<f32> = (0..s.len())
                    .map(|i| 0.5 + 0.5 * (i as f32 * 0.013).sin())
                    .collect();
                for _ in 0..2 * TRIALS {
                    if let Err(e) = self.run_net(g, &input) {
                        tracing::error!("calibrating the face-mesh network: {e:#}");
                        break;
                    }
                }
            }
            Err(e) => tracing::error!("{e:#}"),
        }
    }

    /// Runs one call of `kind` on its route, timing it while the kind is on trial.
    fn route<T>(
        &self,
        kind: &'static str,
        on_gpu: impl FnOnce(&GpuKernels) -> T,
        on_cpu: impl FnOnce(&CpuKernels) -> T,
    ) -> T {
        let (route, timed) = self
            .trials
            .lock()
            .map(|t| t.get(kind).map_or((Route::Gpu, true), Trial::next))
            .unwrap_or((Route::Cpu, false));
        let t0 = Instant::now();
        let out = match route {
            Route::Gpu => on_gpu(&self.gpu),
            Route::Cpu => on_cpu(&CpuKernels),
        };
        if timed {
            let ms = t0.elapsed().as_secs_f32() * 1e3;
            if let Ok(mut t) = self.trials.lock() {
                t.entry(kind).or_default().record(route, ms);
            }
        }
        out
    }
}

impl Kernels for RoutedKernels {
    fn routing(&self) -> Option<String> {
        Some(self.describe_routing())
    }

    fn name(&self) -> String {
        format!(
            "{}, each whole-frame kernel where it measures faster, organ crops on the CPU",
            self.gpu.name()
        )
    }
    fn for_crops(&self) -> &dyn Kernels {
        &CpuKernels
    }
    fn color_planes(&self, rgba: &[u8], width: u32, height: u32) -> ColorPlanes {
        self.route(
            "color_planes",
            |g| g.color_planes(rgba, width, height),
            |c| c.color_planes(rgba, width, height),
        )
    }
    fn gaussian_blur(&self, p: &Plane, sigma: f32) -> Plane {
        self.route(
            "gaussian_blur",
            |g| g.gaussian_blur(p, sigma),
            |c| c.gaussian_blur(p, sigma),
        )
    }
    fn sobel_magnitude(&self, p: &Plane) -> Plane {
        self.route(
            "sobel_magnitude",
            |g| g.sobel_magnitude(p),
            |c| c.sobel_magnitude(p),
        )
    }
    fn erode(&self, m: &Mask, n: u32) -> Mask {
        self.route("erode", |g| g.erode(m, n), |c| c.erode(m, n))
    }
    fn dilate(&self, m: &Mask, n: u32) -> Mask {
        self.route("dilate", |g| g.dilate(m, n), |c| c.dilate(m, n))
    }
    fn open(&self, m: &Mask, n: u32) -> Mask {
        self.route("open", |g| g.open(m, n), |c| c.open(m, n))
    }
    fn close(&self, m: &Mask, n: u32) -> Mask {
        self.route("close", |g| g.close(m, n), |c| c.close(m, n))
    }
    fn median(&self, p: &Plane, n: u32) -> Plane {
        self.route("median", |g| g.median(p, n), |c| c.median(p, n))
    }
    fn frame_difference(
        &self,
        prev: &Plane,
        cur: &Plane,
        cam: &CameraMotion,
        threshold: f32,
    ) -> Mask {
        self.route(
            "frame_difference",
            |g| g.frame_difference(prev, cur, cam, threshold),
            |c| c.frame_difference(prev, cur, cam, threshold),
        )
    }
    fn integral_projections(&self, p: &Plane, window: Rect) -> (Vec<f32>, Vec<f32>) {
        self.route(
            "integral_projections",
            |g| g.integral_projections(p, window),
            |c| c.integral_projections(p, window),
        )
    }
    fn grow_mask(&self, planes: &ColorPlanes, params: &GrowParams, roi: Option<&Mask>) -> Mask {
        self.route(
            "grow_mask",
            |g| g.grow_mask(planes, params, roi),
            |c| c.grow_mask(planes, params, roi),
        )
    }
    fn label_components(&self, m: &Mask, eight: bool) -> Components {
        self.route(
            "label_components",
            |g| g.label_components(m, eight),
            |c| c.label_components(m, eight),
        )
    }
    fn hough_circles(
        &self,
        p: &Plane,
        window: Rect,
        radii: HoughRadii,
        grad_threshold: f32,
    ) -> Vec<u32> {
        self.route(
            "hough_circles",
            |g| g.hough_circles(p, window, radii, grad_threshold),
            |c| c.hough_circles(p, window, radii, grad_threshold),
        )
    }
    fn score_probes(&self, fields: &FieldStack, batch: &ProbeBatch) -> Vec<SlotSum> {
        self.route(
            "score_probes",
            |g| g.score_probes(fields, batch),
            |c| c.score_probes(fields, batch),
        )
    }

    fn relax_dm(&self, mesh: &SpringMesh, params: &DmParams) -> Relaxed {
        self.route(
            "relax_dm",
            |g| g.relax_dm(mesh, params),
            |c| c.relax_dm(mesh, params),
        )
    }

    fn relax_eom(
        &self,
        mesh: &SpringMesh,
        start: &[[f32; 2]],
        colours: &ColourSets,
        params: &EomParams,
    ) -> Relaxed {
        self.route(
            "relax_eom",
            |g| g.relax_eom(mesh, start, colours, params),
            |c| c.relax_eom(mesh, start, colours, params),
        )
    }

    /// The face-mesh network: a crop's 34 M multiply-adds in one submission, timed on both
    /// routes like the frame kernels (lavapipe loses to the interpreter's AVX2 GEMMs).
    fn run_net(&self, net: &Graph, input: &[f32]) -> anyhow::Result<Vec<Vec<f32>>> {
        self.route(NET, |g| g.run_net(net, input), |c| c.run_net(net, input))
    }

    /// Whole-frame work: on the GPU.
    fn warp_texture(
        &self,
        rgba: &[u8],
        width: u32,
        height: u32,
        vertices: &[[f32; 2]],
        samples: &[WarpSample],
    ) -> Vec<[f32; 3]> {
        // A few thousand texels a call, dozens of calls a frame (the fitter's Jacobians), each
        // of which would upload the whole frame: the CPU twin is faster (benches/codec.rs:
        // a 640x480 frame's encoding 42 ms on the CPU, 69 ms with these on lavapipe).
        CpuKernels.warp_texture(rgba, width, height, vertices, samples)
    }

    fn blend_patches(
        &self,
        base: &[u8],
        width: u32,
        height: u32,
        patches: &[Patch],
        params: &BlendParams,
    ) -> Vec<u8> {
        // The patches cover a few per cent of the frame, the dispatch the whole of it and a
        // round trip (benches/codec.rs: a 640x480 frame's decoding 124 ms with this on
        // lavapipe against 30 ms all on the CPU).
        CpuKernels.blend_patches(base, width, height, patches, params)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_kind_is_timed_on_both_routes_then_takes_the_faster() {
        let mut t = Trial::default();
        let mut routes = Vec::new();
        // The GPU's first call compiles its shader: slow once, then faster than the CPU.
        for ms in [90.0, 4.0, 3.0, 5.0, 2.5, 5.5] {
            let (route, timed) = t.next();
            assert!(timed);
            routes.push(route);
            t.record(route, ms);
        }
        assert_eq!(
            routes,
            [
                Route::Gpu,
                Route::Cpu,
                Route::Gpu,
                Route::Cpu,
                Route::Gpu,
                Route::Cpu
            ]
        );
        assert_eq!(t.next(), (Route::Gpu, false));
        // A software adapter: slower every time.
        let mut t = Trial::default();
        for ms in [40.0, 2.0, 35.0, 2.2, 38.0, 1.9] {
            let (route, _) = t.next();
            t.record(route, ms);
        }
        assert_eq!(t.chosen, Some(Route::Cpu));
    }
}
