//! `facecall bench-codec`: facecall against H.264 and AV1 at the same total bytes.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use facecall::codec::baseline::Baseline;
use facecall::pipeline::bench::{self, BenchOptions};

use super::common::{Backend, CoderArgs};

#[derive(Args)]
pub struct BenchCodecArgs {
    /// A .y4m clip.
    input: PathBuf,
    #[arg(long, value_delimiter = ',', default_value = "4,8,16")]
    kbps: Vec<f32>,
    /// Face mask from these reference landmarks (JSON lines) instead of the adapted mesh.
    #[arg(long)]
    landmarks: Option<PathBuf>,
    /// Skip the H.264 / AV1 runs.
    #[arg(long)]
    no_baselines: bool,
    /// Also decode with this share of frame packets dropped.
    #[arg(long)]
    loss: Option<f64>,
    /// Also run the thesis's Table 5.2 ablation at each rate.
    #[arg(long)]
    ablation: bool,
    #[arg(long)]
    frames: Option<usize>,
    /// Where the streams and decoded clips go.
    #[arg(long, default_value = "target/bench-codec")]
    workdir: PathBuf,
    /// Also write the table as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    #[command(flatten)]
    coder: CoderArgs,
    #[command(flatten)]
    backend: Backend,
}

impl BenchCodecArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let k = self.backend.kernels()?;
        // Every rate is checked; the benchmark sets its own rate on the configuration.
        let first = *self
            .kbps
            .first()
            .context("--kbps: give at least one rate")?;
        let coder = self.coder.config(first)?;
        for &rate in &self.kbps[1..] {
            self.coder.config(rate)?;
        }
        let opts = BenchOptions {
            rates: self.kbps,
            landmarks: self.landmarks,
            baselines: !self.no_baselines,
            loss: self.loss,
            ablation: self.ablation,
            frames: self.frames,
            workdir: self.workdir,
            coder,
            typical_reference: self.coder.typical_reference(),
        };
        let rows = bench::run(
            k.as_ref(),
            self.backend.renderer(),
            &self.input,
            &opts,
            &mut |r| {
                eprintln!(
                    "bench-codec: {} @ {} kbit/s: face SSIM {:.4}",
                    r.codec, r.target_kbps, r.quality.face.ssim
                );
            },
        )?;
        bench::print_table(&rows);
        bench::print_crossovers(&rows, Baseline::Aom.name());
        if let Some(j) = self.json {
            std::fs::write(&j, serde_json::to_string_pretty(&rows)?)
                .with_context(|| format!("{}", j.display()))?;
        }
        Ok(())
    }
}
