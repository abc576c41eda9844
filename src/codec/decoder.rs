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
        Ok(Self {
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
        let m = &self.setup.motion;
        let flat = m.decode(&f.pose, &f.motion);
        let s = m.scale(&f.pose);
        flat.iter()
            .zip(&self.setup.depth)
            .map(|(p, z)| p.extend(z * s))
            .collect()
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

    pub fn synthesize(&self, k: &dyn Kernels, p: &FrameParams) -> Result<RgbaImage> {
        let Some(f) = &p.face else {
            return Ok(self.reference.clone());
        };
        let positions = self.mesh(f);
        if positions.iter().any(|v| !v.is_finite()) {
            bail!(
                "frame {}: the mesh does not decode to finite positions",
                p.seq
            );
        }
        let patches = self.patches(f);
        let texture = if patches.is_empty() {
            self.reference.clone()
        } else {
            let (w, h) = self.reference.dimensions();
            let px = k.blend_patches(self.reference.as_raw(), w, h, &patches, &self.setup.blend);
            RgbaImage::from_raw(w, h, px).ok_or_else(|| anyhow!("blend output of a wrong size"))?
        };
        let draw = MeshDraw {
            positions: &positions,
            uvs: &self.uvs,
            triangles: &self.triangles,
        };
        let rendered = match &self.renderer {
            Some(r) => r.render(&draw, &texture, &self.reference)?,
            None => crate::render::raster::rasterize(&draw, &texture, &self.reference),
        };
        Ok(rendered.image)
    }
}
