//! A person's face model: the generic topology with that person's neutral vertex positions and
//! texture (thesis ch. 2), and its file, `.fcm`.
//!
//! `.fcm` layout: the 8 bytes `FCMODEL1`, a little-endian u32 length and that many bytes of
//! JSON (`ModelHeader`), a u32 length and a PNG (the texture). Every length is bounded and
//! checked against the file, so a truncated or hostile file is a one-line error.

use std::path::Path;

use anyhow::{bail, Context, Result};
use glam::{Vec2, Vec3};
use image::RgbaImage;
use serde::{Deserialize, Serialize};

use super::mesh::FaceMesh;

const MAGIC: &[u8; 8] = b"FCMODEL1";
const MAX_JSON: usize = 16 << 20;
const MAX_PNG: usize = 64 << 20;
const MAX_TEXTURE_SIDE: u32 = 4096;

/// The individual model. `positions` are in the generic model's frame (x right, y up, z towards
/// the camera) and units: scaled so the outer eye corners (iBUG 36, 45) are as far apart as in
/// the generic mesh, so the generic spring lengths and thresholds carry over.
#[derive(Clone, Debug)]
pub struct FaceModel {
    pub mesh: FaceMesh,
    pub positions: Vec<Vec3>,
    pub texture: RgbaImage,
    /// Per vertex, where it lies in `texture` (0..1, v down).
    pub uvs: Vec<Vec2>,
    /// How it was made: "generic", "video", "two-view".
    pub source: String,
}

#[derive(Serialize, Deserialize)]
struct ModelHeader {
    format: String,
    version: u32,
    source: String,
    vertices: usize,
    positions: Vec<[f32; 3]>,
    uvs: Vec<[f32; 2]>,
}

impl FaceModel {
    /// The generic mesh as a model, with a flat grey texture (what `--model generic` adapts).
    pub fn generic() -> Self {
        let mesh = FaceMesh::generic();
        Self {
            positions: mesh.positions.clone(),
            uvs: mesh.uvs.clone(),
            texture: RgbaImage::from_pixel(4, 4, image::Rgba([160, 160, 160, 255])),
            source: "generic".into(),
            mesh,
        }
    }

    /// Brings `positions` to the generic frame's scale (outer eye corners as far apart as the
    /// generic mesh's) and centres them between the eyes like the generic.
    pub fn normalise(&mut self) {
        let lm = |p: &[Vec3], i: usize| p[self.mesh.landmarks[i] as usize];
        let g = &self.mesh.positions;
        let d_ref = lm(g, 36).distance(lm(g, 45));
        let d = lm(&self.positions, 36).distance(lm(&self.positions, 45));
        if !(d > 1e-6 && d.is_finite()) {
            return;
        }
        let s = d_ref / d;
        let c_ref = (lm(g, 36) + lm(g, 45)) * 0.5;
        let c = (lm(&self.positions, 36) + lm(&self.positions, 45)) * 0.5;
        for p in &mut self.positions {
            *p = (*p - c) * s + c_ref;
        }
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let header = ModelHeader {
            format: "facecall face model".into(),
            version: 1,
            source: self.source.clone(),
            vertices: self.positions.len(),
            positions: self.positions.iter().map(|p| p.to_array()).collect(),
            uvs: self.uvs.iter().map(|t| t.to_array()).collect(),
        };
        let json = serde_json::to_vec(&header)?;
        let mut png = Vec::new();
        self.texture
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .context("encoding the model texture")?;
        let mut out = Vec::with_capacity(16 + json.len() + png.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        out.extend_from_slice(&(png.len() as u32).to_le_bytes());
        out.extend_from_slice(&png);
        std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
    }

    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("{} is not a usable .fcm", path.display()))
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        if bytes.len() < 12 || &bytes[..8] != MAGIC {
            bail!("not a facecall face model (bad magic)");
        }
        let mut at = 8;
        let mut chunk = |max: usize, what: &str| -> Result<&[u8]> {
            let Some(len) = bytes.get(at..at + 4) else {
                bail!("truncated before the {what}");
            };
            let len = u32::from_le_bytes([len[0], len[1], len[2], len[3]]) as usize;
            if len > max {
                bail!("{what} of {len} bytes is over the limit of {max}");
            }
            let Some(data) = bytes.get(at + 4..at + 4 + len) else {
                bail!("truncated {what}");
            };
            at += 4 + len;
            Ok(data)
        };
        let json = chunk(MAX_JSON, "header")?;
        let header: ModelHeader = serde_json::from_slice(json).context("model header")?;
        let png = chunk(MAX_PNG, "texture")?;
        if header.format != "facecall face model" || header.version != 1 {
            bail!(
                "unsupported model format {:?} version {}",
                header.format,
                header.version
            );
        }
        let mesh = FaceMesh::generic();
        if header.vertices != mesh.len()
            || header.positions.len() != mesh.len()
            || header.uvs.len() != mesh.len()
        {
            bail!(
                "model has {} vertices, this build's face mesh has {}",
                header.positions.len(),
                mesh.len()
            );
        }
        if header
            .positions
            .iter()
            .flatten()
            .chain(header.uvs.iter().flatten())
            .any(|v| !v.is_finite())
        {
            bail!("model has non-finite coordinates");
        }
        let positions: Vec<Vec3> = header.positions.into_iter().map(Vec3::from_array).collect();
        let uvs: Vec<Vec2> = header.uvs.into_iter().map(Vec2::from_array).collect();
        check_shape(&mesh, &positions)?;
        if let Some((i, uv)) = uvs
            .iter()
            .enumerate()
            .find(|(_, t)| !(UV_RANGE.contains(&t.x) && UV_RANGE.contains(&t.y)))
        {
            bail!(
                "vertex {i}'s texture coordinates ({}, {}) lie far outside its texture",
                uv.x,
                uv.y
            );
        }
        let texture = decode_texture(png)?;
        Ok(Self {
            mesh,
            positions,
            uvs,
            texture,
            source: header.source,
        })
    }
}

