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
    /// The clip's length.
    pub seconds: f64,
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
    boundary: &[u32],
) -> Result<(Quality, DecodeStats)> {
    let mut scorer = Scorer::new(original, masks)?.with_boundary(boundary.to_vec());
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
        // Where facecall's warp ends (the configured coder's, the last mode): the baselines'
        // pictures are measured there too.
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
            let setup_bytes = fcv::setup_record_len(&enc.setup);
            let frame_bytes = file.len() - setup_bytes;
            let stream = fcv::parse(&file)?;
            boundary = crate::codec::decoder::Decoder::new(&enc.setup, None)?.warp_boundary();
            let (q, _) = decode_scored(k, renderer.clone(), &stream, &clip, &masks, &boundary)?;
            let row = Row {
                codec: name.to_string(),
                target_kbps: rate,
                kbps: frame_bytes as f64 * 8.0 / seconds / 1000.0,
                kbps_total: file.len() as f64 * 8.0 / seconds / 1000.0,
                quality: q,
                seconds,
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
                if let Some(p) = opts.loss {
                    let lossy = fcv::Stream {
                        setup: stream.setup.clone(),
                        frames: drop_packets(&stream.frames, p, 1),
                        trailing: 0,
                    };
                    let (q, st) =
                        decode_scored(k, renderer.clone(), &lossy, &clip, &masks, &boundary)?;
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
                            seconds,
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
                    seconds,
                },
                &mut rows,
            );
        }
    }
    Ok(rows)
}

/// Where facecall overtakes a baseline in a call of some length: its setup is paid once, its
/// frames by the second, and the baseline's rate for the same face SSIM is read off the
/// baseline's rows (log-linear between them).
#[derive(Clone, Debug, serde::Serialize)]
pub struct Crossover {
    pub target_kbps: f32,
    pub face_ssim: f64,
    /// The baseline's total rate at facecall's face SSIM; None: below its lowest row, whose
    /// rate `floor_kbps` is.
    pub baseline_kbps: Option<f64>,
    pub floor_kbps: f64,
    /// Call length past which facecall's bytes (setup included) are fewer than the
    /// baseline's at `baseline_kbps` (or, below it, at its floor); None: never.
    pub seconds: Option<f64>,
}

/// Crossovers of the facecall rows with `baseline`'s rows.
pub fn crossovers(rows: &[Row], baseline: &str) -> Vec<Crossover> {
    let mut base: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.codec == baseline && r.kbps_total.is_finite())
        .map(|r| (r.kbps_total, r.quality.face.ssim))
        .collect();
    base.sort_by(|a, b| a.0.total_cmp(&b.0));
    let Some(&(floor, floor_ssim)) = base.first() else {
        return Vec::new();
    };
    rows.iter()
        .filter(|r| r.codec == "facecall" && r.kbps_total.is_finite())
        .map(|r| {
            let s = r.quality.face.ssim;
            let (top, top_ssim) = base[base.len() - 1];
            // Below the lowest row the baseline's rate is not known (at most its floor); above
            // the highest, at least its top rate.
            let rate = if s <= floor_ssim {
                None
            } else if s > top_ssim {
                Some(top)
            } else {
                base.windows(2)
                    .find(|w| w[0].1 < s && s <= w[1].1)
                    .map(|w| {
                        let t = (s - w[0].1) / (w[1].1 - w[0].1).max(1e-12);
                        (w[0].0.ln() + t * (w[1].0.ln() - w[0].0.ln())).exp()
                    })
            };
            let setup_kbits = (r.kbps_total - r.kbps) * r.seconds;
            let versus = rate.unwrap_or(floor);
            Crossover {
                target_kbps: r.target_kbps,
                face_ssim: s,
                baseline_kbps: rate,
                floor_kbps: floor,
                seconds: (versus > r.kbps).then(|| setup_kbits / (versus - r.kbps)),
            }
        })
        .collect()
}

/// One line a facecall row: where it overtakes `baseline`.
pub fn print_crossovers(rows: &[Row], baseline: &str) {
    for c in crossovers(rows, baseline) {
        let rate = match c.baseline_kbps {
            Some(r) => format!("{baseline} needs {r:.2} kbit/s for it"),
            None => format!(
                "{baseline} does better at its lowest rate measured, {:.2} kbit/s",
                c.floor_kbps
            ),
        };
        let when = match c.seconds {
            Some(t) => format!("facecall's bytes, setup included, are fewer past {t:.0} s of call"),
            None => "facecall's frames alone cost more: it never overtakes".into(),
        };
        println!(
            "crossover @ {} kbit/s: face SSIM {:.4}; {rate}; {when}",
            c.target_kbps, c.face_ssim
        );
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn row(codec: &str, kbps: f64, total: f64, ssim: f64) -> Row {
        let mut quality = Quality::default();
        quality.face.ssim = ssim;
        Row {
            codec: codec.into(),
            target_kbps: kbps as f32,
            kbps,
            kbps_total: total,
            quality,
            seconds: 30.0,
        }
    }

    #[test]
    fn facecall_overtakes_where_its_setup_is_paid_at_the_baselines_rate_for_its_quality() {
        let rows = [
            // 8 kbit/s of frames and 30 kB of setup over 30 s: 16 kbit/s in all.
            row("facecall", 8.0, 16.0, 0.93),
            row("facecall", 4.0, 12.0, 0.85),
            row("facecall", 20.0, 28.0, 0.99),
            row("facecall", 16.0, 24.0, 0.92),
            row("av1-aom", 10.0, 10.0, 0.90),
            row("av1-aom", 20.0, 20.0, 0.96),
        ];
        let c = crossovers(&rows, "av1-aom");
        assert_eq!(c.len(), 4);
        // 0.93 lies halfway: √(10·20) kbit/s; the setup's 240 kbit at √200 − 8 a second.
        let r = c[0].baseline_kbps.unwrap();
        assert!((r - 200f64.sqrt()).abs() < 1e-9);
        assert!((c[0].seconds.unwrap() - 240.0 / (r - 8.0)).abs() < 1e-9);
        // Below AV1's lowest row: compared at its floor, 10 kbit/s.
        assert_eq!(c[1].baseline_kbps, None);
        assert!((c[1].seconds.unwrap() - 240.0 / 6.0).abs() < 1e-9);
        // Above its highest: at least its top rate, and 20 kbit/s of frames never overtake it.
        assert_eq!(c[2].baseline_kbps, Some(20.0));
        assert_eq!(c[2].seconds, None);
        // Frames at more than the baseline's whole rate never overtake.
        assert!(c[3].baseline_kbps.unwrap() < 16.0);
        assert_eq!(c[3].seconds, None);
    }
}
