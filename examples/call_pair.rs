//! Two headless calls back to back on 127.0.0.1, in one process, on one clock: each side
//! sends its clip and records the other's; prints both stats lines and the glass-to-glass
//! latency per stage (frames A sends, as B shows them, and the other way).
//!
//! cargo run --release --example call_pair -- CLIP_A.y4m CLIP_B.y4m --out /tmp/pair \
//!     [--kbps 8] [--frames 480] [--speed 0.2] [--loop] [--impair loss=0.2,jitter=100ms] \
//!     [--audio A.wav B.wav]

use std::path::PathBuf;

use clap::Parser;
use facecall::gpu::Choice;
use facecall::net::headless::{latency_stages, pair_on_loopback, Side};
use facecall::net::impair::Impairment;

#[derive(Parser)]
struct Args {
    a: String,
    b: String,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 8.0)]
    kbps: f32,
    #[arg(long)]
    frames: Option<u64>,
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    #[arg(long = "loop")]
    looped: bool,
    #[arg(long, default_value_t = 40)]
    train_frames: usize,
    #[arg(long)]
    impair: Option<String>,
    /// The trained setup only, no quick one first.
    #[arg(long)]
    no_progressive: bool,
    #[arg(long, default_value_t = facecall::net::headless::DEFAULT_BUNDLE)]
    bundle: usize,
    /// Speech each side sends (A's, B's), recorded as received beside the clips.
    #[arg(long, num_args = 2)]
    audio: Vec<PathBuf>,
    #[arg(long, default_value_t = facecall::audio::voice::DEFAULT_KBPS)]
    audio_kbps: f32,
    /// Lavapipe (or a real GPU) instead of the CPU kernels.
    #[arg(long)]
    gpu: bool,
    #[arg(long)]
    software_adapter: bool,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let a = Args::parse();
    std::fs::create_dir_all(&a.out)?;
    let impair = a
        .impair
        .as_deref()
        .map(Impairment::parse)
        .transpose()?
        .unwrap_or_default();
    let make = |input: &str, name: &str, seed: u64| {
        let mut s = Side::new(input);
        s.record = Some(a.out.join(format!("{name}_received.y4m")));
        if let Some(speech) = a.audio.get(usize::from(name == "b")) {
            s.audio_input = Some(speech.clone());
            s.record_audio = Some(a.out.join(format!("{name}_received.wav")));
            s.audio_kbps = a.audio_kbps;
        }
        s.coder.kbps = a.kbps;
        s.frames = a.frames;
        s.speed = a.speed;
        s.looped = a.looped;
        s.train_frames = a.train_frames;
        s.progressive = !a.no_progressive;
        s.link.impair = impair.clone();
        s.link.seed = seed;
        s.bundle = a.bundle;
        s.compute = if a.gpu || a.software_adapter {
            Choice::Gpu {
                software: a.software_adapter,
                all_gpu: false,
            }
        } else {
            Choice::Cpu
        };
        s
    };
    let (ra, rb) = pair_on_loopback(&make(&a.a, "a", 1), &make(&a.b, "b", 2))?;
    println!("{}", ra.json_line());
    println!("{}", rb.json_line());
    for (from, to, tx, rx) in [("A", "B", &ra, &rb), ("B", "A", &rb, &ra)] {
        // The longest stretch without a new picture (a blackout's length plus the recovery).
        let gap = rx
            .recv_times
            .windows(2)
            .map(|w| w[1].shown.saturating_sub(w[0].shown))
            .max()
            .unwrap_or(0);
        eprintln!(
            "{from}'s frames at {to}: longest time without a new picture {:.2} s",
            gap as f64 / 1e6
        );
        eprintln!("latency, {from}'s frames shown at {to} (ms): stage, median, p95");
        for (stage, med, p95) in latency_stages(tx, rx) {
            eprintln!("  {stage:<16} {med:8.1} {p95:8.1}");
        }
    }
    Ok(())
}
