//! The coder: from the tracked frames' meshes and textures of interest (`Analysis`, which the
//! frame pipeline's `Tracker` collects) the motion and texture bases and the setup, then one
//! self-contained packet a frame under the rate control (`FrameCoder`).
//!
//! Bases: the thesis trains each area's eigen textures on that person's active textures (200
//! of them) and so do we, on the clip's own frames by default (`train_frames` limits that to the
//! first frames, what a call has at its start); they travel in the setup, quantized, and the
//! encoder codes with the quantized copies, so both ends hold the same numbers.

use std::time::Instant;

use anyhow::{bail, Context, Result};
use glam::Vec2;

use super::allocate;
use super::motion::{MotionBasis, MotionCoder};
use super::novelty;
use super::packet::{seal_setup, FaceParams, FrameParams, Motion, TextureCode, FRAME_OVERHEAD};
use super::pca::{dequantize, quantize, Basis, COEFF_BITS};
use super::residual;
use super::setup::{quantize_vertex, AreaCoder, Setup};
use super::toi::{self, Placement, AREAS};
use crate::capture::SourceInfo;
use crate::gpu::kernels::{BlendParams, Kernels, WarpSample};

/// What the texture coder does (the thesis's Table 5.2 ablation).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TextureMode {
    /// The reference texture only.
    Off,
    /// Active textures pasted without blending.
    Hard,
    /// Active textures with the Gaussian transition and the border low-pass (the thesis).
    Blend,
    /// Active textures met at their edge from both sides (`BlendParams::seam`, default): the
    /// thesis's Gaussian over a narrower band, no low-pass, and the change at the edge spread
    /// outward.
    Seam,
}

/// Every this many frames a stream's motion goes whole, not as its change from the frame
/// before's: a decoder that lost one is right again within a second.
const WHOLE_MOTION_EVERY: usize = 25;
/// The quick setup's reference JPEG quality (at a quarter of the frame's size).
const QUICK_JPEG_QUALITY: u8 = 30;
/// A progressive call's trained setup's reference JPEG quality, at most.
const TRAINED_JPEG_QUALITY: u8 = 60;

#[derive(Clone, Debug)]
pub struct EncoderConfig {
    /// Target rate of the frame packets, kbit/s.
    pub kbps: f32,
    pub textures: TextureMode,
    /// Eigen textures per area at most (default: the thesis's 25 / 12, scaled down below
    /// 16 kbit/s, where fewer coefficients a frame can go anyway).
    pub bases: Option<usize>,
    /// Deformation coefficients of the motion coder, and their step.
    pub motion_coeffs: Option<usize>,
    pub motion_step: Option<f32>,
    pub jpeg_quality: u8,
    /// Train the bases on the first frames only (default: every frame, the thesis).
    pub train_frames: Option<usize>,
    /// Correlation thresholds per area (default: the thesis's).
    pub thresholds: [f32; 9],
    /// Bits the active areas leave may go to areas above their threshold that have a basis,
    /// the most error removed per bit first (default); off: only active areas are sent, as
    /// the thesis, and a quiet clip leaves its rate unspent.
    pub fill: bool,
    /// Areas may also be sent as a DCT residual against the reference (`codec::residual`),
    /// which needs no basis (default); off: eigen textures only, as the thesis.
    pub residual: bool,
    /// Polish the motion by analysis by synthesis (`codec::refine`); off: code the tracker's
    /// mesh as it is.
    pub refine: bool,
    /// Action units fitted by analysis by synthesis (default), or the PCA of the tracked
    /// meshes (the person-specific basis; see the codec issue's note for both measured).
    pub motion_basis: MotionBasis,
    /// Blocks of the frame where the synthesis misses it (`codec::novelty`, default); off:
    /// the model's synthesis only, as the thesis.
    pub novelty: bool,
    /// Bound how long a lost frame's picture can linger in blocks kept from it: each frame
    /// one row of blocks is predicted from the synthesis (a call over a lossy link); off: a
    /// stream that arrives whole (a file).
    pub refresh: bool,
    /// The reference frame travels at 1/scale of the frame's size (1, or one of
    /// `reference_jpeg::SCALES`): a progressive setup's quick first one.
    pub reference_scale: u32,
    /// A progressive setup's generation (`Setup::generation`); None: a stream with one setup.
    pub generation: Option<u8>,
    /// The reference mesh's step in the setup, px.
    pub mesh_step: f32,
}

