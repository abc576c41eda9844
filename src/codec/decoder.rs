//! The receiver (thesis §5.5): the reference texture with the decoded active textures blended
//! in (eqs. 5.10–5.11), mapped on the decoded mesh and rendered over the reference frame.
//! A frame that is lost or damaged is concealed by holding the last good output.

use std::borrow::Cow;
use std::sync::Arc;

use anyhow::{anyhow, bail, Result};
use glam::{Vec2, Vec3};
use image::RgbaImage;

use super::packet::{open_setup, FaceParams, FrameLayout, FrameParams, Motion, TextureCode};
use super::pca::dequantize;
use super::residual;
use super::setup::Setup;
use super::toi;
use crate::gpu::kernels::{Kernels, Patch};
use crate::render::{FaceScene, MeshRenderer};

/// Face radii (half extents of the reference mesh) within which the head region moves with
/// the face, and beyond which it is the still background.
pub const HEAD_INNER: f32 = 1.3;
pub const HEAD_OUTER: f32 = 2.2;

pub struct Decoder {
    pub setup: Setup,
    layout: FrameLayout,
    reference: Arc<RgbaImage>,
    /// One draw a frame: the head-region grid's nodes (the first `grid_nodes`), then the face
    /// mesh's; texture coordinates and triangles fixed by the setup.
    uvs: Arc<Vec<Vec2>>,
    triangles: Arc<Vec<[u32; 3]>>,
    grid_nodes: usize,
    /// Half extents of the reference mesh about its centre (the head region's unit).
    reach: Vec2,
    /// The mesh's outline vertices (`FaceMesh::oval`): the head region around the mesh follows
    /// their motion, so the mesh's edge is no seam.
    outline: Vec<u32>,
    renderer: Option<Arc<MeshRenderer>>,
    /// Per area, with residuals: the reference texture and the residual scan.
    residual_base: Vec<(Vec<f32>, Vec<u32>)>,
    last: RgbaImage,
    /// The output before `last` (what a gap before the newest frame holds).
    before: RgbaImage,
    /// What `last` was drawn from (a window draws it again on its own device).
    last_scene: Option<Arc<FaceScene>>,
    /// The nodes `last` was drawn at (empty: no face).
    last_positions: Vec<Vec3>,
    /// Per novelty block: whether it holds its own picture (`novelty::Grid::hold`).
    held: Vec<bool>,
    /// The newest decoded frame's sequence number and motion, which the next one's may be
    /// coded against.
    last_motion: Option<(u8, Motion)>,
}

/// Decodes the reference JPEG, refusing sizes other than the setup's before allocating.
pub fn decode_reference(jpeg: &[u8], width: u32, height: u32) -> Result<RgbaImage> {
    super::reference_jpeg::decode(jpeg, width, height)
}

impl Decoder {
    pub fn new(setup_packet: &[u8], renderer: Option<Arc<MeshRenderer>>) -> Result<Self> {
        let setup = Setup::from_bytes(&open_setup(setup_packet)?)?;
        Self::from_setup(setup, renderer)
    }

    pub fn from_setup(setup: Setup, renderer: Option<Arc<MeshRenderer>>) -> Result<Self> {
        let reference = decode_reference(&setup.reference_jpeg, setup.width, setup.height)?;
        let size = Vec2::new(setup.width as f32, setup.height as f32);
        let (gx, gy) = (32u32, 24u32);
        let mut uvs = Vec::new();
        for j in 0..=gy {
            for i in 0..=gx {
                uvs.push(Vec2::new(i as f32 / gx as f32, j as f32 / gy as f32));
            }
        }
        let mut triangles = Vec::new();
        for j in 0..gy {
            for i in 0..gx {
                let a = j * (gx + 1) + i;
                let (b, c, d) = (a + 1, a + gx + 1, a + gx + 2);
                triangles.push([a, b, d]);
                triangles.push([a, d, c]);
            }
        }
        let grid_nodes = uvs.len();
        let generic = crate::model::FaceMesh::generic();
        let outline = generic.oval.clone();
        let m = &setup.motion;
        uvs.extend(m.reference.iter().map(|p| (*p + Vec2::splat(0.5)) / size));
        triangles.extend(
            generic
                .triangles
                .iter()
                .map(|t| t.map(|i| i + grid_nodes as u32)),
        );
        let reach = m
            .reference
            .iter()
            .fold(Vec2::splat(1.0), |a, p| a.max((*p - m.centre).abs()));
        let residual_base = if setup.residual {
            setup
                .reference_textures(reference.as_raw())
                .into_iter()
                .zip(&setup.areas)
                .map(|(x, a)| (x, residual::scan(a.placement.size)))
                .collect()
        } else {
            Vec::new()
        };
        Ok(Self {
            residual_base,
            grid_nodes,
            reach,
            outline,
            layout: setup.layout(),
            last: reference.clone(),
            before: reference.clone(),
            setup,
            reference: Arc::new(reference),
            uvs: Arc::new(uvs),
            triangles: Arc::new(triangles),
            renderer,
            last_scene: None,
            last_positions: Vec::new(),
            held: Vec::new(),
            last_motion: None,
        })
    }

