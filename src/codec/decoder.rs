//! The receiver (thesis §5.5): the reference texture with the decoded active textures blended
//! in (eqs. 5.10–5.11), mapped on the decoded mesh and rendered over the reference frame.
//! A frame that is lost or damaged is concealed by holding the last good output.

use std::io::Cursor;
use std::sync::Arc;

use anyhow::{anyhow, bail, Result};
use glam::{Vec2, Vec3};
use image::RgbaImage;

use super::packet::{open_setup, FaceParams, FrameLayout, FrameParams};
use super::pca::dequantize;
use super::setup::{Setup, MAX_SIDE};
use super::toi;
use crate::gpu::kernels::{Kernels, Patch};
use crate::render::{MeshDraw, MeshRenderer};

pub struct Decoder {
    pub setup: Setup,
    layout: FrameLayout,
    reference: RgbaImage,
    uvs: Vec<Vec2>,
    triangles: Vec<[u32; 3]>,
    renderer: Option<Arc<MeshRenderer>>,
    last: RgbaImage,
    /// The head-region grid: node texture coordinates and triangles.
    grid: Vec<Vec2>,
    grid_triangles: Vec<[u32; 3]>,
    /// The output before `last` (what a gap before the newest frame holds).
    before: RgbaImage,
}

/// Decodes the reference JPEG, refusing sizes other than the setup's before allocating.
pub fn decode_reference(jpeg: &[u8], width: u32, height: u32) -> Result<RgbaImage> {
    let mut r = image::ImageReader::with_format(Cursor::new(jpeg), image::ImageFormat::Jpeg);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_SIDE);
    limits.max_image_height = Some(MAX_SIDE);
    r.limits(limits);
    let img = r
        .decode()
        .map_err(|e| anyhow!("setup: reference frame does not decode: {e}"))?
        .to_rgba8();
    if img.dimensions() != (width, height) {
        bail!(
            "setup: reference frame is {}x{}, the stream {width}x{height}",
            img.width(),
            img.height()
        );
    }
    Ok(img)
}

impl Decoder {
    pub fn new(setup_packet: &[u8], renderer: Option<Arc<MeshRenderer>>) -> Result<Self> {
        let setup = Setup::from_bytes(&open_setup(setup_packet)?)?;
        Self::from_setup(setup, renderer)
    }

    pub fn from_setup(setup: Setup, renderer: Option<Arc<MeshRenderer>>) -> Result<Self> {
        let reference = decode_reference(&setup.reference_jpeg, setup.width, setup.height)?;
        let size = Vec2::new(setup.width as f32, setup.height as f32);
        let uvs = setup
            .motion
            .reference
            .iter()
            .map(|p| (*p + Vec2::splat(0.5)) / size)
            .collect();
        let triangles = crate::model::FaceMesh::generic().triangles;
        let (gx, gy) = (32u32, 24u32);
        let mut grid = Vec::new();
        for j in 0..=gy {
            for i in 0..=gx {
                grid.push(Vec2::new(i as f32 / gx as f32, j as f32 / gy as f32));
            }
        }
        let mut grid_triangles = Vec::new();
        for j in 0..gy {
            for i in 0..gx {
                let a = j * (gx + 1) + i;
                let (b, c, d) = (a + 1, a + gx + 1, a + gx + 2);
                grid_triangles.push([a, b, d]);
                grid_triangles.push([a, d, c]);
            }
        }
        Ok(Self {
            grid,
            grid_triangles,
            layout: setup.layout(),
            last: reference.clone(),
            before: reference.clone(),
            setup,
            reference,
            uvs,
            triangles,
            renderer,
        })
    }

    pub fn layout(&self) -> &FrameLayout {
        &self.layout
    }

    pub fn reference(&self) -> &RgbaImage {
        &self.reference
    }

    /// The output held for a lost frame.
    pub fn hold(&self) -> RgbaImage {
        self.last.clone()
    }

    /// The last good output before the newest decoded frame: what frames lost just before
    /// it show.
    pub fn hold_before(&self) -> RgbaImage {
        self.before.clone()
    }

    /// Decodes one frame packet; on error the caller conceals with `hold`.
    pub fn frame(&mut self, k: &dyn Kernels, packet: &[u8]) -> Result<(u8, RgbaImage)> {
        let p = FrameParams::read(packet, &self.layout)?;
        let img = self.synthesize(k, &p)?;
        self.before = std::mem::replace(&mut self.last, img.clone());
        Ok((p.seq, img))
    }

    /// The decoded mesh of a frame (image positions and depth).
    pub fn mesh(&self, f: &FaceParams) -> Vec<Vec3> {
        self.setup.motion.decode_mesh(&f.pose, &f.motion)
    }

    /// The decoded active textures of a frame as patches on the reference image.
    pub fn patches(&self, f: &FaceParams) -> Vec<Patch> {
        let mut out = Vec::new();
        for (a, levels) in f.textures.iter().enumerate() {
            let (Some(levels), Some((basis, mirrored))) = (levels, self.setup.basis_of(a)) else {
                continue;
            };
            let y: Vec<f32> = levels
                .iter()
                .zip(&basis.sigma)
                .map(|(&l, &s)| dequantize(l as u32, s))
                .collect();
            let pl = &self.setup.areas[a].placement;
            let mut x = basis.reconstruct(&y);
            if mirrored {
                x = toi::mirror(pl, &x);
            }
            out.push(Patch {
                rect: pl.rect,
                size: pl.size,
                rgb: toi::to_rgb(pl, &x),
            });
        }
        out
    }

