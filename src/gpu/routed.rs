//! The GPU kernels for whole frames and the CPU twins for small crops.
//!
//! A dispatch costs an upload, a submission and a read-back whatever its size; on the organ
//! crops of the localization (a few thousand pixels, called dozens of times a frame by the
//! region-growing iteration) that overhead is many times the work, while whole-frame filters
//! are what a GPU is for. The twins are exact (tests/gpu_vs_cpu.rs), so the split changes
//! speed, not results.

use super::cpu::CpuKernels;
use super::dispatch::GpuKernels;
use super::kernels::{GrowParams, Kernels};
use super::types::{CameraMotion, ColorPlanes, Components, Mask, Plane, Rect};

pub struct RoutedKernels {
    gpu: GpuKernels,
    /// Images with fewer pixels than this run on the CPU.
    min_gpu_pixels: u64,
}

impl RoutedKernels {
    /// 512 × 512: above the head crops of close-up webcam faces (≈ 330 × 370), below a
    /// 640 × 480 frame. Smaller whole frames (CIF) then run on the CPU too: measured on
    /// lavapipe, the round trips cost more than the work there (see the closing note of the
    /// localization issue); a hardware GPU may want a lower value.
    pub const DEFAULT_MIN_GPU_PIXELS: u64 = 262_144;

    pub fn new(gpu: GpuKernels, min_gpu_pixels: u64) -> Self {
        Self {
            gpu,
            min_gpu_pixels,
        }
    }

    pub fn gpu(&self) -> &GpuKernels {
        &self.gpu
    }

    fn pick(&self, w: u32, h: u32) -> &dyn Kernels {
        if (w as u64) * (h as u64) < self.min_gpu_pixels {
            &CpuKernels
        } else {
            &self.gpu
        }
    }
}

impl Kernels for RoutedKernels {
    fn name(&self) -> String {
        format!(
            "{} (images under {} px on the CPU)",
            self.gpu.name(),
            self.min_gpu_pixels
        )
    }
    fn color_planes(&self, rgba: &[u8], width: u32, height: u32) -> ColorPlanes {
        self.pick(width, height).color_planes(rgba, width, height)
    }
    fn gaussian_blur(&self, p: &Plane, sigma: f32) -> Plane {
        self.pick(p.width, p.height).gaussian_blur(p, sigma)
    }
    fn sobel_magnitude(&self, p: &Plane) -> Plane {
        self.pick(p.width, p.height).sobel_magnitude(p)
    }
    fn erode(&self, m: &Mask, n: u32) -> Mask {
        self.pick(m.width, m.height).erode(m, n)
    }
    fn dilate(&self, m: &Mask, n: u32) -> Mask {
        self.pick(m.width, m.height).dilate(m, n)
    }
    fn open(&self, m: &Mask, n: u32) -> Mask {
        self.pick(m.width, m.height).open(m, n)
    }
    fn close(&self, m: &Mask, n: u32) -> Mask {
        self.pick(m.width, m.height).close(m, n)
    }
    fn median(&self, p: &Plane, n: u32) -> Plane {
        self.pick(p.width, p.height).median(p, n)
    }
    fn frame_difference(
        &self,
        prev: &Plane,
        cur: &Plane,
        cam: &CameraMotion,
        threshold: f32,
    ) -> Mask {
        self.pick(cur.width, cur.height)
            .frame_difference(prev, cur, cam, threshold)
    }
    fn integral_projections(&self, p: &Plane, window: Rect) -> (Vec<f32>, Vec<f32>) {
        let (w, h) = (window.width().max(0) as u32, window.height().max(0) as u32);
        self.pick(w, h).integral_projections(p, window)
    }
    fn grow_mask(&self, planes: &ColorPlanes, params: &GrowParams, roi: Option<&Mask>) -> Mask {
        self.pick(planes.y.width, planes.y.height)
            .grow_mask(planes, params, roi)
    }
    fn label_components(&self, m: &Mask, eight: bool) -> Components {
        self.pick(m.width, m.height).label_components(m, eight)
    }
}
