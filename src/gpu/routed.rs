//! Whole frames on the GPU, the organ crops of the localization on the CPU twins.
//!
//! A dispatch costs an upload, a submission and a read-back whatever its size; on the organ
//! crops (a few thousand to ~100 000 pixels, called dozens of times a frame by the
//! region-growing iteration) that overhead is many times the work, while whole-frame filters
//! are what a GPU is for. The twins are exact (tests/gpu_vs_cpu.rs), so the split changes
//! speed, not results.

use super::cpu::CpuKernels;
use super::dispatch::GpuKernels;
use super::kernels::HoughRadii;
use super::kernels::{BlendParams, ColourSets, GrowParams, Kernels, Patch, WarpSample};
use super::types::{
    CameraMotion, ColorPlanes, Components, DmParams, EomParams, FieldStack, Mask, Plane,
    ProbeBatch, Rect, Relaxed, SlotSum, SpringMesh,
};

pub struct RoutedKernels {
    gpu: GpuKernels,
}

impl RoutedKernels {
    pub fn new(gpu: GpuKernels) -> Self {
        Self { gpu }
    }

    pub fn gpu(&self) -> &GpuKernels {
        &self.gpu
    }
}

impl Kernels for RoutedKernels {
    fn name(&self) -> String {
        format!("{}, organ crops on the CPU", self.gpu.name())
    }
    fn for_crops(&self) -> &dyn Kernels {
        &CpuKernels
    }
    fn color_planes(&self, rgba: &[u8], width: u32, height: u32) -> ColorPlanes {
        self.gpu.color_planes(rgba, width, height)
    }
    fn gaussian_blur(&self, p: &Plane, sigma: f32) -> Plane {
        self.gpu.gaussian_blur(p, sigma)
    }
    fn sobel_magnitude(&self, p: &Plane) -> Plane {
        self.gpu.sobel_magnitude(p)
    }
    fn erode(&self, m: &Mask, n: u32) -> Mask {
        self.gpu.erode(m, n)
    }
    fn dilate(&self, m: &Mask, n: u32) -> Mask {
        self.gpu.dilate(m, n)
    }
    fn open(&self, m: &Mask, n: u32) -> Mask {
        self.gpu.open(m, n)
    }
    fn close(&self, m: &Mask, n: u32) -> Mask {
        self.gpu.close(m, n)
    }
    fn median(&self, p: &Plane, n: u32) -> Plane {
        self.gpu.median(p, n)
    }
    fn frame_difference(
        &self,
        prev: &Plane,
        cur: &Plane,
        cam: &CameraMotion,
        threshold: f32,
    ) -> Mask {
        self.gpu.frame_difference(prev, cur, cam, threshold)
    }
    fn integral_projections(&self, p: &Plane, window: Rect) -> (Vec<f32>, Vec<f32>) {
        self.gpu.integral_projections(p, window)
    }
    fn grow_mask(&self, planes: &ColorPlanes, params: &GrowParams, roi: Option<&Mask>) -> Mask {
        self.gpu.grow_mask(planes, params, roi)
    }
    fn label_components(&self, m: &Mask, eight: bool) -> Components {
        self.gpu.label_components(m, eight)
    }
    fn hough_circles(
        &self,
        p: &Plane,
        window: Rect,
        radii: HoughRadii,
        grad_threshold: f32,
    ) -> Vec<u32> {
        self.gpu.hough_circles(p, window, radii, grad_threshold)
    }
    fn score_probes(&self, fields: &FieldStack, batch: &ProbeBatch) -> Vec<SlotSum> {
        self.gpu.score_probes(fields, batch)
    }

    fn relax_dm(&self, mesh: &SpringMesh, params: &DmParams) -> Relaxed {
        self.gpu.relax_dm(mesh, params)
    }

    fn relax_eom(
        &self,
        mesh: &SpringMesh,
        start: &[[f32; 2]],
        colours: &ColourSets,
        params: &EomParams,
    ) -> Relaxed {
        self.gpu.relax_eom(mesh, start, colours, params)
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
