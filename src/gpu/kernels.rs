//! The image kernels of the analysis, as one trait with two implementations: the plain-Rust
//! references in `gpu::cpu` (`CpuKernels`) and the WGSL dispatches in `gpu::dispatch`
//! (`GpuKernels`). The doc of each method is the contract both follow; tests in
//! `tests/gpu_vs_cpu.rs` run both on lavapipe and compare.

pub use super::cpu::hough::HoughRadii;
use super::cpu::net::Graph;
pub use super::cpu::texture::{BlendParams, Patch, WarpSample};
use super::types::{
    CameraMotion, ColorPlanes, Components, DmParams, EomParams, FieldStack, Mask, Plane,
    ProbeBatch, Rect, Relaxed, SlotSum, SpringMesh,
};

/// Seed colour and threshold for chessboard-distance region growing (eq. 3.9).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GrowParams {
    /// Seed colour (y, u, v) in the 0..255 scale of `ColorPlanes`.
    pub seed: [f32; 3],
    /// Per-component weights; the thesis uses (1/4, 1, 1).
    pub weights: [f32; 3],
    /// Pixel passes when `max_c(w_c * |p_c - seed_c|) <= threshold`.
    pub threshold: f32,
}

pub trait Kernels: Send + Sync {
    /// Short name for logs and benches ("cpu", "gpu:llvmpipe ...").
    fn name(&self) -> String;

    /// The kernels to use on small crops (the organ localization calls them dozens of times a
    /// frame on a few thousand pixels); by default these same kernels.
    fn for_crops(&self) -> &dyn Kernels;

    /// Where each kernel runs, one line a kind, for routed backends (`RoutedKernels`).
    fn routing(&self) -> Option<String> {
        None
    }

    /// RGBA8 (row-major, 4 bytes a pixel, alpha ignored) to Y, U, V (BT.601 full range:
    /// y = .299r + .587g + .114b; u = 128 + (-.168736r - .331264g + .5b);
    /// v = 128 + (.5r - .418688g - .081312b)), HSV hue in [0,1) and saturation (see ColorPlanes).
    fn color_planes(&self, rgba: &[u8], width: u32, height: u32) -> ColorPlanes;

    /// Separable Gaussian low-pass, kernel radius `ceil(3 sigma)`, weights normalised to sum 1,
    /// clamp-to-edge borders. `sigma <= 0` returns a copy.
    fn gaussian_blur(&self, p: &Plane, sigma: f32) -> Plane;

    /// 3x3 Sobel gradient magnitude sqrt(gx^2 + gy^2), clamp-to-edge, divided by its maximum
    /// over the image so the result is in [0, 1] (all zero for a flat image).
    fn sobel_magnitude(&self, p: &Plane) -> Plane;

    /// Binary erosion with an n x n square mask (n odd, eq. 3.7): 1 where every pixel of the
    /// window is 1. The window is clipped to the image (outside pixels are ignored), so an
    /// all-ones image stays all ones.
    fn erode(&self, m: &Mask, n: u32) -> Mask;

    /// Binary dilation with an n x n square mask (eq. 3.8), window clipped to the image.
    fn dilate(&self, m: &Mask, n: u32) -> Mask;

    /// Opening = erosion then dilation, same n.
    fn open(&self, m: &Mask, n: u32) -> Mask {
        self.dilate(&self.erode(m, n), n)
    }

    /// Closing = dilation then erosion, same n.
    fn close(&self, m: &Mask, n: u32) -> Mask {
        self.erode(&self.dilate(m, n), n)
    }

    /// n x n median (n odd, n <= 7), window clipped to the image; for an even count of
    /// in-image samples the lower of the two middle values.
    fn median(&self, p: &Plane, n: u32) -> Plane;

    /// Background-compensated, thresholded frame difference (§3.2.1–3.2.2). For each pixel
    /// (x_t, y_t) of `cur` (relative to (cx, cy)), eqs. 3.5–3.6 give (x_{t-1}, y_{t-1}) in `prev`;
    /// `prev` is sampled there bilinearly (clamp-to-edge). Output 1 where |cur - prev'| > threshold
    /// and the source point lies inside `prev` (points that left the view are 0). With
    /// alpha = gamma = 0 this is the plain frame difference.
    fn frame_difference(
        &self,
        prev: &Plane,
        cur: &Plane,
        cam: &CameraMotion,
        threshold: f32,
    ) -> Mask;