    pub fn layout(&self) -> &FrameLayout {
        &self.layout
    }

    pub fn reference(&self) -> &RgbaImage {
        &self.reference
    }

    /// The scene of the newest decoded frame (None before the first).
    pub fn last_scene(&self) -> Option<Arc<FaceScene>> {
        self.last_scene.clone()
    }

    /// The output held for a lost frame.
    pub fn hold(&self) -> RgbaImage {
        self.last.clone()
    }

    /// Per novelty block: whether it holds its own picture after the newest frame.
    pub fn held(&self) -> &[bool] {
        &self.held
    }

    /// Takes the novelty blocks' hold after a frame the encoder coded (its copy of the
    /// receiver).
    pub fn set_held(&mut self, held: Vec<bool>) {
        self.held = held;
    }

    /// The last good output before the newest decoded frame: what frames lost just before
    /// it show.
    pub fn hold_before(&self) -> RgbaImage {
        self.before.clone()
    }

    /// Decodes one frame packet; on error the caller conceals with `hold`.
    pub fn frame(&mut self, k: &dyn Kernels, packet: &[u8]) -> Result<(u8, RgbaImage)> {
        let mut p = FrameParams::read(packet, &self.layout)?;
        if let Some(f) = &mut p.face {
            // After a lost frame the change goes on the newest motion there is, as if the
            // head moved through the gap as it moves now: it is off by what that misses
            // until a frame with its motion whole (the encoder sends one a second), where
            // refusing the frames would freeze the picture as long.
            let last = self.last_motion.as_ref();
            let frames = last.map_or(1, |(s, _)| p.seq.wrapping_sub(*s) as u32);
            f.resolve(last.map(|(_, m)| m), frames)?;
        }
        let scene = self.scene(k, &p)?;
        if let Some(f) = &p.face {
            self.last_motion = Some((p.seq, f.motion_of()));
        }
        let synthesis = self.render(&scene)?;
        let (img, held) = match &self.layout.novelty {
            Some(grid) => {
                let held = grid.hold(&self.held, &p.novelty);
                let img = if p.novelty.uses_shown(&held) {
                    let moved = self.moved(&scene, Some(&grid.mask(&held)))?;
                    grid.composite(&synthesis, &moved, &p.novelty.blocks, &held)
                } else {
                    grid.composite(&synthesis, &synthesis, &p.novelty.blocks, &held)
                };
                (img, held)
            }
            None => (synthesis, Vec::new()),
        };
        // With novelty blocks the picture is more than the scene: a window shows the image.
        let window = !held.iter().any(|h| *h);
        self.held = held;
        self.show(img.clone(), scene, window);
        Ok((p.seq, img))
    }

