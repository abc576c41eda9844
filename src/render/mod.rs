//! Drawing the textured face mesh: the wgpu renderer (`gpu`, offscreen now, the app's window
//! later) and its plain-Rust twin (`raster`), which is also the path when no adapter exists.
//! Nothing here knows about UI types, so headless decode, tests and the app share it.

pub mod gpu;
pub mod overlay;
pub mod paint;
pub mod raster;

use glam::{Vec2, Vec3};
use image::RgbaImage;

pub use gpu::MeshRenderer;
pub use raster::rasterize;

/// A mesh to draw: positions in image pixels (x right, y down, pixel centres at integers) with
/// z towards the camera in the same units (nearer wins), texture coordinates in 0..1 of the
/// texture (u right, v down), triangles.
#[derive(Clone, Copy, Debug)]
pub struct MeshDraw<'a> {
    pub positions: &'a [Vec3],
    pub uvs: &'a [Vec2],
    pub triangles: &'a [[u32; 3]],
}

impl MeshDraw<'_> {
    /// Triangles whose indices are all in range (a draw never reads past its vertices).
    pub fn valid_triangles(&self) -> impl Iterator<Item = &[u32; 3]> {
        let n = self.positions.len().min(self.uvs.len()) as u32;
        self.triangles
            .iter()
            .filter(move |t| t.iter().all(|&i| i < n))
    }

    /// Depth scale mapping z to the depth buffer's 0..1 with room on both sides.
    pub fn depth_scale(&self) -> f32 {
        let m = self
            .positions
            .iter()
            .map(|p| p.z.abs())
            .fold(0f32, f32::max);
        if m > 0.0 {
            0.25 / m
        } else {
            1.0
        }
    }
}

/// A mesh with everything it is drawn with, owned and shareable: what a decoder hands a
/// window to draw on the window's own device.
#[derive(Clone, Debug)]
pub struct FaceScene {
    pub positions: Vec<Vec3>,
    pub uvs: std::sync::Arc<Vec<Vec2>>,
    pub triangles: std::sync::Arc<Vec<[u32; 3]>>,
    pub texture: std::sync::Arc<RgbaImage>,
    /// What the mesh is drawn over (the frame's size).
    pub background: std::sync::Arc<RgbaImage>,
}

impl FaceScene {
    pub fn draw(&self) -> MeshDraw<'_> {
        MeshDraw {
            positions: &self.positions,
            uvs: &self.uvs,
            triangles: &self.triangles,
        }
    }
}

/// A rendered frame: the image (the background where the mesh is not) and which pixels the
/// mesh covers (the face footprint quality is measured over).
#[derive(Clone, Debug)]
pub struct Rendered {
    pub image: RgbaImage,
    pub coverage: Vec<bool>,
}

// The renderer a compute choice implies lives with the renderer, so the kernels need not know
// about drawing.
impl crate::gpu::Choice {
    /// The wgpu mesh renderer; None (the CPU rasterizer) on the CPU or when no adapter opens.
    pub fn renderer(self) -> Option<std::sync::Arc<MeshRenderer>> {
        let crate::gpu::Choice::Gpu { software, .. } = self else {
            return None;
        };
        let ctx = crate::gpu::context::GpuContext::new(software).ok()?;
        match MeshRenderer::new(std::sync::Arc::new(ctx)) {
            Ok(r) => Some(std::sync::Arc::new(r)),
            Err(e) => {
                tracing::warn!("render: {e}; drawing on the CPU");
                None
            }
        }
    }
}
