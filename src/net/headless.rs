//! Headless calls: a clip replayed as the camera, the other person's frames recorded. What
//! `facecall call --headless` runs, and the helper that puts two such calls back to back on
//! loopback for the integration tests and `cargo run --example call_pair`.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use image::RgbaImage;

use super::call::{self, CallIo, CallOptions, CallReport, Media, Recorder, Screen, Shown};
use super::link::{self, LinkConfig, Listener};
use super::pairing::PairingCode;
use crate::audio::io::{Silent, SpeechFile, SpeechRecorder, VoiceSink, VoiceSource};
use crate::capture::Replay;
use crate::codec::encoder::EncoderConfig;
use crate::codec::packet::open_setup;
use crate::codec::setup::Setup;
use crate::gpu::Choice;
use crate::model::FaceModel;

/// Two small frames a datagram: at ~25 bytes a frame QUIC's per-packet cost is the larger
/// part of the rate, and the second frame of a pair waits for nobody.
pub const DEFAULT_BUNDLE: usize = 2;

/// One side of a headless call.
#[derive(Clone)]
pub struct Side {
    /// A clip (analysed and coded live) or a stream from `encode` (.fcv, sent as coded).
    pub input: String,
    pub record: Option<PathBuf>,
    /// The coder's options; its `kbps` is the rate the call starts at (lowered when the path
    /// carries less).
    pub coder: EncoderConfig,
    pub frames: Option<u64>,
    /// Replay pace (1: the clip's own rate).
    pub speed: f64,
    pub looped: bool,
    pub train_frames: usize,
    pub model: FaceModel,
    pub link: LinkConfig,
    pub compute: Choice,
    /// Frames a datagram may carry.
    pub bundle: usize,
    /// Speech to send (any WAV; None: this side sends no sound), the peer's as received, and
    /// the voice's rate.
    pub audio_input: Option<PathBuf>,
    pub record_audio: Option<PathBuf>,
    pub audio_kbps: f32,
    /// A quick setup first, the trained one beside the frames (`CallOptions::progressive`).
    pub progressive: bool,
}

impl Side {
    pub fn new(input: impl Into<String>) -> Self {
        Self {
            input: input.into(),
            record: None,
            coder: EncoderConfig::new(8.0),
            frames: None,
            speed: 1.0,
            looped: false,
            train_frames: 40,
            model: FaceModel::generic(),
            link: LinkConfig::default(),
            compute: Choice::Cpu,
            bundle: DEFAULT_BUNDLE,
            audio_input: None,
            record_audio: None,
            audio_kbps: crate::audio::voice::DEFAULT_KBPS,
            progressive: true,
        }
    }
}

/// Drops what it is shown (a side that only sends).
pub(super) struct Nowhere;

impl Screen for Nowhere {
    fn show(&mut self, _: &RgbaImage, _: Shown) -> Result<()> {
        Ok(())
    }
}

pub(super) fn io(side: &Side) -> Result<(CallIo, CallOptions)> {
    let media = if side.input.to_ascii_lowercase().ends_with(".fcv") {
        let stream = crate::codec::fcv::read_file(Path::new(&side.input))?;
        let fps = Setup::from_bytes(&open_setup(&stream.setup)?)?.fps();
        Media::Coded {
            stream,
            fps,
            period: Duration::from_secs_f64(1.0 / (fps * side.speed)),
            looped: side.looped,
        }
    } else {
        let replay = Replay::open(&side.input, side.looped, side.speed)
            .with_context(|| side.input.clone())?;
        Media::Live {
            codec_info: replay.clip_info().clone(),
            source: Box::new(replay),
            kernels: side.compute.kernels()?,
            model: Box::new(side.model.clone()),
        }
    };
    let screen: Box<dyn Screen> = match &side.record {
        Some(p) => Box::new(Recorder::new(p)),
        None => Box::new(Nowhere),
    };
    let voice_source: Option<Box<dyn VoiceSource>> = match &side.audio_input {
        Some(p) => Some(Box::new(SpeechFile::open(p, side.looped)?)),
        None => None,
    };
    let voice_sink: Box<dyn VoiceSink> = match &side.record_audio {
        Some(p) => Box::new(SpeechRecorder::create(p)?),
        None => Box::new(Silent::default()),
    };
    let io = CallIo {
        media,
        decode_kernels: side.compute.kernels()?,
        renderer: side.compute.renderer(),
        screen,
        voice_source,
        voice_sink,
    };
    let opts = CallOptions {
        encoder: side.coder.clone(),
        voice_kbps: side.audio_kbps,
        train_frames: side.train_frames,
        max_frames: side.frames,
        epoch: Instant::now(),
        stop: Arc::new(AtomicBool::new(false)),
        bundle: side.bundle,
        watch: None,
        progressive: side.progressive,
    };
    Ok((io, opts))
}