    /// The picture shown for the frame before, moved by the motion from its scene to `scene`
    /// (the grid's and the mesh's nodes): what a novelty block of `Base::Shown` predicts
    /// from. Still where either frame has no face. `within`: the pixels needed (the CPU
    /// raster draws only those; the others are the last picture).
    pub fn moved(&self, scene: &FaceScene, within: Option<&[bool]>) -> Result<RgbaImage> {
        if scene.positions.is_empty() || scene.positions.len() != self.last_positions.len() {
            return Ok(self.last.clone());
        }
        let size = Vec2::new(self.setup.width as f32, self.setup.height as f32);
        let uvs: Vec<Vec2> = self
            .last_positions
            .iter()
            .map(|p| (p.truncate() + Vec2::splat(0.5)) / size)
            .collect();
        let last = Arc::new(self.last.clone());
        let scene = FaceScene {
            positions: scene.positions.clone(),
            uvs: Arc::new(uvs),
            triangles: self.triangles.clone(),
            texture: last.clone(),
            background: last,
        };
        match (&self.renderer, within) {
            (None, Some(m)) => Ok(crate::render::raster::rasterize_within(
                &scene.draw(),
                &scene.texture,
                &scene.background,
                Some(m),
            )
            .image),
            _ => self.render(&scene),
        }
    }

    /// Takes `img` as the picture shown for the newest frame, drawn from `scene` (what the
    /// next frame's blocks may predict from); `window`: the scene alone draws it, so a window
    /// may draw it on its own device. The encoder's copy of the receiver calls it as the
    /// receiver does.
    pub fn show(&mut self, img: RgbaImage, scene: FaceScene, window: bool) {
        self.last_positions = scene.positions.clone();
        self.last_scene = window.then(|| Arc::new(scene));
        self.before = std::mem::replace(&mut self.last, img);
    }

    /// The decoded mesh of a frame (image positions and depth).
    pub fn mesh(&self, f: &FaceParams) -> Vec<Vec3> {
        self.setup.motion.decode_mesh(&f.pose, &f.motion)
    }

    /// The decoded active textures of a frame as patches on the reference image.
    pub fn patches(&self, f: &FaceParams) -> Vec<Patch> {
        let mut out = Vec::new();
        for (a, code) in f.textures.iter().enumerate() {
            let Some(pl) = self.setup.areas.get(a).map(|c| &c.placement) else {
                continue;
            };
            let x = match code {
                None => continue,
                Some(TextureCode::Eigen(levels)) => {
                    let Some((basis, mirrored)) = self.setup.basis_of(a) else {
                        continue;
                    };
                    let y: Vec<f32> = levels
                        .iter()
                        .zip(&basis.sigma)
                        .map(|(&l, &s)| dequantize(l as u32, s))
                        .collect();
                    let x = basis.reconstruct(&y);
                    if mirrored {
                        toi::mirror(pl, &x)
                    } else {
                        x
                    }
                }
                Some(TextureCode::Residual(r)) => {
                    let Some((base, scan)) = self.residual_base.get(a) else {
                        continue;
                    };
                    let d = residual::inverse(pl.size, &residual::dequantize(r, scan, base.len()));
                    base.iter().zip(d).map(|(b, d)| b + d).collect()
                }
            };
            out.push(Patch {
                rect: pl.rect,
                size: pl.size,
                rgb: toi::to_rgb(pl, &x),
            });
        }
        out
    }

