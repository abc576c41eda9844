//! `facecall echo`: the echo canceller on a simulated laptop call, to measure and to listen to.
//! The microphone is the near talker plus the far talker through a simulated room; what comes
//! out should be the near talker alone.

use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::Args;
use facecall::audio::echo::{convolve, room_impulse_response, EchoCanceller};
use facecall::audio::{wav, FRAME_SAMPLES, SAMPLE_RATE};

#[derive(Args)]
pub struct EchoArgs {
    /// The near talker (what the microphone should keep).
    #[arg(long)]
    near: PathBuf,
    /// The far talker (what the loudspeaker plays, and what comes back).
    #[arg(long)]
    far: PathBuf,
    /// The cleaned capture; the raw microphone goes next to it as `<OUT>.mic.wav`.
    #[arg(short, long)]
    output: PathBuf,
    /// Echo path length the canceller covers.
    #[arg(long, default_value_t = 250)]
    tail_ms: u32,
    /// Which simulated room (its impulse response is 200 ms long).
    #[arg(long, default_value_t = 1)]
    room_seed: u64,
    /// Canceller off: the output is the raw microphone (a baseline to score against).
    #[arg(long)]
    off: bool,
}

/// `<stem>.mic.wav` beside `out`.
fn mic_path(out: &Path) -> PathBuf {
    let stem = out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    out.with_file_name(format!("{stem}.mic.wav"))
}

fn db(num: f64, den: f64) -> Option<f64> {
    (num > 0.0 && den > 0.0).then(|| 10.0 * (num / den).log10())
}

impl EchoArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let near = wav::read_speech(&self.near)?;
        let far = wav::read_speech(&self.far)?;
        let frame = FRAME_SAMPLES;
        let n = near.len().max(far.len()).div_ceil(frame) * frame;
        let mut near_p = near;
        near_p.resize(n, 0.0);
        let mut far_p = far;
        far_p.resize(n, 0.0);
        let ir = room_impulse_response(SAMPLE_RATE, 200, self.room_seed);
        let mut echo = convolve(&far_p, &ir);
        echo.truncate(n);
        echo.resize(n, 0.0);
        let mic: Vec<f32> = near_p.iter().zip(&echo).map(|(a, b)| a + b).collect();

        let mut aec = EchoCanceller::new(SAMPLE_RATE, frame, self.tail_ms);
        aec.set_enabled(!self.off);
        let mut out = vec![0.0f32; n];
        let t0 = Instant::now();
        for ((o, m), f) in out
            .chunks_exact_mut(frame)
            .zip(mic.chunks_exact(frame))
            .zip(far_p.chunks_exact(frame))
        {
            aec.process(m, f, o);
        }
        let secs = t0.elapsed().as_secs_f64();
        // Line the output up with the microphone, so that the two files can be scored alike.
        if !self.off {
            out.drain(..aec.latency().min(n));
            out.resize(n, 0.0);
        }

        // ERLE after 2 s of convergence: over everything (double talk included, so the near
        // talker's distortion counts as residual), and over the frames where only the far end
        // talks.
        let start = 2 * SAMPLE_RATE as usize / frame;
        let (mut echo_e, mut res_e, mut fo_echo, mut fo_res) = (0f64, 0f64, 0f64, 0f64);
        for i in start..n / frame {
            let r = i * frame..(i + 1) * frame;
            let e: f64 = echo[r.clone()].iter().map(|v| (*v as f64).powi(2)).sum();
            let near_e: f64 = near_p[r.clone()].iter().map(|v| (*v as f64).powi(2)).sum();
            let res: f64 = r.map(|j| ((out[j] - near_p[j]) as f64).powi(2)).sum();
            echo_e += e;
            res_e += res;
            // Near below -60 dBFS, echo above -50 dBFS.
            if near_e < 1e-6 * frame as f64 && e > 1e-5 * frame as f64 {
                fo_echo += e;
                fo_res += res;
            }
        }
        let erle = db(echo_e, res_e);
        let erle_far_only = db(fo_echo, fo_res);

        wav::write_speech(&self.output, &out, SAMPLE_RATE)?;
        let mic_out = mic_path(&self.output);
        wav::write_speech(&mic_out, &mic, SAMPLE_RATE)?;

        let st = aec.stats();
        let audio_s = n as f64 / SAMPLE_RATE as f64;
        let frames = (n / frame).max(1);
        let report = serde_json::json!({
            "erle_db": erle,
            "erle_far_only_db": erle_far_only,
            "enabled": !self.off,
            "tail_ms": self.tail_ms,
            "room_seed": self.room_seed,
            "latency_samples": if self.off { 0 } else { aec.latency() },
            "seconds": audio_s,
            "us_per_frame": secs * 1e6 / frames as f64,
            "realtime_fraction": secs / audio_s.max(1e-9),
            "stats": {
                "erle_db": st.erle_db,
                "leak": st.leak,
                "converged": st.converged,
                "frames": st.frames,
                "far_active_frames": st.far_active_frames,
                "double_talk_frames": st.double_talk_frames,
                "foreground_updates": st.foreground_updates,
                "resets": st.resets,
                "bad_input_frames": st.bad_input_frames,
            },
        });
        println!("{report}");
        let show = |v: Option<f64>| v.map_or("n/a".to_string(), |d| format!("{d:.1} dB"));
        eprintln!(
            "echo: {audio_s:.1} s, canceller {}; ERLE after 2 s {} (far-only {}), {} double-talk frames, {:.2}% of real time -> {} (mic: {})",
            if self.off { "off" } else { "on" },
            show(erle),
            show(erle_far_only),
            st.double_talk_frames,
            100.0 * secs / audio_s.max(1e-9),
            self.output.display(),
            mic_out.display()
        );
        Ok(())
    }
}