impl EncoderConfig {
    pub fn new(kbps: f32) -> Self {
        Self {
            kbps,
            textures: TextureMode::Seam,
            bases: None,
            motion_coeffs: None,
            motion_step: None,
            jpeg_quality: 85,
            train_frames: None,
            thresholds: AREAS.map(|a| a.threshold()),
            fill: true,
            residual: true,
            refine: true,
            motion_basis: MotionBasis::ActionUnits,
            novelty: true,
            refresh: false,
            reference_scale: 1,
            generation: None,
            mesh_step: super::setup::VERTEX_STEP,
        }
    }

    /// A call's quick first setup, generation 0: made from the first face alone (no bases,
    /// so residuals and novelty blocks carry what changes), its reference at a quarter of the
    /// frame's size and its mesh at 1/4 px: about 2 KB, a second of a 16 kbit/s link. On a
    /// path that shows no queue (`narrow` false) the reference is at half the frame's size:
    /// about 4.4 KB for 640×360, and the quick phase of a loopback call scores about 0.04
    /// face SSIM more. The trained setup follows as generation 1 (`progressive`).
    pub fn quick(&self, narrow: bool) -> Self {
        Self {
            reference_scale: if narrow { 4 } else { 2 },
            jpeg_quality: QUICK_JPEG_QUALITY,
            mesh_step: 1.0,
            generation: Some(0),
            ..self.clone()
        }
    }

    /// The trained setup of a progressive call (generation 1): its reference at JPEG quality
    /// `TRAINED_JPEG_QUALITY` at most, as it crosses the call's link beside the frames (the
    /// codec issue's note: quality 50 instead of 85 saves 6.9 KB of franck's setup for 0.005
    /// face SSIM at 4 kbit/s; the novelty layer sends what shows).
    pub fn progressive(&self) -> Self {
        Self {
            generation: Some(1),
            jpeg_quality: self.jpeg_quality.min(TRAINED_JPEG_QUALITY),
            ..self.clone()
        }
    }

    fn rate_factor(&self) -> f32 {
        (self.kbps / 16.0).clamp(1.0 / 3.0, 1.0)
    }
}

/// One pass of analysis over a clip: every frame's adapted mesh and textures of interest.
pub struct Analysis {
    pub info: SourceInfo,
    pub frames: usize,
    pub reference_index: usize,
    pub reference_rgba: Vec<u8>,
    /// Depth of the reference mesh.
    pub reference_depth: Vec<f32>,
    /// Per frame: the adapted mesh's image positions (None: no face).
    pub meshes: Vec<Option<Vec<Vec2>>>,
    pub placements: Vec<Placement>,
    pub table: Vec<WarpSample>,
    /// Per frame with a mesh: each area's eq. 5.6 vector.
    pub textures: Vec<Option<Vec<Vec<f32>>>>,
    pub seconds: f64,
}

