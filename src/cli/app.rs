//! `facecall app` and `facecall preview`: the desktop app, or with no display the loopback
//! preview headless into files.

use std::path::PathBuf;

use clap::{Args, Parser};

use super::common::has_display;
use facecall::capture;

/// The desktop app's options (`facecall app`, `facecall preview`).
#[derive(Args, Clone)]
pub struct AppArgs {
    /// A clip to use as the camera (.y4m or frames); default: the first camera, or the sample
    /// clip when there is none.
    #[arg(long)]
    input: Option<PathBuf>,
    /// Use the software Vulkan adapter (Mesa lavapipe) for the window.
    #[arg(long)]
    software_adapter: bool,
    /// Run the analysis on the window's GPU (default: when it is a real GPU, not lavapipe).
    #[arg(long, conflicts_with = "cpu")]
    gpu_compute: bool,
    /// Run the analysis on the CPU references.
    #[arg(long)]
    cpu: bool,
    /// The person's face model (default: person.fcm in the platform's data directory).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Listen for a call straight away on PORT or ADDR:PORT (prints the code as JSON).
    #[arg(long, conflicts_with = "call")]
    listen: Option<String>,
    /// Call CODE@HOST:PORT straight away.
    #[arg(long)]
    call: Option<String>,
    /// Make a room on this relay (HOST:PORT) straight away, or with --join, join one.
    #[arg(long, conflicts_with_all = ["listen", "call"])]
    relay: Option<String>,
    /// The room code to join on --relay.
    #[arg(long, requires = "relay")]
    join: Option<String>,
    /// Your name, as the others in a room see it.
    #[arg(long)]
    name: Option<String>,
    /// Target bitrate, kbit/s.
    #[arg(long)]
    kbps: Option<f32>,
    /// Face frames the coder learns from before it codes.
    #[arg(long)]
    train_frames: Option<usize>,
    /// Save a screenshot of the window to this PNG after --screenshot-after seconds.
    #[arg(long)]
    screenshot: Option<PathBuf>,
    #[arg(long, default_value_t = 20.0)]
    screenshot_after: f64,
    /// Close the window after this many seconds (scripted runs).
    #[arg(long)]
    exit_after: Option<f64>,
    /// The network the preview simulates (the call's --impair keys; the preview uses loss,
    /// delay and jitter), e.g. loss=0.2,delay=100ms,jitter=30ms.
    #[arg(long)]
    impair: Option<String>,
    /// The window's size, WIDTHxHEIGHT (default 1280x800, or what the last run left).
    #[arg(long, value_parser = parse_size)]
    size: Option<[f32; 2]>,
    /// Ignore the remembered settings and window size, and remember nothing of this run.
    #[arg(long)]
    fresh: bool,
}

impl AppArgs {
    /// The app as `facecall` with no command opens it.
    pub fn defaults() -> Self {
        #[derive(Parser)]
        struct Defaults {
            #[command(flatten)]
            a: AppArgs,
        }
        Defaults::parse_from(["facecall"]).a
    }

    pub fn run(self, start: facecall::ui::Start) -> anyhow::Result<()> {
        let a = self;
        if !has_display() && a.listen.is_none() && a.call.is_none() {
            // No window to open: the same loopback, headless, into files.
            let input = match &a.input {
                Some(p) => p.to_string_lossy().into_owned(),
                None => capture::sample_clip()?.to_string_lossy().into_owned(),
            };
            let speech = facecall::audio::wav::speech_track_for(std::path::Path::new(&input));
            eprintln!(
            "facecall: no display, so no window: running the loopback preview headless on {input}; \
             writing out/preview/decoded.y4m, side_by_side.png and stats.json{}",
            if speech.is_some() { ", and its voice to out/preview/voice.wav" } else { "" }
        );
            let mut argv = vec![
                "facecall".to_string(),
                "encode".into(),
                input,
                "-o".into(),
                "out/preview/stream.fcv".into(),
                "--loopback".into(),
                "out/preview".into(),
            ];
            if let Some(k) = a.kbps {
                argv.extend(["--kbps".into(), k.to_string()]);
            }
            if let Some(m) = &a.model {
                argv.extend(["--model".into(), m.to_string_lossy().into_owned()]);
            }
            if a.software_adapter {
                argv.push("--software-adapter".into());
            } else if a.cpu {
                argv.push("--cpu".into());
            }
            super::Cli::parse_from(argv).run()?;
            if let Some(speech) = speech {
                // The voice through its own loopback: Opus, the play-out buffer, the decoder.
                super::Cli::parse_from([
                    "facecall".to_string(),
                    "voice".into(),
                    speech.to_string_lossy().into_owned(),
                    "-o".into(),
                    "out/preview/voice.wav".into(),
                ])
                .run()?;
            }
            return Ok(());
        }
        let opts = facecall::ui::AppOptions {
            start,
            input: a.input,
            model_path: a.model,
            listen: a.listen,
            dial: a.call,
            room: a.relay.map(|r| (r, a.join)),
            name: a.name,
            train_frames: a.train_frames,
            kbps: a.kbps,
            screenshot: a.screenshot.map(|p| (p, a.screenshot_after)),
            exit_after: a.exit_after,
            gpu_compute: if a.cpu {
                Some(false)
            } else if a.gpu_compute {
                Some(true)
            } else {
                None
            },
            fresh: a.fresh,
            launched: super::LAUNCHED.get().copied(),
            network: match &a.impair {
                Some(s) => {
                    let p = facecall::net::impair::Impairment::parse(s)?;
                    Some(facecall::ui::settings::Network {
                        loss: p.loss as f32,
                        delay_ms: p.delay.as_secs_f32() * 1e3,
                        jitter_ms: p.jitter.as_secs_f32() * 1e3,
                    })
                }
                None => None,
            },
            ..Default::default()
        };
        facecall::ui::run(opts, a.software_adapter, a.size)
    }
}

fn parse_size(s: &str) -> Result<[f32; 2], String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{s}: expected WIDTHxHEIGHT, e.g. 1280x800"))?;
    let n = |v: &str| {
        v.trim()
            .parse::<u16>()
            .ok()
            .filter(|&v| v >= 200)
            .map(f32::from)
            .ok_or_else(|| format!("{s}: sizes are whole numbers from 200 up"))
    };
    Ok([n(w)?, n(h)?])
}