/// Listens on `addr`, tells `on_listening` the bound address and the code, runs the call.
pub async fn listen(
    side: &Side,
    addr: SocketAddr,
    epoch: Option<Instant>,
    stop: Option<Arc<AtomicBool>>,
    on_listening: impl FnOnce(SocketAddr, PairingCode),
) -> Result<CallReport> {
    let (io, mut opts) = io(side)?;
    opts.epoch = epoch.unwrap_or(opts.epoch);
    opts.stop = stop.unwrap_or(opts.stop);
    let l = Listener::bind(addr, &side.link)?;
    on_listening(l.addr, l.code);
    paired_call(l.accept(), "hung up before anyone called", io, opts).await
}

/// Runs the call on the session `pairing` gives. A pairing that fails, or that the user hangs
/// up on (`cancelled` says how), ends it as a call that never went through, with its report.
async fn paired_call(
    pairing: impl std::future::Future<Output = Result<link::Session>>,
    cancelled: &str,
    io: CallIo,
    opts: CallOptions,
) -> Result<CallReport> {
    let started = Instant::now();
    let session = tokio::select! {
        s = pairing => s,
        _ = hung_up(&opts.stop) => Err(anyhow::anyhow!("{cancelled}")),
    };
    match session {
        Ok(s) => call::run(s, io, opts).await,
        Err(e) => Ok(CallReport::no_peer(&e, started.elapsed().as_secs_f64())),
    }
}

/// Resolves when `stop` is set (Ctrl-C, the app's hang-up): what a wait for the other side
/// races against, so no wait outlasts the user's patience.
async fn hung_up(stop: &AtomicBool) {
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Calls `addr` with `code` and runs the call.
pub async fn dial(
    side: &Side,
    code: &PairingCode,
    addr: SocketAddr,
    epoch: Option<Instant>,
    stop: Option<Arc<AtomicBool>>,
) -> Result<CallReport> {
    let (io, mut opts) = io(side)?;
    opts.epoch = epoch.unwrap_or(opts.epoch);
    opts.stop = stop.unwrap_or(opts.stop);
    let cancelled = format!("hung up while calling {addr}");
    paired_call(link::connect(code, addr, &side.link), &cancelled, io, opts).await
}

/// Two headless calls on 127.0.0.1 in this process, `a` listening and `b` calling, on one
/// clock (so the report's timings join across the two).
pub fn pair_on_loopback(a: &Side, b: &Side) -> Result<(CallReport, CallReport)> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let epoch = Instant::now();
    rt.block_on(async {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let a2 = a.clone();
        let listener = tokio::spawn(async move {
            listen(
                &a2,
                "127.0.0.1:0".parse()?,
                Some(epoch),
                None,
                move |addr, code| {
                    let _ = tx.send((addr, code));
                },
            )
            .await
        });
        let (addr, code) = rx.await.context("the listener did not start")?;
        let rb = dial(b, &code, addr, Some(epoch), None).await;
        let ra = listener.await.context("the listener task")?;
        Ok((ra?, rb?))
    })
}

/// Per-stage latency of frames sent by `tx` and shown by `rx` (same clock): the stages'
/// median and 95th percentile, ms.
pub fn latency_stages(tx: &CallReport, rx: &CallReport) -> Vec<(&'static str, f64, f64)> {
    let by_seq: std::collections::HashMap<u64, &call::SendTimes> =
        tx.send_times.iter().map(|t| (t.seq, t)).collect();
    let mut st: [Vec<f64>; 9] = Default::default();
    for r in &rx.recv_times {
        let Some(s) = by_seq.get(&r.seq) else {
            continue;
        };
        let d = |a: u64, b: u64| b.saturating_sub(a) as f64 / 1e3;
        st[0].push(d(s.capture, s.picked));
        st[1].push(d(s.picked, s.analysed));
        st[2].push(d(s.analysed, s.encoded));
        st[3].push(d(s.encoded, s.sent));
        st[4].push(d(s.sent, r.arrived));
        st[5].push(d(r.arrived, r.played));
        st[6].push(d(r.played, r.decoded));
        st[7].push(d(r.decoded, r.shown));
        st[8].push(d(s.capture, r.shown));
    }
    let names = [
        "capture (queue)",
        "analysis",
        "encode",
        "to network",
        "network",
        "jitter buffer",
        "decode + render",
        "display",
        "glass to glass",
    ];
    names
        .iter()
        .zip(st.iter_mut())
        .map(|(n, v)| {
            v.sort_by(f64::total_cmp);
            let q = |p: f64| {
                if v.is_empty() {
                    f64::NAN
                } else {
                    v[((v.len() - 1) as f64 * p).round() as usize]
                }
            };
            (*n, q(0.5), q(0.95))
        })
        .collect()
}