/// The encoded stream and what it cost.
pub struct Encoded {
    pub setup: Vec<u8>,
    pub frames: Vec<Vec<u8>>,
    pub report: Report,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Report {
    pub frames: usize,
    pub face_frames: usize,
    /// Mean bits a frame of the pose and deformation (face frames).
    pub motion_bits: f64,
    /// Mean bits a frame of the textures.
    pub texture_bits: f64,
    /// RMS over vertices and face frames of the decoded mesh's offset from the adapted one, px.
    pub motion_rms_px: f64,
    /// The same with unquantized pose and coefficients: what the basis cannot represent.
    pub motion_basis_rms_px: f64,
    /// RMS offset of the vertices the analysis by synthesis moved, px.
    pub refine_shift_px: f64,
    /// Per area: frames detected active, and frames it was sent.
    pub active: Vec<usize>,
    pub sent: Vec<usize>,
    /// Per area: frames it was sent as a residual (of `sent`).
    pub residual_sent: Vec<usize>,
    /// Highest frame-packet rate over any one-second window, kbit/s.
    pub peak_kbps_1s: f64,
    pub setup_reference_bytes: usize,
    pub setup_bases_bytes: usize,
    /// Mean bits a frame of novelty blocks, and blocks a frame: sent, and holding their own
    /// picture (sent now or before).
    pub novelty_bits: f64,
    pub novelty_blocks: f64,
    pub novelty_kept: f64,
}

fn even_pick<T: Clone>(v: &[T], n: usize) -> Vec<T> {
    if v.len() <= n {
        return v.to_vec();
    }
    (0..n).map(|i| v[i * v.len() / n].clone()).collect()
}

/// The setup of an analysed clip (reference frame, meshes, bases trained on its frames) and
/// the coder of its frames.
pub fn prepare(an: &Analysis, cfg: &EncoderConfig) -> Result<FrameCoder> {
    let (w, h) = (an.info.width, an.info.height);
    let fps = if an.info.fps_num > 0 && an.info.fps_den > 0 {
        an.info.fps_num as f64 / an.info.fps_den as f64
    } else {
        25.0
    };
    let train_end = cfg.train_frames.unwrap_or(an.frames).min(an.frames);
    let reference_mesh: Vec<Vec2> = an.meshes[an.reference_index]
        .as_ref()
        .map(|m| {
            m.iter()
                .map(|p| Vec2::new(quantize_vertex(p.x), quantize_vertex(p.y)))
                .collect()
        })
        .context("reference frame lost its mesh")?;
    let f = cfg.rate_factor();
    let motion_n = cfg
        .motion_coeffs
        .unwrap_or((16.0 * f).round() as usize)
        .min(64);
    let motion_step = cfg.motion_step.unwrap_or(2.0 / f).max(0.05);
    let training: Vec<Vec<Vec2>> = an.meshes[..train_end].iter().flatten().cloned().collect();
    let motion = MotionCoder::train(
        reference_mesh.clone(),
        &an.reference_depth,
        &even_pick(&training, 400),
        motion_n,
        motion_step,
        cfg.motion_basis,
    );

    // The reference textures of interest, in the original (detection, eq. 5.5) and as decoded
    // (what a frame without an update shows).
    let reference_jpeg = super::reference_jpeg::encode(
        &an.reference_rgba,
        w,
        h,
        cfg.jpeg_quality,
        cfg.reference_scale,
    )?;
    let decoded_ref = super::decoder::decode_reference(&reference_jpeg, w, h)?;
    let x_ref_orig = an.textures[an.reference_index]
        .clone()
        .context("reference frame lost its textures")?;
    let pls = &an.placements;
    let active = |i: usize, a: usize| -> bool {
        an.textures[i]
            .as_ref()
            .is_some_and(|t| toi::correlation(&pls[a], &x_ref_orig[a], &t[a]) < cfg.thresholds[a])
    };
    // Bases: each own-basis area on its active textures and its partner's mirrored ones.
    let mut areas: Vec<AreaCoder> = pls
        .iter()
        .map(|pl| AreaCoder {
            placement: pl.clone(),
            basis: None,
            coeffs: 0,
        })
        .collect();
    if cfg.textures != TextureMode::Off {
        for (a, area) in AREAS.iter().enumerate() {
            if area.mirror_of().is_some() {
                continue;
            }
            let partner = AREAS.iter().position(|b| b.mirror_of() == Some(*area));
            let mut own = Vec::new();
            let mut mirrored = Vec::new();
            // Frames where this area (or its mirrored partner, `Some(b)`) is quiet: filling
            // sends the area on those too, and a basis of the active textures alone, centred on
            // them, codes a quiet texture worse than none at all. Only the picked ones are
            // taken out.
            let mut quiet: Vec<(usize, Option<usize>)> = Vec::new();
            for i in 0..train_end {
                if let Some(t) = &an.textures[i] {
                    if active(i, a) {
                        own.push(t[a].clone());
                    } else {
                        quiet.push((i, None));
                    }
                    if let Some(b) = partner {
                        if active(i, b) {
                            mirrored.push(toi::mirror(&pls[b], &t[b]));
                        } else {
                            quiet.push((i, Some(b)));
                        }
                    }
                }
            }
            let mut samples = even_pick(&own, 200);
            samples.extend(even_pick(&mirrored, 200));
            if samples.len() < 4 {
                continue;
            }
            if cfg.fill {
                samples.extend(even_pick(&quiet, 200).into_iter().filter_map(|(i, b)| {
                    let t = an.textures[i].as_ref()?;
                    Some(match b {
                        None => t[a].clone(),
                        Some(b) => toi::mirror(&pls[b], &t[b]),
                    })
                }));
            }
            let cap = cfg
                .bases
                .unwrap_or((area.bases() as f32 * f).round() as usize)
                .clamp(1, 32);
            let n = cap.min(samples.len() - 1);
            if let Some(b) = Basis::train(&samples, n, true) {
                let n = b.rows.len().min(n) as u8;
                areas[a].basis = Some(b);
                areas[a].coeffs = n;
                if let Some(pb) = partner {
                    areas[pb].coeffs = n;
                }
            }
        }
    }
    let blend = match cfg.textures {
        TextureMode::Hard => BlendParams {
            gaussian: false,
            smooth_border: false,
            ..Default::default()
        },
        TextureMode::Seam => BlendParams::seam(),
        TextureMode::Blend | TextureMode::Off => BlendParams::default(),
    };
    let setup = Setup {
        width: w,
        height: h,
        fps_num: if an.info.fps_num > 0 {
            an.info.fps_num
        } else {
            25
        },
        fps_den: if an.info.fps_den > 0 {
            an.info.fps_den
        } else {
            1
        },
        frames: an.frames as u32,
        reference_jpeg,
        depth: an.reference_depth.clone(),
        motion,
        areas,
        blend,
        residual: cfg.residual && cfg.textures != TextureMode::Off,
        novelty: cfg.novelty,
        generation: cfg.generation,
        mesh_step: cfg.mesh_step,
        mesh_map: None,
    };
    let body = setup.to_bytes();
    let setup_packet = seal_setup(&body);
    // Code with exactly what the decoder will read.
    let setup = Setup::from_bytes(&body)?;
    let layout = setup.layout();
    let x_ref_dec = setup.reference_textures(decoded_ref.as_raw());
    let scans = if setup.residual {
        setup
            .areas
            .iter()
            .map(|a| super::residual::scan(a.placement.size))
            .collect()
    } else {
        Vec::new()
    };

    let budget = cfg.kbps as f64 * 1000.0 / fps;
    let fitter = cfg.refine.then(|| {
        super::refine::Fitter::new(
            &setup.motion,
            &crate::model::FaceMesh::generic().triangles,
            decoded_ref.as_raw(),
            w,
            h,
            2,
        )
    });
    let report = Report {
        frames: an.frames,
        active: vec![0; 9],
        sent: vec![0; 9],
        residual_sent: vec![0; 9],
        setup_reference_bytes: setup.reference_jpeg.len(),
        setup_bases_bytes: setup
            .areas
            .iter()
            .filter_map(|a| a.basis.as_ref())
            .map(|b| b.encoded_len())
            .sum(),
        ..Default::default()
    };
    let receiver = setup
        .novelty
        .then(|| super::decoder::Decoder::from_setup(setup.clone(), None))
        .transpose()?;
    Ok(FrameCoder {
        receiver,
        floor: 0.0,
        last_motion: None,
        coded: 0,
        texture_gain: 1.0,
        held_ema: 0.0,
        sent_ema: 0.0,
        last_ms: Default::default(),
        setup_packet,
        layout,
        setup,
        placements: an.placements.clone(),
        table: an.table.clone(),
        x_ref_dec,
        x_ref_orig,
        scans,
        fitter,
        cfg: cfg.clone(),
        fps,
        budget,
        burst: 2.0 * budget,
        credit: 0.0,
        report,
        sums: [0.0; 3],
        vertices: 0,
    })
}

/// The per-frame half of the encoder: the setup it announced, the rate control's state and
/// the running report.
/// Milliseconds one sender frame spent per stage (`Tracker::last_ms`, `FrameCoder::last_ms`).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct SenderTimes {
    /// The analysis (`Analyzer::process`).
    pub analysis: f32,
    /// The model adaptation to its points (global, DM, EOM).
    pub adaptation: f32,
    /// The motion's estimate and the analysis-by-synthesis polish (`refine`).
    pub motion: f32,
    /// The textures of interest taken from the frame (`toi::extract`).
    pub textures: f32,
    /// The rate control's texture choice and the packet.
    pub rate: f32,
}

