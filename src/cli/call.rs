//! `facecall call`: a call, in the app's window or headless (a clip as the camera, the other
//! side recorded).

use std::path::PathBuf;

use clap::Args;
use facecall::net::headless::{dial, listen, Side};

use super::common::{has_display, input_or_sample, Backend, CoderArgs, ModelSpec};

#[derive(Args)]
pub struct CallArgs {
    /// The listener's CODE@HOST:PORT (omit with --listen, or with --relay).
    target: Option<String>,
    /// A room call through this relay (`facecall relay`), HOST:PORT: with --create or
    /// --join CODE. Two to four people, each behind any NAT.
    #[arg(long, conflicts_with_all = ["target", "listen"])]
    relay: Option<String>,
    /// Make a room on the relay and print {"room": "CODE"} first: give the others the code.
    #[arg(long, requires = "relay", conflicts_with = "join")]
    create: bool,
    /// Join the room of this code on the relay.
    #[arg(long, requires = "relay")]
    join: Option<String>,
    /// Your name, as the others see it (default: the user's login name).
    #[arg(long)]
    name: Option<String>,
    /// Record each other participant's face and voice to DIR/<id>.y4m and DIR/<id>.wav.
    #[arg(long)]
    record_dir: Option<PathBuf>,
    /// Wait for a caller on [ADDR:]PORT (port 0: any free port).
    #[arg(long, conflicts_with = "target")]
    listen: Option<String>,
    /// No window: the input clip plays as the camera and the other side is recorded (without
    /// it, the call opens in the app's window when there is a display).
    #[arg(long)]
    headless: bool,
    /// A .y4m clip to send as the camera (default: the sample clip in assets/), or a
    /// stream from `encode` (.fcv) to send as coded, at its own frame rate.
    #[arg(long)]
    input: Option<String>,
    /// Record every frame shown of the other person to this .y4m.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Target rate of the frame packets, kbit/s (lowered when the path carries less).
    #[arg(long, default_value_t = 8.0)]
    kbps: f32,
    /// Speech to send as the microphone (a WAV of any rate and channel count; looped with
    /// --loop). Headless without it, this side sends no sound.
    #[arg(long)]
    audio_input: Option<PathBuf>,
    /// Record the other person's voice to this WAV (48 kHz mono, one sample per sample they
    /// captured from their first frame, concealment included).
    #[arg(long)]
    record_audio: Option<PathBuf>,
    /// The voice's rate, kbit/s (Opus, 6 and up; given way to last when the path narrows).
    #[arg(long, default_value_t = facecall::audio::voice::DEFAULT_KBPS)]
    audio_kbps: f32,
    #[command(flatten)]
    coder: CoderArgs,
    /// Hang up after this many captured frames.
    #[arg(long)]
    frames: Option<u64>,
    /// A simulated bad network under QUIC, e.g. loss=0.2,reorder=0.05,jitter=100ms,
    /// delay=80ms,dup=0.01,blackout=10s+3s,rate=3kbit@20s,queue=300ms.
    #[arg(long)]
    impair: Option<String>,
    /// Replay the clip slower than its own rate (0.01..1), so a machine too slow for
    /// real time codes every frame; the coder still codes at the clip's rate.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Start the clip over at its end (a short clip for a long call).
    #[arg(long = "loop")]
    looped: bool,
    /// The face model: a .fcm from `enroll`, "generic", or "auto" (enrolled from the
    /// input's first frames; the default).
    #[arg(long)]
    model: Option<ModelSpec>,
    /// Seed of the simulated network.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Frames a datagram may carry: 2 (the default) halves QUIC's per-packet cost at
    /// the price of up to a frame period of waiting; 1 sends each frame at once.
    #[arg(long, default_value_t = facecall::net::headless::DEFAULT_BUNDLE)]
    bundle: usize,
    /// Send the trained setup only (the call's first picture waits for it) instead of a quick
    /// one first and the trained one beside the frames.
    #[arg(long)]
    no_progressive: bool,
    #[command(flatten)]
    backend: Backend,
}

/// Face frames a call's coder learns from before it starts, unless `--train-frames` says.
const TRAIN_FRAMES: usize = 40;

