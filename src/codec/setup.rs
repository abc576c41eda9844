//! The setup packet's contents: the stream's size and rate, the reference frame (JPEG: the
//! texture and the background), the reference mesh, the motion coder, and each area's placement,
//! eigen textures and blending. The decoder has exactly the bases the encoder used: they travel
//! here, quantized, and the encoder codes with the quantized copies.

use anyhow::{bail, Result};
use glam::Vec2;

use super::motion::{MotionBasis, MotionCoder};
use super::packet::{FrameLayout, Put, Reader};
use super::pca::Basis;
use super::toi::{Placement, AREAS};
use crate::gpu::kernels::{BlendParams, WarpSample};

/// Largest frame side the decoder accepts.
pub const MAX_SIDE: u32 = 4096;
const MAX_DIM: usize = 200_000;
/// Highest frame rate a stream may declare: a bound on every count derived from time (the
/// decoder's tail, a day's frames).
pub const MAX_FPS: f64 = 1000.0;
/// Longest stream a setup may count frames for, seconds (a day): past that a count is not a
/// recording but a claim, and a decoder would write for it.
pub const MAX_STREAM_SECONDS: f64 = 86_400.0;

/// Checks a stream's declared rate and frame count (0: open-ended), so nothing downstream
/// writes or waits for more than a day's frames at a sane rate.
pub fn check_rate_and_count(fps_num: u32, fps_den: u32, frames: u32) -> Result<()> {
    if fps_num == 0 || fps_den == 0 {
        bail!("setup: frame rate {fps_num}/{fps_den}");
    }
    let fps = fps_num as f64 / fps_den as f64;
    if fps > MAX_FPS {
        bail!("setup: a frame rate of {fps:.0} fps (at most {MAX_FPS:.0})");
    }
    if frames as f64 > MAX_STREAM_SECONDS * fps {
        bail!(
            "setup: {frames} frames is {:.1} days at {fps:.2} fps; a stream counts at most a day",
            frames as f64 / fps / 86_400.0
        );
    }
    Ok(())
}

#[derive(Clone, Debug, PartialEq)]
pub struct AreaCoder {
    pub placement: Placement,
    /// Its own eigen textures; None for a mirrored area (it uses its partner's) or an area
    /// never updated.
    pub basis: Option<Basis>,
    /// Most coefficients a frame may carry (0: never updated).
    pub coeffs: u8,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Setup {
    pub width: u32,
    pub height: u32,
    pub fps_num: u32,
    pub fps_den: u32,
    /// Frames in the stream (0: open-ended, a call).
    pub frames: u32,
    pub reference_jpeg: Vec<u8>,
    /// Reference mesh depth (the image positions are `motion.reference`).
    pub depth: Vec<f32>,
    pub motion: MotionCoder,
    pub areas: Vec<AreaCoder>,
    pub blend: BlendParams,
    /// Frames may send any area's texture as a residual against the reference
    /// (`codec::residual`); streams written before residuals have none.
    pub residual: bool,
    /// Frames may carry blocks of the frame over the synthesis (`codec::novelty`); streams
    /// written before the layer have none.
    pub novelty: bool,
    /// A call's progressive setup: which of its setups this is (0: the quick one sent at
    /// once, then the trained one), and then each frame starts with its setup's parity bit, so
    /// a receiver holding two tells which decodes it. None: a stream with one setup (a file).
    pub generation: Option<u8>,
    /// The reference mesh's quantizer step, px (`VERTEX_STEP`; coarser in a quick setup),
    /// and the map it was predicted through (a read setup's; None: fitted when written).
    pub mesh_step: f32,
    pub mesh_map: Option<super::mesh_code::Map>,
}

/// Eigen-texture rows travel on ±15 steps of their own scale (5 bits): their rounding moves
/// a reconstruction by well under a grey level, and the setup is a third smaller than at 8.
pub const TEXTURE_LEVELS: i32 = 15;

/// The vertex count's high bit: the reference mesh follows predicted (`codec::mesh_code`).
const MESH_PREDICTED: u32 = 1 << 31;

/// Reference vertices travel at 1/16 px.
pub const VERTEX_STEP: f32 = 1.0 / 16.0;

pub fn quantize_vertex(v: f32) -> f32 {
    (v / VERTEX_STEP).round().clamp(-32768.0, 32767.0) * VERTEX_STEP
}

/// A flag byte a newer setup ends with (false where an older one ends before it).
fn trailing_flag(r: &mut Reader, name: &str) -> Result<bool> {
    if r.remaining() == 0 {
        return Ok(false);
    }
    match r.u8()? {
        0 => Ok(false),
        1 => Ok(true),
        v => bail!("setup: {name} flag {v}"),
    }
}

impl Setup {
    pub fn fps(&self) -> f64 {
        self.fps_num as f64 / self.fps_den.max(1) as f64
    }