    /// The reference texture with a frame's active textures blended in (§5.5).
    pub fn texture(&self, k: &dyn Kernels, f: &FaceParams) -> Result<RgbaImage> {
        let patches = self.patches(f);
        if patches.is_empty() {
            return Ok(self.reference.clone());
        }
        let (w, h) = self.reference.dimensions();
        let px = k.blend_patches(self.reference.as_raw(), w, h, &patches, &self.setup.blend);
        RgbaImage::from_raw(w, h, px).ok_or_else(|| anyhow!("blend output of a wrong size"))
    }

    pub fn synthesize(&self, k: &dyn Kernels, p: &FrameParams) -> Result<RgbaImage> {
        let Some(f) = &p.face else {
            return Ok(self.reference.clone());
        };
        let face = self.mesh(f);
        if face.iter().any(|v| !v.is_finite()) {
            bail!(
                "frame {}: the mesh does not decode to finite positions",
                p.seq
            );
        }
        let texture = self.texture(k, f)?;
        // One draw: the head-region grid behind, the face mesh in front.
        let far = -2.0 * face.iter().map(|v| v.z.abs()).fold(1.0, f32::max);
        let mut positions = self.head_region(f, far);
        let base = positions.len() as u32;
        positions.extend_from_slice(&face);
        let mut uvs = self.grid.clone();
        uvs.extend_from_slice(&self.uvs);
        let mut triangles = self.grid_triangles.clone();
        triangles.extend(self.triangles.iter().map(|t| t.map(|i| i + base)));
        let draw = MeshDraw {
            positions: &positions,
            uvs: &uvs,
            triangles: &triangles,
        };
        let rendered = match &self.renderer {
            Some(r) => r.render(&draw, &texture, &self.reference)?,
            None => crate::render::raster::rasterize(&draw, &texture, &self.reference),
        };
        Ok(rendered.image)
    }

    /// The head around the mesh (hair, ears, neck) carried by the frame's pose, fading to the
    /// still background: the nodes of a grid over the frame (at depth `z`) moved by
    /// w·(S(p) − p), w = 1 within 1.3 face radii of the face centre and 0 beyond 2.2. Without
    /// it the mesh's edge is a seam between a moving face and a frozen head.
    pub fn head_region(&self, f: &FaceParams, z: f32) -> Vec<Vec3> {
        let m = &self.setup.motion;
        let pose = m.pose(&f.pose);
        let (w, h) = (self.setup.width as f32, self.setup.height as f32);
        let c = m.centre;
        let reach = m
            .reference
            .iter()
            .fold(Vec2::splat(1.0), |a, p| a.max((*p - c).abs()));
        self.grid
            .iter()
            .map(|uv| {
                let p = *uv * Vec2::new(w, h) - Vec2::splat(0.5);
                let r = ((p - c) / reach).length();
                let t = ((2.2 - r) / (2.2 - 1.3)).clamp(0.0, 1.0);
                let wgt = t * t * (3.0 - 2.0 * t);
                (p + wgt * (pose.apply(c, p) - p)).extend(z)
            })
            .collect()
    }
}

#[cfg(test)]
mod debug_tests {
    /// Writes the synthesized textures of a stream (set FACECALL_DEBUG_FCV to a .fcv).
    #[test]
    #[ignore]
    fn dump_textures() {
        let Ok(path) = std::env::var("FACECALL_DEBUG_FCV") else {
            return;
        };
        let s = crate::codec::fcv::read_file(std::path::Path::new(&path)).unwrap();
        let d = super::Decoder::new(&s.setup, None).unwrap();
        let orig = std::env::var("FACECALL_DEBUG_Y4M").ok();
        let mut reader = orig.map(|o| crate::capture::Y4mReader::open(o).unwrap());
        let mesh = crate::model::FaceMesh::generic();
        let mut r0 = d.reference().clone();
        for a in &d.setup.areas {
            let [x0, y0, x1, y1] = a.placement.rect;
            eprintln!(
                "{:?} rect {:?} grid {:?} coeffs {}",
                a.placement.area, a.placement.rect, a.placement.size, a.coeffs
            );
            let c = [
                glam::Vec2::new(x0, y0),
                glam::Vec2::new(x1, y0),
                glam::Vec2::new(x1, y1),
                glam::Vec2::new(x0, y1),
            ];
            for k in 0..4 {
                crate::render::overlay::line(&mut r0, c[k], c[(k + 1) % 4], [255, 255, 0, 255]);
            }
        }
        r0.save("/tmp/toi_rects.png").unwrap();
        for (i, p) in s.frames.iter().enumerate() {
            let frame = reader.as_mut().map(|r| {
                use crate::capture::FrameSource;
                r.next_frame().unwrap().unwrap()
            });
            if i % 10 != 0 {
                continue;
            }
            let f = crate::codec::packet::FrameParams::read(p, d.layout()).unwrap();
            if let Some(face) = &f.face {
                let t = d.texture(&crate::gpu::cpu::CpuKernels, face).unwrap();
                t.save(format!("/tmp/tex_{i:03}.png")).unwrap();
                if let Some(fr) = frame {
                    let mut img = image::RgbaImage::from_raw(fr.width, fr.height, fr.rgba).unwrap();
                    let pts: Vec<glam::Vec2> = d.mesh(face).iter().map(|v| v.truncate()).collect();
                    crate::render::overlay::wireframe(
                        &mut img,
                        &pts,
                        &mesh.edges,
                        [0, 255, 0, 255],
                    );
                    img.save(format!("/tmp/wire_{i:03}.png")).unwrap();
                }
            }
        }
    }
}