impl CallArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let a = self;
        let mut coder = a.coder.config(a.kbps)?;
        let train_frames = coder.train_frames.unwrap_or(TRAIN_FRAMES).max(1);
        // The call's analysis holds exactly the frames it trained on.
        coder.train_frames = None;
        let display = has_display();
        if !a.headless && !display {
            eprintln!(
                "call: no display; running headless (the other side is recorded with --record)"
            );
        }
        if !a.headless && display {
            if a.input
                .as_deref()
                .is_some_and(|i| i.to_ascii_lowercase().ends_with(".fcv"))
            {
                anyhow::bail!("call: a coded stream (.fcv) is sent with --headless; the window sends a camera or a clip");
            }
            let link = facecall::net::link::LinkConfig {
                impair: match &a.impair {
                    Some(s) => facecall::net::impair::Impairment::parse(s)?,
                    None => Default::default(),
                },
                seed: a.seed,
                ..Default::default()
            };
            let opts = facecall::ui::AppOptions {
                start: facecall::ui::Start::Home,
                input: a.input.map(PathBuf::from),
                model_path: match a.model {
                    Some(ModelSpec::File(p)) => Some(p),
                    _ => None,
                },
                listen: a.listen,
                dial: a.target,
                room: a.relay.clone().map(|r| (r, a.join.clone())),
                name: a.name.clone(),
                train_frames: Some(train_frames),
                kbps: Some(a.kbps),
                gpu_compute: a.backend.cpu.then_some(false),
                link,
                launched: super::LAUNCHED.get().copied(),
                ..Default::default()
            };
            return facecall::ui::run(opts, a.backend.software_adapter, None);
        }
        if let Some(p) = &a.audio_input {
            // A speech file that is not one is refused now, not after the enrolment.
            facecall::audio::wav::read_speech(p)?;
        }
        let input = input_or_sample(a.input, "call: no --input given, sending")?;
        let mut side = Side::new(input.clone());
        side.record = a.record;
        side.coder = coder;
        side.frames = a.frames;
        side.speed = a.speed;
        side.looped = a.looped;
        side.train_frames = train_frames;
        side.compute = a.backend.choice();
        side.link.seed = a.seed;
        side.bundle = a.bundle.clamp(1, 8);
        side.progressive = !a.no_progressive;
        side.audio_input = a.audio_input.or_else(|| {
            let t = facecall::audio::wav::speech_track_for(std::path::Path::new(&input))?;
            eprintln!("call: sending {} as the voice", t.display());
            Some(t)
        });
        side.record_audio = a.record_audio;
        if !(a.audio_kbps.is_finite() && a.audio_kbps >= facecall::audio::voice::MIN_KBPS) {
            anyhow::bail!(
                "call: --audio-kbps {}: give {} or more",
                a.audio_kbps,
                facecall::audio::voice::MIN_KBPS
            );
        }
        side.audio_kbps = a.audio_kbps;
        if let Some(spec) = &a.impair {
            side.link.impair = facecall::net::impair::Impairment::parse(spec)?;
            if a.relay.is_none() && side.link.impair.way != facecall::net::impair::Way::Both {
                anyhow::bail!("call: --impair way= is for a room's path to the relay (--relay); a direct call impairs what each side sends");
            }
        }
        let spec = a.model.clone().unwrap_or(if input.ends_with(".fcv") {
            ModelSpec::Generic
        } else {
            ModelSpec::Auto
        });
        side.model = match spec {
            ModelSpec::Auto => spec.resolve(a.backend.kernels()?.as_ref(), &input, "call")?,
            other => other.resolve(&facecall::gpu::cpu::CpuKernels, &input, "call")?,
        };
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        if let Some(relay) = &a.relay {
            return room_call(
                relay,
                a.create,
                a.join.as_deref(),
                a.name.clone(),
                a.record_dir.clone(),
                &side,
                stop,
            );
        }
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()?;
        let report = rt.block_on(async {
        on_ctrl_c(&stop, "hanging up");
        match (&a.listen, &a.target) {
            (Some(l), _) => {
                let addr = facecall::net::link::parse_listen(l)?;
                listen(&side, addr, None, Some(stop.clone()), |bound, code| {
                    println!(
                        "{}",
                        serde_json::json!({"listening": bound.to_string(), "code": code.to_string()})
                    );
                    let host = if bound.ip().is_unspecified() {
                        facecall::net::link::outward_ip().unwrap_or(bound.ip())
                    } else {
                        bound.ip()
                    };
                    eprintln!(
                        "call: waiting for the other person. Give them: facecall call {code}@{}",
                        std::net::SocketAddr::new(host, bound.port())
                    );
                })
                .await
            }
            (None, Some(t)) => {
                let (code, addr) = facecall::net::link::parse_peer(t)?;
                eprintln!("call: calling {addr}");
                dial(&side, &code, addr, None, Some(stop.clone())).await
            }
            (None, None) => anyhow::bail!("call: give CODE@HOST:PORT to call, or --listen PORT"),
        }
    })?;
        eprintln!(
            "call: {} after {:.1} s: sent {} frames, received {} ({} concealed, {:.1} % lost), \
         {:.2} kbit/s media, {:.2} kbit/s voice, {:.2} kbit/s on the wire, RTT {:.1} ms",
            report.ended,
            report.seconds,
            report.sent_frames,
            report.received_frames,
            report.concealed_frames,
            100.0 * report.loss,
            report.kbps_media,
            report.kbps_audio,
            report.kbps_wire,
            report.rtt_ms
        );
        if report.audio_sent_frames + report.audio_received_frames > 0 {
            let held = match report.audio_held_frames {
                0 => String::new(),
                n => format!(" ({n} held back for the first picture on a narrow path)"),
            };
            eprintln!(
                "call: voice sent {} frames{held}, received {} ({} ms concealed, longest gap {} ms); \
                 lip sync {:+.0} ms median, {:.0} ms p95",
                report.audio_sent_frames.saturating_sub(report.audio_held_frames),
                report.audio_received_frames,
                report.audio_concealed_ms,
                report.audio_longest_gap_ms,
                report.av_offset_ms.median,
                report.av_offset_ms.p95_abs
            );
        }
        println!("{}", report.json_line());
        match report.ended.exit_code() {
            0 => Ok(()),
            code => Err(super::Exit(code).into()),
        }
    }
}