    /// The reference texture with a frame's active textures blended in (§5.5).
    pub fn texture(&self, k: &dyn Kernels, f: &FaceParams) -> Result<Cow<'_, RgbaImage>> {
        let patches = self.patches(f);
        if patches.is_empty() {
            return Ok(Cow::Borrowed(&self.reference));
        }
        let (w, h) = self.reference.dimensions();
        let px = k.blend_patches(self.reference.as_raw(), w, h, &patches, &self.setup.blend);
        RgbaImage::from_raw(w, h, px)
            .map(Cow::Owned)
            .ok_or_else(|| anyhow!("blend output of a wrong size"))
    }

    pub fn synthesize(&self, k: &dyn Kernels, p: &FrameParams) -> Result<RgbaImage> {
        self.render(&self.scene(k, p)?)
    }

    /// What a frame draws: the head-region grid behind and the face mesh in front, textured
    /// with the reference and the frame's active textures, over the reference frame (no face:
    /// the reference frame alone).
    pub fn scene(&self, k: &dyn Kernels, p: &FrameParams) -> Result<FaceScene> {
        let Some(f) = &p.face else {
            return Ok(FaceScene {
                positions: Vec::new(),
                uvs: self.uvs.clone(),
                triangles: self.triangles.clone(),
                texture: self.reference.clone(),
                background: self.reference.clone(),
            });
        };
        let face = self.mesh(f);
        if face.iter().any(|v| !v.is_finite()) {
            bail!(
                "frame {}: the mesh does not decode to finite positions",
                p.seq
            );
        }
        let texture = match self.texture(k, f)? {
            Cow::Borrowed(_) => self.reference.clone(),
            Cow::Owned(t) => Arc::new(t),
        };
        let far = -2.0 * face.iter().map(|v| v.z.abs()).fold(1.0, f32::max);
        let mut positions = self.head_region(f, &face, far);
        positions.extend_from_slice(&face);
        Ok(FaceScene {
            positions,
            uvs: self.uvs.clone(),
            triangles: self.triangles.clone(),
            texture,
            background: self.reference.clone(),
        })
    }

    pub fn render(&self, scene: &FaceScene) -> Result<RgbaImage> {
        if scene.positions.is_empty() {
            return Ok((*scene.background).clone());
        }
        let draw = scene.draw();
        let rendered = match &self.renderer {
            Some(r) => r.render(&draw, &scene.texture, &scene.background)?,
            None => crate::render::raster::rasterize(&draw, &scene.texture, &scene.background),
        };
        Ok(rendered.image)
    }

    /// The pixels where the head region's warp ends (`HEAD_OUTER` face radii from the
    /// reference face's centre), a one-pixel contour: where a seam would show.
    pub fn warp_boundary(&self) -> Vec<u32> {
        let (w, h) = (self.setup.width, self.setup.height);
        let c = self.setup.motion.centre;
        let r = |x: u32, y: u32| ((Vec2::new(x as f32, y as f32) - c) / self.reach).length();
        let mut out = Vec::new();
        for y in 0..h.saturating_sub(1) {
            for x in 0..w.saturating_sub(1) {
                let inside = r(x, y) < HEAD_OUTER;
                if inside != (r(x + 1, y) < HEAD_OUTER) || inside != (r(x, y + 1) < HEAD_OUTER) {
                    out.push(y * w + x);
                }
            }
        }
        out
    }

    /// The head around the mesh (hair, ears, neck) carried by the frame's motion, fading to the
    /// still background: the nodes of a grid over the frame (at depth `z`) moved by
    /// w·(S(p) − p + d(p)), w = 1 within `HEAD_INNER` face radii of the face centre and 0
    /// beyond `HEAD_OUTER`.
    /// S is the pose; d the outline vertices' motion beyond it (their depth under a turn, the
    /// jaw), interpolated by inverse squared distance. Without the grid the mesh's edge is a
    /// seam between a moving face and a frozen head; without d, a seam wherever the outline
    /// moves otherwise than the pose.
    pub fn head_region(&self, f: &FaceParams, face: &[Vec3], z: f32) -> Vec<Vec3> {
        let m = &self.setup.motion;
        let pose = m.pose(&f.pose);
        let (w, h) = (self.setup.width as f32, self.setup.height as f32);
        let c = m.centre;
        let outline: Vec<(Vec2, Vec2)> = self
            .outline
            .iter()
            .filter_map(|&i| {
                let (r, v) = (m.reference.get(i as usize)?, face.get(i as usize)?);
                Some((*r, v.truncate() - pose.apply(c, *r)))
            })
            .collect();
        let unit = self.reach.min_element().max(1.0);
        self.uvs[..self.grid_nodes]
            .iter()
            .map(|uv| {
                let p = *uv * Vec2::new(w, h) - Vec2::splat(0.5);
                let r = ((p - c) / self.reach).length();
                let t = ((HEAD_OUTER - r) / (HEAD_OUTER - HEAD_INNER)).clamp(0.0, 1.0);
                let wgt = t * t * (3.0 - 2.0 * t);
                if wgt == 0.0 {
                    return p.extend(z);
                }
                let (mut sum, mut total) = (Vec2::ZERO, 0.0);
                for (q, d) in &outline {
                    let k = 1.0 / ((p - *q) / unit).length_squared().max(1e-4);
                    sum += k * *d;
                    total += k;
                }
                let d = if total > 0.0 { sum / total } else { Vec2::ZERO };
                (p + wgt * (pose.apply(c, p) - p + d)).extend(z)
            })
            .collect()
    }
}