pub struct FrameCoder {
    /// With the novelty layer: the receiver as it will be, to draw what it will show.
    receiver: Option<super::decoder::Decoder>,
    /// The error a bit the last frame's novelty blocks bought at the margin: the areas'
    /// textures must buy as much.
    floor: f64,
    /// The frame index and motion of the last frame coded with a face: the next one's motion
    /// goes as its change from it (a stream that arrives whole; over a lossy link each
    /// frame's motion stands alone).
    last_motion: Option<(usize, Motion)>,
    /// Frames coded (the refresh's row).
    coded: u64,
    /// What the areas' textures removed of the picture's error over what their options
    /// reckoned (in their texture, before the blend spreads and the mesh moves them): their
    /// gains count at this share against the novelty blocks' (a running mean).
    texture_gain: f64,
    /// Running means of the novelty blocks held and sent a frame.
    held_ema: f64,
    sent_ema: f64,
    last_ms: SenderTimes,
    pub setup_packet: Vec<u8>,
    /// The setup as the decoder reads it back (the encoder codes with these numbers).
    pub setup: Setup,
    layout: super::packet::FrameLayout,
    placements: Vec<Placement>,
    table: Vec<WarpSample>,
    x_ref_dec: Vec<Vec<f32>>,
    x_ref_orig: Vec<Vec<f32>>,
    /// Per area, with residuals: its scan.
    scans: Vec<Vec<u32>>,
    fitter: Option<super::refine::Fitter>,
    cfg: EncoderConfig,
    fps: f64,
    budget: f64,
    burst: f64,
    credit: f64,
    report: Report,
    /// Squared offsets: coded vs tracked, basis vs tracked, refined vs coded.
    sums: [f64; 3],
    vertices: usize,
}