/// A headless call in a room on a relay: the first stdout line gives the room's code
/// (with --create), the last the report.
fn room_call(
    relay: &str,
    create: bool,
    join: Option<&str>,
    name: Option<String>,
    record_dir: Option<PathBuf>,
    side: &Side,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> anyhow::Result<()> {
    use facecall::net::room::{call, link::RoomLink, RoomCode};
    use std::net::ToSocketAddrs;
    let addr = relay
        .to_socket_addrs()
        .map_err(|e| anyhow::anyhow!("call: --relay {relay}: {e}"))?
        .next()
        .ok_or_else(|| anyhow::anyhow!("call: --relay {relay}: no address"))?;
    let code = match (create, join) {
        (true, _) => RoomCode::generate()?,
        (false, Some(c)) => {
            RoomCode::parse(c).map_err(|e| anyhow::anyhow!("call: --join {c}: {e}"))?
        }
        (false, None) => anyhow::bail!("call: with --relay, give --create or --join CODE"),
    };
    let name = name
        .or_else(|| std::env::var("USER").ok())
        .unwrap_or_else(|| "someone".into());
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let report = rt.block_on(async {
        on_ctrl_c(&stop, "leaving the room");
        let link = RoomLink::join(
            addr,
            &code,
            std::time::Instant::now(),
            &side.link.impair,
            side.link.seed,
        )
        .await?;
        if create {
            println!("{}", serde_json::json!({"room": code.to_string()}));
            eprintln!("call: room made on {addr}. Give the others: facecall call --relay {relay} --join {code}");
        } else {
            eprintln!("call: joined the room on {addr}");
        }
        let wait = (!create).then_some(call::JOIN_WAIT);
        let mut r = call::run_headless(link, side, name, record_dir, wait, stop, true).await?;
        r.room = code.room();
        anyhow::Ok(r)
    })?;
    for p in &report.peers {
        eprintln!(
            "call: {} ({}): received {} frames ({} concealed), {} voice frames ({} concealed), {:.2} kbit/s",
            p.name.as_deref().unwrap_or("?"),
            p.id,
            p.received_frames,
            p.concealed_frames,
            p.audio_received_frames,
            p.audio_concealed_frames,
            p.kbps_wire
        );
    }
    println!("{}", report.json_line());
    if report.ended == "nobody" {
        eprintln!("call: no one is in that room (is the code right?)");
        return Err(super::Exit(3).into());
    }
    Ok(())
}

/// Ctrl-c sets `stop` (the call hangs up as the person would); call inside the runtime.
fn on_ctrl_c(stop: &std::sync::Arc<std::sync::atomic::AtomicBool>, what: &'static str) {
    let stop = stop.clone();
    tokio::spawn(async move {
        if tokio::signal::ctrl_c().await.is_ok() {
            eprintln!("call: {what}");
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
        }
    });
}
