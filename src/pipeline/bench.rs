//! `bench-codec`: facecall against H.264 and AV1 at the same total bytes, scored over one face
//! mask shared by every codec (`codec::score`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use image::RgbaImage;

use crate::capture::{FrameSource, Y4mReader};
use crate::codec::baseline::{self, Baseline};
use crate::codec::encoder::{EncoderConfig, TextureMode};
use crate::codec::fcv;
use crate::codec::score::{face_masks, Quality, Scorer};
use crate::codec::stream::{decode_stream, drop_packets, DecodeStats};
use crate::gpu::kernels::Kernels;
use crate::render::MeshRenderer;

use super::clip;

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
    /// The coder's options at every rate (its rate, and its texture mode in the ablation, are
    /// the benchmark's).
    pub coder: EncoderConfig,
    /// Reference at the clip's most typical face (`clip::typical_frame`), not the first.
    pub typical_reference: bool,
}

fn decode_scored(
    k: &dyn Kernels,
    renderer: Option<Arc<MeshRenderer>>,
    stream: &fcv::Stream,
    original: &Path,
    masks: &[Option<Vec<bool>>],
) -> Result<(Quality, DecodeStats)> {
    let boundary = crate::codec::decoder::Decoder::new(&stream.setup, None)?.warp_boundary();
    let mut scorer = Scorer::new(original, masks)?.with_boundary(boundary);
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
    let from = clip::reference_from(k, &spec, opts.typical_reference, opts.frames)?;
    let mut src = crate::capture::open_source(&spec)?;
    let an = clip::analyse(k, src.as_mut(), model, opts.frames, from, true)?;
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
        // The ablation's last row is the coder as configured: the one the baselines match.
        let mut modes = Vec::new();
        if opts.ablation {
            modes.extend([
                (TextureMode::Off, "facecall, no texture update"),
                (TextureMode::Hard, "facecall, update, no blending"),
                (TextureMode::Blend, "facecall, update, thesis blending"),
            ]);
            modes.retain(|m| m.0 != opts.coder.textures);
        }
        modes.push((opts.coder.textures, "facecall"));
        let mut total_bytes = 0u64;
        // Where facecall's warp ends: the baselines' pictures are measured there too.
        let mut boundary = Vec::new();
        for &(mode, name) in &modes {
            let cfg = EncoderConfig {
                kbps: rate,
                textures: mode,
                ..opts.coder.clone()
            };
            let mut src = crate::capture::open_source(&spec)?;
            let enc = clip::encode(k, &an, src.as_mut(), &cfg, false)?;
            let mut file = Vec::new();
            fcv::write(&mut file, &enc.setup, &enc.frames)?;
            let setup_bytes = fcv::record_len(&enc.setup) + 4;
            let frame_bytes: usize = enc.frames.iter().map(|f| fcv::record_len(f)).sum();
            let stream = fcv::parse(&file)?;
            let (q, _) = decode_scored(k, renderer.clone(), &stream, &clip, &masks)?;
            let row = Row {
                codec: name.to_string(),
                target_kbps: rate,
                kbps: frame_bytes as f64 * 8.0 / seconds / 1000.0,
                kbps_total: file.len() as f64 * 8.0 / seconds / 1000.0,
                quality: q,
            };
            eprintln!(
                "bench-codec: {name} @ {rate} kbit/s: setup {setup_bytes} B (bases {} B, reference {} B), motion {:.1} bit/frame ({:.2} px rms, refined by {:.2}), textures {:.1} bit/frame, novelty {:.1} bit/frame ({:.1} blocks, {:.1} kept), peak {:.2} kbit/s over 1 s",
                enc.report.setup_bases_bytes,
                enc.report.setup_reference_bytes,
                enc.report.motion_bits,
                enc.report.motion_rms_px,
                enc.report.refine_shift_px,
                enc.report.texture_bits,
                enc.report.novelty_bits,
                enc.report.novelty_blocks,
                enc.report.novelty_kept,
                enc.report.peak_kbps_1s
            );
            emit(row, &mut rows);
            if mode == opts.coder.textures {
                total_bytes = file.len() as u64;
                boundary = crate::codec::decoder::Decoder::new(&enc.setup, None)?.warp_boundary();
                if let Some(p) = opts.loss {
                    let lossy = fcv::Stream {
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
            let mut scorer = Scorer::new(&clip, &masks)?.with_boundary(boundary.clone());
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
        "{:<34} {:>6} {:>8} {:>10} | {:>9} {:>8} {:>8} | {:>9} {:>8} | {:>5} {:>6}",
        "codec",
        "target",
        "kbit/s",
        "kbit/s all",
        "face PSNR",
        "SSIM",
        "SNR",
        "frame PSNR",
        "SSIM",
        "seam",
        "blocks"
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
            "{:<34} {:>6} {:>8} {:>10} | {:>9.2} {:>8.4} {:>8.2} | {:>9.2} {:>8.4} | {:>5.2} {:>6.2}",
            r.codec,
            r.target_kbps,
            rate(r.kbps),
            rate(r.kbps_total),
            q.face.psnr,
            q.face.ssim,
            q.face.snr,
            q.frame.psnr,
            q.frame.ssim,
            q.seam,
            q.block_edges
        );
    }
}
