//! `facecall voice`: speech through the voice path alone (Opus, a simulated link, the
//! play-out buffer) into a WAV, to hear and score (`../shared/tools/speechq.py`).

use std::path::PathBuf;

use clap::Args;
use facecall::audio::{loopback, voice, wav, SAMPLE_RATE};
use facecall::net::impair::{Impairment, Rng};

#[derive(Args)]
pub struct VoiceArgs {
    /// Speech to send (a WAV of any rate and channel count).
    input: PathBuf,
    /// What the listener hears, as a 48-kHz mono WAV.
    #[arg(short, long)]
    output: PathBuf,
    /// The voice's rate, kbit/s (Opus, 6 and up).
    #[arg(long, default_value_t = voice::DEFAULT_KBPS)]
    audio_kbps: f32,
    /// The simulated network (the call's --impair keys: loss, delay, jitter, reorder, dup,
    /// blackout).
    #[arg(long)]
    impair: Option<String>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

impl VoiceArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let x = wav::read_speech(&self.input)?;
        let plan = match &self.impair {
            Some(s) => Impairment::parse(s)?,
            None => Impairment::default(),
        };
        let mut rng = Rng::new(self.seed);
        let (heard, report) = loopback::run(&x, self.audio_kbps, &mut |t| plan.fate(t, &mut rng))?;
        wav::write_speech(&self.output, &heard, SAMPLE_RATE)?;
        eprintln!(
            "voice: {:.1} s at {:.2} kbit/s ({} of {} frames DTX); {} played, {} rebuilt from FEC, {} concealed (longest gap {} ms); play-out delay {:.0} ms -> {}",
            x.len() as f64 / SAMPLE_RATE as f64,
            report.kbps,
            report.dtx_frames,
            report.frames,
            report.jitter.played,
            report.jitter.recovered,
            report.jitter.concealed,
            report.longest_gap_ms,
            report.target_ms,
            self.output.display()
        );
        println!("{}", serde_json::to_string(&report)?);
        Ok(())
    }
}