/// Texture coordinates a model may hold: its texture, and as much again around it (a face
/// enrolled at the frame's edge reaches past its crop; clamped when sampled).
const UV_RANGE: std::ops::RangeInclusive<f32> = -1.0..=2.0;

/// A model's vertices are in the generic frame (`FaceModel::normalise`): the outer eye
/// corners as far apart as the generic's, and the head no larger than a few of the generic's.
/// Anything else (all zeros, a scaled-up or scattered mesh) is no face the adaptation can fit.
fn check_shape(mesh: &FaceMesh, positions: &[Vec3]) -> Result<()> {
    let g = &mesh.positions;
    let corners =
        |p: &[Vec3]| p[mesh.landmarks[36] as usize].distance(p[mesh.landmarks[45] as usize]);
    let ratio = corners(positions) / corners(g);
    if !(0.5..=2.0).contains(&ratio) {
        bail!(
            "its outer eye corners are {ratio:.3} times the generic model's distance apart \
             (a saved model has 1): not a face in the model's frame"
        );
    }
    let centre = g.iter().copied().sum::<Vec3>() / g.len() as f32;
    let radius = g.iter().map(|p| p.distance(centre)).fold(0.0, f32::max);
    if let Some(i) = positions
        .iter()
        .position(|p| p.distance(centre) > 4.0 * radius)
    {
        bail!(
            "vertex {i} lies {:.1} head radii from the face's centre",
            positions[i].distance(centre) / radius
        );
    }
    Ok(())
}

/// The PNG, its declared size checked before a pixel is decoded (a small file can declare a
/// huge image).
fn decode_texture(png: &[u8]) -> Result<RgbaImage> {
    let reader =
        || image::ImageReader::with_format(std::io::Cursor::new(png), image::ImageFormat::Png);
    let (w, h) = reader().into_dimensions().context("model texture")?;
    if w > MAX_TEXTURE_SIDE || h > MAX_TEXTURE_SIDE {
        bail!("model texture {w}x{h} is too large (at most {MAX_TEXTURE_SIDE} a side)");
    }
    let mut limits = image::Limits::default();
    // The decoded image and the decoder's own buffers: a stream that grows past what its
    // header declared stops there.
    limits.max_alloc = Some(3 * 4 * (w as u64) * (h as u64) + (1 << 20));
    let mut r = reader();
    r.limits(limits);
    Ok(r.decode().context("model texture")?.to_rgba8())
}