/// The bytes before a frame's bits in a call's datagram (`net::media::HEADER`).
pub const CALL_HEADER: usize = 5;

/// The bits a frame packet `len` bytes long costs where it goes: in a call its bits behind
/// the datagram's header (QUIC's own, shared by what a datagram bundles, is the rate
/// control's to leave room for), in a file its record.
fn cost_bits(call: bool, len: usize) -> f64 {
    let bytes = if call {
        len.saturating_sub(FRAME_OVERHEAD) + CALL_HEADER
    } else {
        super::fcv::frame_record_len(len)
    };
    8.0 * bytes as f64
}

impl FrameCoder {
    /// Milliseconds the last frame coded spent in the motion, the textures and the rate.
    pub fn last_ms(&self) -> SenderTimes {
        self.last_ms
    }

    /// A new target rate for the frames from now on (rate adaptation in a call); the bases and
    /// the motion coder keep the size the setup announced.
    pub fn set_kbps(&mut self, kbps: f32) {
        self.budget = kbps.max(0.5) as f64 * 1000.0 / self.fps;
        self.burst = 2.0 * self.budget;
    }

    pub fn kbps(&self) -> f32 {
        (self.budget * self.fps / 1000.0) as f32
    }

    /// One frame packet: frame `i` (RGBA) and its tracked mesh (None: no face).
    pub fn code(
        &mut self,
        k: &dyn Kernels,
        i: usize,
        rgba: &[u8],
        mesh: Option<&[Vec2]>,
    ) -> Result<Vec<u8>> {
        let (w, h) = (self.setup.width, self.setup.height);
        if rgba.len() != (w * h * 4) as usize {
            bail!("frame {i}: {} bytes for a {w}x{h} stream", rgba.len());
        }
        // No banking past the burst: a quiet stretch must not buy a loud second.
        self.credit = (self.credit + self.budget).min(self.burst);
        let seq = (i % 256) as u8;
        let layout = &self.layout;
        // The motion this frame's may be coded against.
        let last = match self.last_motion.take() {
            Some((j, m))
                if !self.cfg.refresh && j + 1 == i && !i.is_multiple_of(WHOLE_MOTION_EVERY) =>
            {
                Some(m)
            }
            _ => None,
        };
        let Some(mesh) = mesh else {
            let p = FrameParams {
                seq,
                ..Default::default()
            };
            let (bytes, _) = self.add_novelty(k, rgba, p, 0.0, None)?;
            self.credit -= cost_bits(self.cfg.refresh, bytes.len());
            return Ok(bytes);
        };
        let t0 = Instant::now();
        let motion = &self.setup.motion;
        let exact = motion.estimate(mesh);
        // The tracked mesh through the basis, unquantized: what the basis alone loses.
        let through_basis = motion.mesh_of(&exact);
        let mut theta0 = exact;
        if motion.kind == MotionBasis::ActionUnits && self.fitter.is_some() {
            // The image decides the expression: starting (and anchoring the prior) at the
            // tracker's projection scored lower on franck (face SSIM .709 against .721).
            for v in &mut theta0[super::motion::POSE..] {
                *v = 0.0;
            }
        }
        let (pose0, coeffs0) = motion.quantize(&theta0);
        let plain = motion.decode(&pose0, &coeffs0);
        let (pose, coeffs) = match &self.fitter {
            Some(f) => motion.quantize(&f.refine(k, motion, rgba, w, h, &theta0)),
            None => (pose0, coeffs0),
        };
        let decoded = motion.decode(&pose, &coeffs);
        for ((p, q), (r, b)) in plain
            .iter()
            .zip(mesh)
            .zip(decoded.iter().zip(&through_basis))
        {
            self.sums[0] += p.distance_squared(*q) as f64;
            self.sums[1] += b.distance_squared(*q) as f64;
            self.sums[2] += r.distance_squared(*p) as f64;
        }
        self.vertices += mesh.len();
        let v: Vec<[f32; 2]> = decoded.iter().map(|p| [p.x, p.y]).collect();
        let t1 = Instant::now();
        let tex = toi::extract(k, &self.placements, &self.table, rgba, w, h, &v);
        let t2 = Instant::now();
        // The container and the face flag.
        let fixed_bits = cost_bits(self.cfg.refresh, FRAME_OVERHEAD) + 1.0;
        let motion_bits = layout.motion_bits(&pose, &coeffs, last.as_ref());
        let flags = (0..layout.area_coeffs.len())
            .filter(|&a| layout.sendable(a))
            .count();
        let mandatory = fixed_bits + (motion_bits as usize + flags) as f64;
        let room = (self.credit - mandatory).max(0.0);
        let (textures, predicted) = choose_textures(
            &self.setup,
            &self.scans,
            &tex,
            &self.x_ref_dec,
            &self.cfg,
            &self.x_ref_orig,
            room,
            // The areas are on the face: their errors count as the face's blocks' do.
            self.floor / novelty::FACE_EMPHASIS,
            self.texture_gain,
            &mut self.report,
        );
        let p = FrameParams {
            seq,
            face: Some(FaceParams {
                pose,
                motion: coeffs,
                textures,
                from_last: false,
            }),
            novelty: Default::default(),
        };
        self.last_motion = p.face.as_ref().map(|f| (i, f.motion_of()));
        let (bytes, plain_len) = self.add_novelty(k, rgba, p, predicted, last.as_ref())?;
        let textured = cost_bits(self.cfg.refresh, plain_len);
        let spent = cost_bits(self.cfg.refresh, bytes.len());
        self.credit -= spent;
        self.report.face_frames += 1;
        self.report.motion_bits += motion_bits as f64;
        self.report.texture_bits += textured - mandatory;
        self.last_ms.motion = (t1 - t0).as_secs_f32() * 1e3;
        self.last_ms.textures = (t2 - t1).as_secs_f32() * 1e3;
        self.last_ms.rate = t2.elapsed().as_secs_f32() * 1e3;
        Ok(bytes)
    }

