//! Plain-Rust twins of the WGSL kernels (`gpu/shaders/NAME.wgsl` <-> `gpu/cpu/NAME.rs`).
//!
//! They serve three roles: the reference the GPU kernels are tested against, the `--cpu`
//! fallback when no adapter exists, and the baseline of the benches. Each file exposes free
//! functions so a stage can be run (and compared) on its own; `CpuKernels` only routes the
//! `Kernels` trait to them.

pub mod ccl;
pub mod color;
pub mod frame_diff;
pub mod gaussian;
pub mod grow;
pub mod hough;
pub mod median;
pub mod morphology;
pub mod net;
pub mod probes;
pub mod projections;
pub mod relax;
pub mod sobel;
pub mod texture;

use super::kernels::{ColourSets, GrowParams, Kernels};
use super::types::{
    CameraMotion, ColorPlanes, Components, DmParams, EomParams, FieldStack, Mask, Plane,
    ProbeBatch, Rect, Relaxed, SlotSum, SpringMesh,
};
use hough::HoughRadii;

/// The CPU implementation of [`Kernels`].
#[derive(Clone, Copy, Debug, Default)]
pub struct CpuKernels;

impl Kernels for CpuKernels {
    fn name(&self) -> String {
        "cpu".to_string()
    }

    fn for_crops(&self) -> &dyn Kernels {
        self
    }

    fn color_planes(&self, rgba: &[u8], width: u32, height: u32) -> ColorPlanes {
        color::color_planes(rgba, width, height)
    }

    fn gaussian_blur(&self, p: &Plane, sigma: f32) -> Plane {
        gaussian::gaussian_blur(p, sigma)
    }

    fn sobel_magnitude(&self, p: &Plane) -> Plane {
        sobel::sobel_magnitude(p)
    }

    fn erode(&self, m: &Mask, n: u32) -> Mask {
        morphology::erode(m, n)
    }

    fn dilate(&self, m: &Mask, n: u32) -> Mask {
        morphology::dilate(m, n)
    }

    fn median(&self, p: &Plane, n: u32) -> Plane {
        median::median(p, n)
    }

    fn frame_difference(
        &self,
        prev: &Plane,
        cur: &Plane,
        cam: &CameraMotion,
        threshold: f32,
    ) -> Mask {
        frame_diff::frame_difference(prev, cur, cam, threshold)
    }

    fn integral_projections(&self, p: &Plane, window: Rect) -> (Vec<f32>, Vec<f32>) {
        projections::integral_projections(p, window)
    }

    fn grow_mask(&self, planes: &ColorPlanes, params: &GrowParams, roi: Option<&Mask>) -> Mask {
        grow::grow_mask(planes, params, roi)
    }

    fn label_components(&self, m: &Mask, eight: bool) -> Components {
        ccl::label_components(m, eight)
    }

    fn hough_circles(
        &self,
        p: &Plane,
        window: Rect,
        radii: HoughRadii,
        grad_threshold: f32,
    ) -> Vec<u32> {
        hough::hough_circles(p, window, radii, grad_threshold)
    }

    fn score_probes(&self, fields: &FieldStack, batch: &ProbeBatch) -> Vec<SlotSum> {
        probes::score_probes(fields, batch)
    }

    fn relax_dm(&self, mesh: &SpringMesh, params: &DmParams) -> Relaxed {
        relax::dm(mesh, params)
    }

    fn relax_eom(
        &self,
        mesh: &SpringMesh,
        start: &[[f32; 2]],
        colours: &ColourSets,
        params: &EomParams,
    ) -> Relaxed {
        relax::eom_coloured(mesh, start, &colours.offsets, &colours.order, params)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trait_defaults_compose_cpu_kernels() {
        let k = CpuKernels;
        assert_eq!(k.name(), "cpu");
        let mut m = Mask::new(16, 16);
        for y in 2..10 {
            for x in 2..10 {
                m.set(x, y, true);
            }
        }
        m.set(5, 5, false); // hole, filled by closing
        m.set(15, 0, true); // speck, removed by opening
        let closed = k.close(&m, 3);
        assert!(closed.get(5, 5));
        let opened = k.open(&closed, 3);
        assert!(!opened.get(15, 0));
        assert_eq!(opened.count(), 64);
    }

    #[test]
    fn empty_images_do_not_panic() {
        let k = CpuKernels;
        let p = Plane::new(0, 0);
        let m = Mask::new(0, 0);
        assert!(k.color_planes(&[], 0, 0).y.data.is_empty());
        assert!(k.gaussian_blur(&p, 2.0).data.is_empty());
        assert!(k.sobel_magnitude(&p).data.is_empty());
        assert!(k.erode(&m, 3).data.is_empty());
        assert!(k.dilate(&m, 3).data.is_empty());
        assert!(k.median(&p, 3).data.is_empty());
        assert!(k
            .frame_difference(&p, &p, &CameraMotion::default(), 1.0)
            .data
            .is_empty());
        let (r, c) = k.integral_projections(&p, Rect::new(0, 0, 3, 3));
        assert!(r.is_empty() && c.is_empty());
        let planes = k.color_planes(&[], 0, 0);
        let params = GrowParams {
            seed: [0.0; 3],
            weights: [1.0; 3],
            threshold: 1.0,
        };
        assert!(k.grow_mask(&planes, &params, None).data.is_empty());
        let comp = k.label_components(&m, true);
        assert!(comp.labels.is_empty() && comp.blobs.is_empty());
    }
}