    /// Integral projections of `p` over the (image-clamped) window: `rows[j]` = sum over x of
    /// p(x, top + j) (the horizontal projection, eq. 3.23), `cols[i]` = sum over y of p(left + i, y)
    /// (the vertical projection, eq. 3.22). Empty vectors for an empty window.
    fn integral_projections(&self, p: &Plane, window: Rect) -> (Vec<f32>, Vec<f32>);

    /// Region-growing candidate mask: 1 where `roi` is 1 (or everywhere when `roi` is None) and
    /// the weighted chessboard distance (eq. 3.9) of (y, u, v) to the seed is <= threshold.
    fn grow_mask(&self, planes: &ColorPlanes, params: &GrowParams, roi: Option<&Mask>) -> Mask;

    /// Connected components of the 1-pixels, 8-connected when `eight` else 4-connected; labels
    /// and per-blob area / centroid / inclusive bbox (see `Components`).
    fn label_components(&self, m: &Mask, eight: bool) -> Components;

    /// Gradient-based Hough transform for dark circles over the (image-clamped) window: every
    /// pixel whose 3x3 Sobel magnitude (unnormalised) is >= `grad_threshold` votes once per
    /// radius at `round(p - r * g / |g|)` (round = floor(v + 0.5)); the result is
    /// `acc[(i * wh + y) * ww + x]` (window coordinates), votes outside the window dropped.
    fn hough_circles(
        &self,
        p: &Plane,
        window: Rect,
        radii: HoughRadii,
        grad_threshold: f32,
    ) -> Vec<u32>;

    /// Scores a batch of template candidates: for candidate c and slot s, the count, sum and
    /// sum of squares of the fields sampled (bilinear, clamp-to-edge) at c's probes of slot s;
    /// `out[c * slots + s]`. Probes with a layer or slot out of range are skipped.
    fn score_probes(&self, fields: &FieldStack, batch: &ProbeBatch) -> Vec<SlotSum>;

    /// Coarse adaptation (thesis eqs. 4.1–4.7): explicit Euler on every free node at once from
    /// `mesh.positions` with zero velocities, until every free node's |v| < v_threshold and
    /// |a| < a_threshold, or max_steps (see `cpu::relax::dm`).
    fn relax_dm(&self, mesh: &SpringMesh, params: &DmParams) -> Relaxed;

    /// Fine adaptation (eqs. 4.12–4.13) in graph-colour order: `colours` is
    /// `[offsets of each colour..., count]` followed by the free nodes grouped by colour, no
    /// two of one colour neighbours (see `cpu::relax::eom_coloured`).
    fn relax_eom(
        &self,
        mesh: &SpringMesh,
        start: &[[f32; 2]],
        colours: &ColourSets,
        params: &EomParams,
    ) -> Relaxed;

    /// Texture normalization (eqs. 5.1–5.4): Y, U, V of frame k (RGBA8) bilinearly at
    /// Σ wᵢ·vertices[vᵢ] for every sample (see `cpu::texture::warp_texture`).
    fn warp_texture(
        &self,
        rgba: &[u8],
        width: u32,
        height: u32,
        vertices: &[[f32; 2]],
        samples: &[WarpSample],
    ) -> Vec<[f32; 3]> {
        super::cpu::texture::warp_texture(rgba, width, height, vertices, samples)
    }

    /// Active textures put back on the first-frame texture (eqs. 5.10–5.11, the 3×3 low-pass
    /// on the transition band; see `cpu::texture::blend_patches`).
    fn blend_patches(
        &self,
        base: &[u8],
        width: u32,
        height: u32,
        patches: &[Patch],
        params: &BlendParams,
    ) -> Vec<u8> {
        super::cpu::texture::blend_patches(base, width, height, patches, params)
    }

    /// A tensor graph (the face-mesh network, `cpu::net`) on an NHWC input of its
    /// `input_shape()`: the outputs in file order, as `Graph::run` computes them (the GPU's
    /// sums in another order, so within float rounding). Errors only for an input of the
    /// wrong size.
    fn run_net(&self, net: &Graph, input: &[f32]) -> anyhow::Result<Vec<Vec<f32>>> {
        net.run(input)
    }
}

/// Free nodes grouped by graph colour: `order[offsets[c]..offsets[c + 1]]` is colour c.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColourSets {
    pub offsets: Vec<u32>,
    pub order: Vec<u32>,
}