    /// The basis an area codes with, and whether its textures are mirrored into it.
    pub fn basis_of(&self, a: usize) -> Option<(&Basis, bool)> {
        let area = self.areas.get(a)?;
        if area.coeffs == 0 {
            return None;
        }
        match area.placement.area.mirror_of() {
            Some(left) => self
                .areas
                .get(left.index())?
                .basis
                .as_ref()
                .map(|b| (b, true)),
            None => area.basis.as_ref().map(|b| (b, false)),
        }
    }

    pub fn layout(&self) -> FrameLayout {
        let (pose_k, motion_k) = self.motion.orders();
        FrameLayout {
            pose_k,
            motion_k,
            area_coeffs: self.areas.iter().map(|a| a.coeffs).collect(),
            residual: self.residual,
            novelty: self
                .novelty
                .then(|| super::novelty::Grid::new(self.width, self.height)),
            area_dims: self
                .areas
                .iter()
                .map(|a| a.placement.dim() as u32)
                .collect(),
            generation: self.generation,
        }
    }

    /// Each area's texture in the decoded reference frame (RGBA): what a frame shows where
    /// nothing is sent, and what a residual adds to. The areas are placed on the reference
    /// frame, so warping it through its own mesh samples it at the texel centres: both ends
    /// sample there directly, with the CPU kernel, and hold the same numbers.
    pub fn reference_textures(&self, reference: &[u8]) -> Vec<Vec<f32>> {
        let pls: Vec<Placement> = self.areas.iter().map(|a| a.placement.clone()).collect();
        let centres: Vec<[f32; 2]> = pls
            .iter()
            .flat_map(|pl| pl.texel_centres())
            .map(|q| [q.x, q.y])
            .collect();
        let table: Vec<WarpSample> = (0..centres.len() as u32)
            .map(|i| WarpSample {
                v: [i; 3],
                w: [1.0, 0.0, 0.0],
            })
            .collect();
        super::toi::vectors(
            &pls,
            &crate::gpu::cpu::texture::warp_texture(
                reference,
                self.width,
                self.height,
                &centres,
                &table,
            ),
        )
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::new();
        b.u16(self.width as u16);
        b.u16(self.height as u16);
        b.u32(self.fps_num);
        b.u32(self.fps_den);
        b.u32(self.frames);
        b.u32(self.reference_jpeg.len() as u32);
        b.extend_from_slice(&self.reference_jpeg);
        b.u32(self.motion.reference.len() as u32 | MESH_PREDICTED);
        super::mesh_code::write(
            &mut b,
            &self.motion.reference,
            &self.depth,
            self.mesh_step,
            self.mesh_map.as_ref(),
        );
        for s in self.motion.pose_step {
            b.f32(s);
        }
        b.f32(self.motion.step);
        match self.motion.kind {
            MotionBasis::Pca => {
                b.u8(0);
                b.extend(self.motion.basis.quantized().1);
            }
            MotionBasis::ActionUnits => b.u8(1),
        }
        b.u8(self.areas.len() as u8);
        for a in &self.areas {
            b.u8(a.placement.area.index() as u8);
            for v in a.placement.rect {
                b.f32(v);
            }
            b.u16(a.placement.size[0] as u16);
            b.u16(a.placement.size[1] as u16);
            b.u8(a.coeffs);
            match &a.basis {
                Some(basis) => {
                    b.u8(1);
                    b.extend(basis.quantized_with(1.0, TEXTURE_LEVELS).1);
                }
                None => b.u8(0),
            }
        }
        b.u8(self.blend.gaussian as u8);
        b.f32(self.blend.sigma);
        b.f32(self.blend.c);
        b.f32(self.blend.band);
        b.u8(self.blend.smooth_border as u8);
        b.f32(self.blend.spread);
        b.u8(self.residual as u8);
        b.u8(self.novelty as u8);
        if let Some(g) = self.generation {
            b.u8(g);
        }
        b
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Setup> {
        let mut r = Reader::new(bytes);
        let width = r.u16()? as u32;
        let height = r.u16()? as u32;
        if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
            bail!("setup: frame size {width}x{height}");
        }
        let fps_num = r.u32()?;
        let fps_den = r.u32()?;
        let frames = r.u32()?;
        check_rate_and_count(fps_num, fps_den, frames)?;
        let jl = r.u32()? as usize;
        let reference_jpeg = r.take(jl)?.to_vec();
        let nv_field = r.u32()?;
        let nv = (nv_field & !MESH_PREDICTED) as usize;
        let generic = crate::model::FaceMesh::generic().len();
        if nv != generic {
            bail!("setup: a mesh of {nv} vertices, the generic model has {generic}");
        }
        let (reference, depth, mesh_step, mesh_map) = if nv_field & MESH_PREDICTED != 0 {
            let (p, d, s, m) = super::mesh_code::read(&mut r)?;
            (p, d, s, Some(m))
        } else {
            // Streams from before the predicted mesh: planar 16-bit tables.
            r.need(nv * 6)?;
            let mut xs = Vec::with_capacity(nv);
            for _ in 0..nv {
                xs.push(r.i16()? as f32 * VERTEX_STEP);
            }
            let mut reference = Vec::with_capacity(nv);
            for &x in &xs {
                reference.push(Vec2::new(x, r.i16()? as f32 * VERTEX_STEP));
            }
            let mut depth = Vec::with_capacity(nv);
            for _ in 0..nv {
                depth.push(r.i16()? as f32 * VERTEX_STEP);
            }
            (reference, depth, VERTEX_STEP, None)
        };
        let pose_step = [r.f32()?, r.f32()?, r.f32()?, r.f32()?];
        let step = r.f32()?;
        if pose_step.iter().chain([&step]).any(|&s| s <= 0.0) {
            bail!("setup: a quantizer step is not positive");
        }
        let (kind, basis) = match r.u8()? {
            0 => {
                let b = Basis::from_bytes(&mut r, 2 * nv)?;
                if b.dim() != 2 * nv || b.rows.len() > 64 {
                    bail!("setup: motion basis does not fit the mesh");
                }
                (MotionBasis::Pca, b)
            }
            1 => (
                MotionBasis::ActionUnits,
                super::motion::au_basis(&reference, &depth),
            ),
            v => bail!("setup: motion basis kind {v}"),
        };
        let centre = reference.iter().copied().sum::<Vec2>() / nv as f32;
        let motion = MotionCoder {
            rigid: super::motion::rigid_weights(&reference),
            dz: super::motion::depth_offsets(&depth),
            kind,
            reference,
            centre,
            pose_step,
            basis,
            step,
        };
        let na = r.u8()? as usize;
        if na != AREAS.len() {
            bail!(
                "setup: {na} texture areas (this decoder knows {})",
                AREAS.len()
            );
        }
        let mut areas = Vec::with_capacity(na);
        for (i, &area) in AREAS.iter().enumerate() {
            let id = r.u8()? as usize;
            if id != i {
                bail!("setup: texture areas out of order");
            }
            let rect = [r.f32()?, r.f32()?, r.f32()?, r.f32()?];
            let size = [r.u16()? as u32, r.u16()? as u32];
            if size[0] == 0
                || size[1] == 0
                || !size[0].is_multiple_of(2)
                || !size[1].is_multiple_of(2)
            {
                bail!("setup: texture grid {}x{}", size[0], size[1]);
            }
            if (size[0] * size[1]) as usize * 3 / 2 > MAX_DIM
                || rect[2] <= rect[0]
                || rect[3] <= rect[1]
            {
                bail!("setup: texture area {i} is degenerate or too large");
            }
            let placement = Placement { area, rect, size };
            let coeffs = r.u8()?;
            let basis = match r.u8()? {
                0 => None,
                1 => {
                    let b = Basis::from_bytes(&mut r, MAX_DIM)?;
                    if b.dim() != placement.dim() {
                        bail!("setup: basis of area {i} does not fit its grid");
                    }
                    Some(b)
                }
                v => bail!("setup: basis flag {v}"),
            };
            areas.push(AreaCoder {
                placement,
                basis,
                coeffs,
            });
        }
        // Coefficient counts must be backed by a basis of that many rows.
        for i in 0..na {
            let a = &areas[i];
            let rows = match a.placement.area.mirror_of() {
                Some(left) => {
                    if areas[left.index()].placement.size != a.placement.size {
                        bail!("setup: mirrored areas of different grids");
                    }
                    areas[left.index()]
                        .basis
                        .as_ref()
                        .map_or(0, |b| b.rows.len())
                }
                None => a.basis.as_ref().map_or(0, |b| b.rows.len()),
            };
            if a.coeffs as usize > rows || a.coeffs > 32 {
                bail!(
                    "setup: area {i} may carry {} coefficients of {rows}",
                    a.coeffs
                );
            }
        }
        let blend = BlendParams {
            gaussian: r.u8()? != 0,
            sigma: r.f32()?,
            c: r.f32()?,
            band: r.f32()?,
            smooth_border: r.u8()? != 0,
            // Streams from before the spread ended here.
            spread: if r.remaining() >= 4 { r.f32()? } else { 0.0 },
        };
        if !(blend.spread.is_finite() && (0.0..=64.0).contains(&blend.spread)) {
            bail!("setup: a blend spread of {} texels", blend.spread);
        }
        // Streams from before residuals ended here, and from before the novelty layer after.
        let residual = trailing_flag(&mut r, "residual")?;
        let novelty = trailing_flag(&mut r, "novelty")?;
        // And streams from before the progressive setup after that.
        let generation = (r.remaining() > 0).then(|| r.u8()).transpose()?;
        if r.remaining() != 0 {
            bail!("setup: {} bytes past its end", r.remaining());
        }
        Ok(Setup {
            width,
            height,
            fps_num,
            fps_den,
            frames,
            reference_jpeg,
            depth,
            motion,
            areas,
            blend,
            residual,
            novelty,
            generation,
            mesh_step,
            mesh_map,
        })
    }
}
