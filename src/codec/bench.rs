//! `bench-codec`: facecall against H.264 and AV1 at the same total bytes, scored over one face
//! mask shared by every codec (the original's adapted mesh, or reference landmarks).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use glam::Vec2;
use image::RgbaImage;

use super::baseline::{self, Baseline};
use super::encoder::{self, Analysis, EncoderConfig, TextureMode};
use super::quality::{frame_scores, Accumulator, Scores};
use super::stream::{decode_stream, drop_packets};
use crate::capture::FrameSource;
use crate::capture::Y4mReader;
use crate::gpu::kernels::Kernels;
use crate::render::MeshRenderer;

/// Pixels inside any triangle of a mesh (pixel centres at integers).
pub fn mesh_mask(vertices: &[Vec2], triangles: &[[u32; 3]], width: u32, height: u32) -> Vec<bool> {
    let mut m = vec![false; (width * height) as usize];
    for t in triangles {
        if t.iter().any(|&i| i as usize >= vertices.len()) {
            continue;
        }
        let p = t.map(|i| vertices[i as usize]);
        crate::render::raster::for_each_pixel(p, width, height, 1, |x, y, _| {
            m[(y * width + x) as usize] = true;
        });
    }
    m
}

/// BT.601 luma of an RGBA8 buffer, as the analysis computes it.
pub fn luma(rgba: &[u8]) -> Vec<u8> {
    rgba.chunks_exact(4)
        .map(|p| {
            (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
                .round()
                .clamp(0.0, 255.0) as u8
        })
        .collect()
}

/// Face masks for every frame: reference landmarks when given, else the original's mesh.
pub fn face_masks(an: &Analysis, landmarks: Option<&Path>) -> Result<Vec<Option<Vec<bool>>>> {
    let (w, h) = (an.info.width, an.info.height);
    if let Some(path) = landmarks {
        let refs = crate::analysis::eval::read_jsonl(path)?;
        return Ok((0..an.frames)
            .map(|i| landmark_mask(&refs, i as u64, w, h))
            .collect());
    }
    let tris = crate::model::FaceMesh::generic().triangles;
    Ok(an
        .meshes
        .iter()
        .map(|m| m.as_ref().map(|m| mesh_mask(m, &tris, w, h)))
        .collect())
}

type References = std::collections::BTreeMap<u64, serde_json::Value>;

/// The face polygon of reference landmarks of frame `i`, as a mask.
fn landmark_mask(refs: &References, i: u64, w: u32, h: u32) -> Option<Vec<bool>> {
    let pts: std::collections::BTreeMap<u32, (f32, f32)> = refs
        .get(&i)
        .map(crate::analysis::eval::points)
        .unwrap_or_default()
        .into_iter()
        .map(|(k, (x, y))| (k, (x as f32, y as f32)))
        .collect();
    super::quality::landmark_face_polygon(&pts)
        .map(|poly| super::quality::polygon_mask(&poly, w, h))
}

/// Face-region and whole-frame scores of a decoded sequence against the original.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct Quality {
    pub face: Scores,
    pub frame: Scores,
    pub face_frames: usize,
}

/// Scores decoded frames (as they come) against the original clip, frame by frame.
pub struct Scorer<'a> {
    original: Y4mReader,
    masks: &'a [Option<Vec<bool>>],
    face: Accumulator,
    frame: Accumulator,
    index: usize,
}

impl<'a> Scorer<'a> {
    pub fn new(original: &Path, masks: &'a [Option<Vec<bool>>]) -> Result<Self> {
        Ok(Self {
            original: Y4mReader::open(original)?,
            masks,
            face: Accumulator::new(),
            frame: Accumulator::new(),
            index: 0,
        })
    }

    pub fn push(&mut self, decoded_rgba: &[u8]) -> Result<()> {
        let Some(orig) = self.original.next_frame()? else {
            anyhow::bail!("decoded clip is longer than the original");
        };
        let (w, h) = (orig.width, orig.height);
        let (a, b) = (luma(&orig.rgba), luma(decoded_rgba));
        if let Some(s) = frame_scores(&a, &b, w, h, None) {
            self.frame.push(s);
        }
        if let Some(Some(m)) = self.masks.get(self.index) {
            if let Some(s) = frame_scores(&a, &b, w, h, Some(m)) {
                self.face.push(s);
            }
        }
        self.index += 1;
        Ok(())
    }