    /// Frame `p` with the novelty blocks the bits left buy, as its packet, and the packet's
    /// length without them; the receiver's copy shows it. `predicted`: the gain its area
    /// textures reckoned.
    fn add_novelty(
        &mut self,
        k: &dyn Kernels,
        rgba: &[u8],
        mut p: FrameParams,
        predicted: f64,
        last: Option<&Motion>,
    ) -> Result<(Vec<u8>, usize)> {
        // The packet codes the motion as the change from `last`'s; the receiver's copy takes
        // it whole.
        let layout = &self.layout;
        let write = |p: &FrameParams| -> Result<Vec<u8>> {
            match (last, &p.face) {
                (Some(l), Some(f)) => FrameParams {
                    face: Some(f.relative_to(l)?),
                    ..p.clone()
                }
                .write(layout),
                _ => p.write(layout),
            }
        };
        let bytes = write(&p)?;
        let plain_len = bytes.len();
        self.coded += 1;
        let (Some(rx), Some(grid)) = (&mut self.receiver, &self.layout.novelty) else {
            return Ok((bytes, plain_len));
        };
        let scene = rx.scene(k, &p)?;
        let synthesis = rx.render(&scene)?;
        let moved = rx.moved(&scene, None)?;
        let textured = p
            .face
            .as_ref()
            .is_some_and(|f| f.textures.iter().any(|t| t.is_some()));
        // What the textures do in the picture (not under blocks held over them), found below.
        // Every fourth frame: a render is a fifth of a frame's coding time.
        let plain = (textured && predicted > 0.0 && self.coded.is_multiple_of(4))
            .then(|| {
                let mut plain = p.clone();
                if let Some(f) = &mut plain.face {
                    f.textures.iter_mut().for_each(|t| *t = None);
                }
                rx.render(&rx.scene(k, &plain)?)
            })
            .transpose()?;
        let refresh = self
            .cfg
            .refresh
            .then(|| (self.coded % grid.rows().max(1) as u64) as u32);
        let face = p.face.as_ref().map(|f| {
            let m = rx.mesh(f);
            let (lo, hi) = m.iter().fold(
                (glam::Vec2::splat(f32::MAX), glam::Vec2::splat(f32::MIN)),
                |(lo, hi), v| (lo.min(v.truncate()), hi.max(v.truncate())),
            );
            [lo.x, lo.y, hi.x, hi.y]
        });
        let options = grid.options(
            rgba,
            synthesis.as_raw(),
            moved.as_raw(),
            rx.held(),
            refresh,
            face,
        );
        // The margin the blocks would reach with all of this frame's room: the areas must do
        // as well next frame (one frame late, a Lagrangian shared by both layers).
        let room = (self.credit - cost_bits(self.cfg.refresh, FRAME_OVERHEAD + 1)).max(0.0);
        // A block sent is held for frames after at no cost; an area's texture is sent again
        // every frame: the blocks' margin counts for as many frames as blocks are held.
        let persistence = (self.held_ema / self.sent_ema.max(0.1)).clamp(1.0, 25.0);
        self.floor = persistence * novelty::margin(&options, room);
        let left = self.credit - cost_bits(self.cfg.refresh, bytes.len());
        p.novelty = novelty::Novelty {
            refresh,
            blocks: novelty::choose(options, left),
        };
        let held = grid.hold(rx.held(), &p.novelty);
        let bytes = if p.novelty.is_empty() {
            bytes
        } else {
            let with = write(&p)?;
            self.report.novelty_bits += 8.0 * (with.len() - bytes.len()) as f64;
            self.report.novelty_blocks += p.novelty.blocks.len() as f64;
            with
        };
        let held_now = held.iter().filter(|h| **h).count() as f64;
        self.report.novelty_kept += held_now;
        self.held_ema = 0.9 * self.held_ema + 0.1 * held_now;
        self.sent_ema = 0.9 * self.sent_ema + 0.1 * p.novelty.blocks.len() as f64;
        let img = grid.composite(&synthesis, &moved, &p.novelty.blocks, &held);
        if let Some(plain) = plain {
            let without = grid.composite(&plain, &moved, &p.novelty.blocks, &held);
            let removed = grid.error(rgba, without.as_raw()) - grid.error(rgba, img.as_raw());
            let share = (removed / predicted).clamp(0.02, 1.5);
            self.texture_gain = 0.8 * self.texture_gain + 0.2 * share;
        }
        rx.set_held(held);
        rx.show(img, scene, false);
        Ok((bytes, plain_len))
    }

