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
        let texture = image::load_from_memory_with_format(png, image::ImageFormat::Png)
            .context("model texture")?;
        if texture.width() > MAX_TEXTURE_SIDE || texture.height() > MAX_TEXTURE_SIDE {
            bail!(
                "model texture {}x{} is too large",
                texture.width(),
                texture.height()
            );
        }
        Ok(Self {
            mesh,
            positions: header.positions.into_iter().map(Vec3::from_array).collect(),
            uvs: header.uvs.into_iter().map(Vec2::from_array).collect(),
            texture: texture.to_rgba8(),
            source: header.source,
        })
    }
}