    pub fn finish(self) -> Quality {
        Quality {
            face_frames: self.face.count(),
            face: self.face.mean().unwrap_or_default(),
            frame: self.frame.mean().unwrap_or_default(),
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct Row {
    pub codec: String,
    /// Rate asked for.
    pub target_kbps: f32,
    /// Frame packets (facecall) or the whole stream (baselines), kbit/s.
    pub kbps: f64,
    /// Everything, the setup included.
    pub kbps_total: f64,
    pub quality: Quality,
}

pub struct BenchOptions {
    pub rates: Vec<f32>,
    pub landmarks: Option<PathBuf>,
    pub baselines: bool,
    /// Also decode with this share of the frame packets dropped.
    pub loss: Option<f64>,
    /// Also run the Table 5.2 ablation (no update / no blending / blending) at each rate.
    pub ablation: bool,
    pub frames: Option<usize>,
    pub workdir: PathBuf,
    pub train_frames: Option<usize>,
    pub no_refine: bool,
    pub thresholds: Option<[f32; 9]>,
    /// `EncoderConfig::fill`.
    pub fill: bool,
    /// `EncoderConfig::residual`.
    pub residual: bool,
    pub motion_basis: super::motion::MotionBasis,
    pub motion_coeffs: Option<usize>,
    pub motion_step: Option<f32>,
    /// Reference at the clip's most typical face (`reference::typical_frame`), not the first.
    pub typical_reference: bool,
}

fn decode_scored(
    k: &dyn Kernels,
    renderer: Option<Arc<MeshRenderer>>,
    stream: &super::fcv::Stream,
    original: &Path,
    masks: &[Option<Vec<bool>>],
) -> Result<(Quality, super::stream::DecodeStats)> {
    let mut scorer = Scorer::new(original, masks)?;
    let stats = decode_stream(k, renderer, stream, &mut |img: RgbaImage| {
        scorer.push(img.as_raw())
    })?;
    Ok((scorer.finish(), stats))
}

/// Runs the benchmark; `input` must be a .y4m (the baselines read it with ffmpeg).
pub fn run(
    k: &dyn Kernels,
    renderer: Option<Arc<MeshRenderer>>,
    input: &Path,
    opts: &BenchOptions,
    log: &mut dyn FnMut(&Row),
) -> Result<Vec<Row>> {
    std::fs::create_dir_all(&opts.workdir)
        .with_context(|| format!("{}", opts.workdir.display()))?;
    let spec = input.to_string_lossy().into_owned();
    let model = {
        let mut src = crate::capture::open_source(&spec)?;
        match crate::model::enroll::video::enroll_video(k, src.as_mut(), 10) {
            Ok(e) => e.model,
            Err(e) => {
                eprintln!("bench-codec: {e:#}; coding with the generic model");
                crate::model::FaceModel::generic()
            }
        }
    };
    let from = super::reference::reference_from(k, &spec, opts.typical_reference, opts.frames)?;
    let mut src = crate::capture::open_source(&spec)?;
    let an = encoder::analyse(k, src.as_mut(), model, opts.frames, from, true)?;
    let masks = face_masks(&an, opts.landmarks.as_deref())?;
    // The baselines code the same first frames; the scorer stops with the decoded clip.
    let clip = input.to_path_buf();
    let fps = an.info.fps_num as f64 / an.info.fps_den.max(1) as f64;
    let seconds = an.frames as f64 / fps;
    let mut rows = Vec::new();
    let mut emit = |r: Row, rows: &mut Vec<Row>| {
        log(&r);
        rows.push(r);
    };
    for &rate in &opts.rates {
        let modes: &[(TextureMode, &str)] = if opts.ablation {
            &[
                (TextureMode::Off, "facecall, no texture update"),
                (TextureMode::Hard, "facecall, update, no blending"),
                (TextureMode::Blend, "facecall, update, thesis blending"),
                (TextureMode::Seam, "facecall"),
            ]
        } else {
            &[(TextureMode::Seam, "facecall")]
        };
        let mut total_bytes = 0u64;
        for &(mode, name) in modes {
            let mut cfg = EncoderConfig::new(rate);
            cfg.textures = mode;
            cfg.train_frames = opts.train_frames;
            cfg.refine = !opts.no_refine;
            cfg.motion_coeffs = opts.motion_coeffs;
            cfg.motion_basis = opts.motion_basis;
            cfg.motion_step = opts.motion_step;
            if let Some(t) = opts.thresholds {
                cfg.thresholds = t;
            }
            cfg.fill = opts.fill;
            cfg.residual = opts.residual;
            let mut src = crate::capture::open_source(&spec)?;
            let enc = encoder::encode(k, &an, src.as_mut(), &cfg, false)?;
            let mut file = Vec::new();
            super::fcv::write(&mut file, &enc.setup, &enc.frames)?;
            let setup_bytes = super::fcv::record_len(&enc.setup) + 4;
            let frame_bytes: usize = enc.frames.iter().map(|f| super::fcv::record_len(f)).sum();
            let stream = super::fcv::parse(&file)?;
            let (q, _) = decode_scored(k, renderer.clone(), &stream, &clip, &masks)?;
            let row = Row {
                codec: name.to_string(),
                target_kbps: rate,
                kbps: frame_bytes as f64 * 8.0 / seconds / 1000.0,
                kbps_total: file.len() as f64 * 8.0 / seconds / 1000.0,
                quality: q,
            };
            eprintln!(
                "bench-codec: {name} @ {rate} kbit/s: setup {setup_bytes} B (bases {} B, reference {} B), motion {:.1} bit/frame ({:.2} px rms, refined by {:.2}), textures {:.1} bit/frame, peak {:.2} kbit/s over 1 s",
                enc.report.setup_bases_bytes,
                enc.report.setup_reference_bytes,
                enc.report.motion_bits,
                enc.report.motion_rms_px,
                enc.report.refine_shift_px,
                enc.report.texture_bits,
                enc.report.peak_kbps_1s
            );
            emit(row, &mut rows);
            if mode == TextureMode::Seam {
                total_bytes = file.len() as u64;
                if let Some(p) = opts.loss {
                    let lossy = super::fcv::Stream {
                        setup: stream.setup.clone(),
                        frames: drop_packets(&stream.frames, p, 1),
                        trailing: 0,
                    };
                    let (q, st) = decode_scored(k, renderer.clone(), &lossy, &clip, &masks)?;
                    eprintln!(
                        "bench-codec: {:.0} % of frame packets dropped: {} frames concealed of {}",
                        p * 100.0,
                        st.concealed,
                        st.frames
                    );
                    emit(
                        Row {
                            codec: format!("facecall, {:.0} % packets lost", p * 100.0),
                            target_kbps: rate,
                            kbps: f64::NAN,
                            kbps_total: f64::NAN,
                            quality: q,
                        },
                        &mut rows,
                    );
                }
            }
        }
        if !opts.baselines {
            continue;
        }
        for b in [Baseline::X264, Baseline::Aom] {
            if !baseline::available(b) {
                eprintln!(
                    "bench-codec: {} not available through ffmpeg; skipped",
                    b.name()
                );
                continue;
            }
            let dir = opts.workdir.join(format!("{}-{rate}", b.name()));
            std::fs::create_dir_all(&dir)?;
            let run = match baseline::run(b, &clip, an.frames, fps, total_bytes, &dir) {
                Ok(r) => r,
                Err(e) => {
                    eprintln!("bench-codec: {}: {e:#}", b.name());
                    continue;
                }
            };
            let mut scorer = Scorer::new(&clip, &masks)?;
            let mut dec = Y4mReader::open(&run.decoded)?;
            while let Some(f) = dec.next_frame()? {
                scorer.push(&f.rgba)?;
            }
            emit(
                Row {
                    codec: b.name().to_string(),
                    target_kbps: rate,
                    kbps: run.kbps,
                    kbps_total: run.kbps,
                    quality: scorer.finish(),
                },
                &mut rows,
            );
        }
    }
    Ok(rows)
}

pub fn print_table(rows: &[Row]) {
    println!(
        "{:<34} {:>6} {:>8} {:>10} | {:>9} {:>8} {:>8} | {:>9} {:>8}",
        "codec", "target", "kbit/s", "kbit/s all", "face PSNR", "SSIM", "SNR", "frame PSNR", "SSIM"
    );
    for r in rows {
        let q = &r.quality;
        let rate = |v: f64| {
            if v.is_finite() {
                format!("{v:.2}")
            } else {
                "-".into()
            }
        };
        println!(
            "{:<34} {:>6} {:>8} {:>10} | {:>9.2} {:>8.4} {:>8.2} | {:>9.2} {:>8.4}",
            r.codec,
            r.target_kbps,
            rate(r.kbps),
            rate(r.kbps_total),
            q.face.psnr,
            q.face.ssim,
            q.face.snr,
            q.frame.psnr,
            q.frame.ssim
        );
    }
}

/// Scores a recording against the clip it shows: recording frame j against clip frame
/// `from + j` (the clip started over at its end with `looped`), the first `skip` left out, the face masked by reference
/// landmarks when given (frame `i` of the clip takes the landmarks of frame `i mod length`).
pub fn compare(
    recording: &Path,
    original: &str,
    from: u64,
    skip: u64,
    looped: bool,
    landmarks: Option<&Path>,
) -> Result<Quality> {
    let refs = landmarks
        .map(crate::analysis::eval::read_jsonl)
        .transpose()?;
    let mut rec = Y4mReader::open(recording)?;
    let mut orig = crate::capture::Replay::open(original, looped, 1.0)?;
    let known = orig.clip_info().frames;
    let length = known.unwrap_or(u64::MAX).max(1);
    // A looped clip shows frame `from` where it shows `from mod length`: start there, so the
    // offset costs at most one pass over the clip whatever its size.
    let start = match known {
        Some(n) if looped => from % n.max(1),
        Some(n) if from >= n => {
            anyhow::bail!("{original} has {n} frames, fewer than --from {from} (--loop to wrap)")
        }
        _ => from,
    };
    for i in 0..start {
        if orig.next_frame()?.is_none() {
            anyhow::bail!("{original} has {i} frames, fewer than --from {from}");
        }
    }
    let (mut face, mut frame) = (Accumulator::new(), Accumulator::new());
    let mut recorded = 0u64;
    while let Some(r) = rec.next_frame()? {
        let i = start + recorded;
        recorded += 1;
        if recorded <= skip {
            orig.next_frame()?;
            continue;
        }
        let Some(o) = orig.next_frame()? else {
            anyhow::bail!("the recording is longer than {original} (from frame {from})");
        };
        if (o.width, o.height) != (r.width, r.height) {
            anyhow::bail!(
                "the recording is {}x{}, {original} {}x{}",
                r.width,
                r.height,
                o.width,
                o.height
            );
        }
        let (w, h) = (o.width, o.height);
        let (a, b) = (luma(&o.rgba), luma(&r.rgba));
        if let Some(s) = frame_scores(&a, &b, w, h, None) {
            frame.push(s);
        }
        if let Some(m) = refs
            .as_ref()
            .and_then(|r| landmark_mask(r, i % length, w, h))
        {
            if let Some(s) = frame_scores(&a, &b, w, h, Some(&m)) {
                face.push(s);
            }
        }
    }
    if frame.count() == 0 {
        anyhow::bail!(
            "nothing to score: {} holds {recorded} frames{}",
            recording.display(),
            if recorded > 0 {
                format!(", and --skip {skip} leaves none")
            } else {
                String::new()
            }
        );
    }
    Ok(Quality {
        face_frames: face.count(),
        face: face.mean().unwrap_or_default(),
        frame: frame.mean().unwrap_or_default(),
    })
}