    /// The report over the packets coded.
    pub fn finish(&self, frames: &[Vec<u8>]) -> Report {
        let mut r = self.report.clone();
        let n = r.frames.max(1) as f64;
        r.novelty_bits /= n;
        r.novelty_blocks /= n;
        r.novelty_kept /= n;
        if r.face_frames > 0 {
            r.motion_bits /= r.face_frames as f64;
            r.texture_bits /= r.face_frames as f64;
        }
        let n = self.vertices.max(1) as f64;
        r.motion_rms_px = (self.sums[0] / n).sqrt();
        r.motion_basis_rms_px = (self.sums[1] / n).sqrt();
        r.refine_shift_px = (self.sums[2] / n).sqrt();
        let fps = self.fps;
        let win = fps.round().max(1.0) as usize;
        let sizes: Vec<usize> = frames.iter().map(|f| f.len() + 1).collect();
        r.peak_kbps_1s = sizes
            .windows(win.min(sizes.len()).max(1))
            .map(|s| s.iter().sum::<usize>() as f64 * 8.0 / (s.len() as f64 / fps) / 1000.0)
            .fold(0.0, f64::max);
        r
    }
}

/// The rate control's texture choice for one frame. Each area offers options, a cost in bits
/// and the squared error it removes (weighted by the pixels the area covers): its first j
/// eigen coefficients, and its residual at each quantizer step. Greedily, within `room` bits,
/// the change of one area's option that removes the most error per added bit is taken, first
/// among the active areas, then, with `cfg.fill`, among all; none that removes less than
/// `floor` error a bit (what the novelty layer's blocks bought last frame).
#[allow(clippy::too_many_arguments)]
fn choose_textures(
    setup: &Setup,
    scans: &[Vec<u32>],
    tex: &[Vec<f32>],
    x_ref: &[Vec<f32>],
    cfg: &EncoderConfig,
    x_ref_orig: &[Vec<f32>],
    room: f64,
    floor: f64,
    scale: f64,
    report: &mut Report,
) -> (Vec<Option<TextureCode>>, f64) {
    let na = setup.areas.len();
    // options[a]: (bits, error removed, code); the first is sending nothing.
    let mut options: Vec<Vec<(f64, f64, Option<TextureCode>)>> = vec![vec![(0.0, 0.0, None)]; na];
    let mut active = vec![false; na];
    let mode_bit = setup.residual as usize as f64;
    for a in 0..na {
        let pl = &setup.areas[a].placement;
        active[a] = toi::correlation(pl, &x_ref_orig[a], &tex[a]) < cfg.thresholds[a];
        if !(active[a] || cfg.fill) {
            continue;
        }
        report.active[a] += active[a] as usize;
        let weight = scale * pl.pixels() as f64 / pl.dim() as f64;
        let eigen = setup.basis_of(a);
        if let Some((basis, mirrored)) = eigen {
            let n = setup.areas[a].coeffs as usize;
            let x = if mirrored {
                toi::mirror(pl, &tex[a])
            } else {
                tex[a].clone()
            };
            let xr = if mirrored {
                toi::mirror(pl, &x_ref[a])
            } else {
                x_ref[a].clone()
            };
            let err = |v: &[f32]| -> f64 {
                v.iter()
                    .zip(&x)
                    .map(|(p, q)| ((p - q) as f64).powi(2))
                    .sum()
            };
            let e_none = err(&xr);
            let y = basis.project(&x, n);
            let lv: Vec<u8> = y
                .iter()
                .zip(&basis.sigma)
                .map(|(&v, &s)| quantize(v, s) as u8)
                .collect();
            let mut r = basis.mean.clone();
            for (j, &l) in lv.iter().enumerate() {
                let c = dequantize(l as u32, basis.sigma[j]);
                for (v, b) in r.iter_mut().zip(&basis.rows[j]) {
                    *v += c * b;
                }
                options[a].push((
                    mode_bit + (5 + COEFF_BITS as usize * (j + 1)) as f64,
                    weight * (e_none - err(&r)),
                    Some(TextureCode::Eigen(lv[..=j].to_vec())),
                ));
            }
        }
        if let Some(scan) = scans.get(a) {
            let d: Vec<f32> = tex[a].iter().zip(&x_ref[a]).map(|(x, r)| x - r).collect();
            let c = residual::forward(pl.size, &d);
            let total: f64 = c.iter().map(|v| (*v as f64).powi(2)).sum();
            for step in 0..residual::STEPS.len() as u8 {
                let q = residual::quantize(&c, scan, step);
                if q.coeffs.is_empty() {
                    continue;
                }
                options[a].push((
                    eigen.is_some() as usize as f64 + residual::bits(&q) as f64,
                    weight * (total - residual::error(&q, &c, scan, total)),
                    Some(TextureCode::Residual(q)),
                ));
            }
        }
    }
    let mut chosen = vec![0usize; na];
    let (left, _) = allocate::greedy(&options, &mut chosen, room, |a| active[a], floor);
    if cfg.fill {
        allocate::greedy(&options, &mut chosen, left, |_| true, floor);
    }
    let predicted = chosen
        .iter()
        .zip(&options)
        .map(|(&o, opts)| opts[o].1)
        .sum::<f64>()
        / scale;
    let codes = options
        .into_iter()
        .zip(chosen)
        .enumerate()
        .map(|(a, (mut opts, o))| {
            let code = opts.swap_remove(o).2;
            if let Some(c) = &code {
                report.sent[a] += 1;
                report.residual_sent[a] += matches!(c, TextureCode::Residual(_)) as usize;
            }
            code
        })
        .collect();
    (codes, predicted)
}
