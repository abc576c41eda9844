//! `facecall encode`: a clip coded as facecall packets (.fcv), and with `--loopback` decoded
//! again as the receiver would.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use facecall::capture;
use facecall::codec::{fcv, toi};
use facecall::pipeline::{clip, loopback};

use super::common::{input_or_sample, Backend, CoderArgs, ModelSpec};

#[derive(Args)]
pub struct EncodeArgs {
    /// A .y4m file (or image folder); default: the sample clip in assets/.
    input: Option<String>,
    #[arg(short, long)]
    output: PathBuf,
    /// Target rate of the frame packets, kbit/s.
    #[arg(long, default_value_t = 8.0)]
    kbps: f32,
    /// The face model to adapt: a .fcm from `enroll`, "generic", or "auto" (enroll from the
    /// clip's first frames).
    #[arg(long, default_value = "auto")]
    model: ModelSpec,
    /// Code only the first N frames.
    #[arg(long)]
    frames: Option<usize>,
    /// Also decode the stream here, as the receiver would: DIR/decoded.y4m, a side-by-side
    /// PNG of a frame (the tracked mesh over the original, and the decoded frame) and
    /// DIR/stats.json with the face-region quality.
    #[arg(long)]
    loopback: Option<PathBuf>,
    #[command(flatten)]
    coder: CoderArgs,
    #[command(flatten)]
    backend: Backend,
}

impl EncodeArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let k = self.backend.kernels()?;
        let input = input_or_sample(self.input, "encode: no input given, coding")?;
        let cfg = self.coder.config(self.kbps)?;
        let model = self.model.resolve(k.as_ref(), &input, "encode")?;
        let from = clip::reference_from(
            k.as_ref(),
            &input,
            self.coder.typical_reference(),
            self.frames,
        )?;
        let mut src = capture::open_source(&input)?;
        let an = clip::analyse(k.as_ref(), src.as_mut(), model, self.frames, from, true)?;
        let mut src = capture::open_source(&input)?;
        let enc = clip::encode(k.as_ref(), &an, src.as_mut(), &cfg, true)?;
        let mut file = Vec::new();
        fcv::write(&mut file, &enc.setup, &enc.frames)?;
        let output = &self.output;
        if let Some(d) = output.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(d).with_context(|| format!("{}", d.display()))?;
        }
        std::fs::write(output, &file).with_context(|| format!("{}", output.display()))?;
        let fps = an.info.fps_num.max(1) as f64 / an.info.fps_den.max(1) as f64;
        let seconds = an.frames as f64 / fps;
        let bytes_setup = fcv::setup_record_len(&enc.setup);
        let bytes_frames = file.len() - bytes_setup;
        let r = &enc.report;
        eprintln!(
            "encode: {} frames ({} with a face) in {:.1} s; setup {bytes_setup} B (reference {} B, eigen textures {} B); motion {:.1} bit/frame, adds {:.2} px rms ({:.2} of it the basis), analysis by synthesis moves it {:.2} px rms; textures {:.1} bit/frame; peak {:.2} kbit/s over 1 s",
            an.frames, r.face_frames, an.seconds, r.setup_reference_bytes, r.setup_bases_bytes,
            r.motion_bits, r.motion_rms_px, r.motion_basis_rms_px, r.refine_shift_px, r.texture_bits, r.peak_kbps_1s
        );
        for (i, a) in toi::AREAS.iter().enumerate() {
            eprintln!(
                "encode:   {:<13} active in {:>4} frames, updated in {:>4} ({} as residuals)",
                a.name(),
                r.active[i],
                r.sent[i],
                r.residual_sent[i]
            );
        }
        if let Some(dir) = &self.loopback {
            let l = loopback::run(k.as_ref(), self.backend.renderer(), &input, &an, &enc, dir)?;
            let q = &l.quality;
            eprintln!(
                "encode: loopback: {} frames decoded ({} concealed) at {:.1} fps; face PSNR {:.2} dB, SSIM {:.4}, SNR {:.2} dB; frame PSNR {:.2}, SSIM {:.4}; wrote {}/decoded.y4m, side_by_side.png (frame {}), stats.json",
                l.decode.frames, l.decode.concealed,
                l.decode.frames as f64 / l.decode.seconds.max(1e-9),
                q.face.psnr, q.face.ssim, q.face.snr, q.frame.psnr, q.frame.ssim,
                dir.display(), l.frame
            );
        }
        println!(
            "{}",
            serde_json::json!({
                "frames": an.frames,
                "bytes_setup": bytes_setup,
                "bytes_frames": bytes_frames,
                "kbps": bytes_frames as f64 * 8.0 / seconds / 1000.0,
                "kbps_total": file.len() as f64 * 8.0 / seconds / 1000.0,
            })
        );
        Ok(())
    }
}
