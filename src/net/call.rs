//! One side of a call: its own face captured, analysed and coded on one thread, the other
//! person's frames decoded and shown on another, and the network in between on tokio. The
//! threads hand over through bounded channels that never block the producer: a frame the
//! network side cannot take is dropped and counted, never queued behind.
//!
//! Order of events: both sides train their coder on their first face frames (the enrolment of
//! the call), send the setup on a reliable stream and their frame pacing on the control
//! stream; each starts sending frames once the other says it decoded the setup (`Ready`), so
//! no frame ever waits on a setup. Either side hanging up sends `Bye` with its frame count:
//! the other stops its own sending, plays out what is still on the way, conceals the tail
//! that never came, and says `Bye` back.

use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use bytes::Bytes;
use crossbeam_channel as cb;
use image::RgbaImage;
use tokio::sync::mpsc;

use super::control::Control;
use super::jitter::{JitterBuffer, JitterConfig, Playout};
use super::link::{read_control, write_control, Session, CLOSE_BYE};
use super::media::{self, Body, Reassembler};
use super::rate::{PathSample, RateControl};
use crate::capture::{spawn_capture, FrameSource, SourceInfo, Y4mWriter};
use crate::codec::decoder::Decoder;
use crate::codec::encoder::{prepare, EncoderConfig, FrameCoder, Tracker};
use crate::codec::fcv::Stream;
use crate::codec::packet::{frame_bits, frame_from_bits, open_setup};
use crate::codec::setup::Setup;
use crate::gpu::kernels::Kernels;
use crate::model::FaceModel;
use crate::render::MeshRenderer;

/// Where the other person's frames go: a window, a recording, a test's buffer.
pub trait Screen: Send {
    /// The other side's setup arrived (frame size and rate).
    fn start(&mut self, _setup: &Setup) -> Result<()> {
        Ok(())
    }
    fn show(&mut self, img: &RgbaImage, shown: Shown) -> Result<()>;
    fn finish(&mut self) -> Result<()> {
        Ok(())
    }
}

#[derive(Clone, Copy, Debug)]
pub struct Shown {
    /// The peer's capture index of this frame (counted from its first sent frame).
    pub index: u64,
    /// Lost or damaged: the last good picture held.
    pub concealed: bool,
    /// A frame the peer's pipeline skipped (too slow): the last picture held.
    pub skipped: bool,
}

/// Records every frame shown, one per capture index of the peer from its first sent frame
/// (held frames included), so the recording lines up with the peer's input.
pub struct Recorder {
    path: std::path::PathBuf,
    out: Option<Y4mWriter>,
    pub frames: u64,
}

impl Recorder {
    pub fn new(path: impl Into<std::path::PathBuf>) -> Self {
        Self {
            path: path.into(),
            out: None,
            frames: 0,
        }
    }
}

impl Screen for Recorder {
    fn start(&mut self, s: &Setup) -> Result<()> {
        if self.out.is_none() {
            self.out = Some(Y4mWriter::create(
                &self.path, s.width, s.height, s.fps_num, s.fps_den,
            )?);
        }
        Ok(())
    }

    fn show(&mut self, img: &RgbaImage, _: Shown) -> Result<()> {
        let out = self
            .out
            .as_mut()
            .ok_or_else(|| anyhow!("a frame before the setup"))?;
        out.write_frame(&crate::capture::Frame {
            width: img.width(),
            height: img.height(),
            pts: self.frames,
            rgba: img.as_raw().clone(),
        })?;
        self.frames += 1;
        Ok(())
    }

    fn finish(&mut self) -> Result<()> {
        match self.out.take() {
            Some(o) => Ok(o.finish()?),
            None => Ok(()),
        }
    }
}

pub struct CallOptions {
    pub encoder: EncoderConfig,
    /// Face frames analysed for the bases before the setup goes out.
    pub train_frames: usize,
    /// Hang up after this many captured frames (None: when the source ends or on `stop`).
    pub max_frames: Option<u64>,
    /// The clock every timestamp of the report counts from (share it between two sides in
    /// one process to join their timings).
    pub epoch: Instant,
    /// Set to hang up (Ctrl-C, the UI's button).
    pub stop: Arc<AtomicBool>,
    /// Frames a datagram may carry (1: each frame on its own, the lowest latency).
    pub bundle: usize,
}

/// The pipelines' ends: the camera (or a replayed clip) and the GPU work of each direction.
pub struct CallIo {
    pub media: Media,
    pub decode_kernels: Box<dyn Kernels>,
    pub renderer: Option<Arc<MeshRenderer>>,
    pub screen: Box<dyn Screen>,
}

/// What this side sends.
pub enum Media {
    /// A camera (or a clip played as one), analysed and coded live.
    Live {
        source: Box<dyn FrameSource>,
        /// The frame size and rate the coder codes at (a replayed clip's own rate even when
        /// it is paced slower).
        codec_info: SourceInfo,
        kernels: Box<dyn Kernels>,
        /// The face model the sender adapts (the person's own, or the generic one).
        model: Box<FaceModel>,
    },
    /// A stream `encode` made, sent at `period` a frame: the network and the receiver at the
    /// clip's own pace on a machine too slow to analyse live (the coder is not in the loop,
    /// so the rate does not adapt).
    Coded {
        stream: Stream,
        period: Duration,
        looped: bool,
    },
}

/// Per sent frame, µs from the epoch.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct SendTimes {
    pub seq: u64,
    pub capture: u64,
    pub picked: u64,
    pub analysed: u64,
    pub encoded: u64,
    pub sent: u64,
}

/// Per frame shown, µs from the epoch.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct RecvTimes {
    pub seq: u64,
    pub arrived: u64,
    pub played: u64,
    pub decoded: u64,
    pub shown: u64,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct QuicFrames {
    pub datagram: u64,
    pub ack: u64,
    pub stream: u64,
    pub ping: u64,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct CallReport {
    pub sent_frames: u64,
    pub received_frames: u64,
    pub concealed_frames: u64,
    /// Frame packets sent, kbit/s over the media phase.
    pub kbps_media: f64,
    /// UDP bytes quinn sent over the media phase (after the setup was through), kbit/s.
    pub kbps_wire: f64,
    pub rtt_ms: f64,
    /// Share of the peer's frames lost or damaged on the way.
    pub loss: f64,
    /// The same rates per second of the clip's own time (differ when replayed slower; the
    /// wire's is then an upper bound: acknowledgements a slow pace cannot piggyback).
    pub kbps_media_clip: f64,
    pub kbps_wire_clip: f64,
    /// Frames captured but not coded: the training frames, and those the pipeline was too
    /// slow for (dropped by the capture queue or by a full network queue).
    pub training_frames: u64,
    /// Frames captured after the setup went out, before the peer could decode them.
    pub waiting_frames: u64,
    /// The peer's capture index of the first frame shown (a recording's first frame).
    pub first_index: u64,
    pub skipped_capture: u64,
    pub skipped_network_queue: u64,
    /// Datagrams quinn's send buffer dropped (oldest first).
    pub send_drops: u64,
    /// Held frames in the recording for frames the peer skipped.
    pub peer_skipped: u64,
    pub late_frames: u64,
    pub damaged_frames: u64,
    pub setup_bytes_sent: u64,
    pub setup_bytes_received: u64,
    pub wire_bytes_total: u64,
    /// UDP datagrams quinn sent over the media phase, and frames of the whole call by kind:
    /// where QUIC's overhead goes.
    pub wire_datagrams: u64,
    pub quic_frames: QuicFrames,
    pub target_kbps: f64,
    pub jitter_delay_ms: f64,
    /// What the peer reported of our frames: (played, lost, late).
    pub peer_view: (u64, u64, u64),
    pub seconds: f64,
    /// How the call ended, in words.
    pub ended: String,
    #[serde(skip)]
    pub send_times: Vec<SendTimes>,
    #[serde(skip)]
    pub recv_times: Vec<RecvTimes>,
}

impl CallReport {
    /// The contract's JSON stats line.
    pub fn json_line(&self) -> String {
        let mut v = serde_json::to_value(self).unwrap_or_default();
        if let Some(o) = v.as_object_mut() {
            for k in [
                "kbps_media",
                "kbps_wire",
                "rtt_ms",
                "kbps_media_clip",
                "kbps_wire_clip",
                "target_kbps",
                "jitter_delay_ms",
            ] {
                if let Some(x) = o.get(k).and_then(|x| x.as_f64()) {
                    o.insert(k.into(), serde_json::json!((x * 100.0).round() / 100.0));
                }
            }
            if let Some(x) = o.get("loss").and_then(|x| x.as_f64()) {
                o.insert(
                    "loss".into(),
                    serde_json::json!((x * 10000.0).round() / 10000.0),
                );
            }
        }
        v.to_string()
    }
}

enum Outgoing {
    Setup(Vec<u8>),
    Frame {
        index: u64,
        packet: Vec<u8>,
        times: SendTimes,
    },
    /// The local pipeline stopped; `Err` says why when it failed.
    End(Result<(), String>),
}

enum Inbound {
    Setup(Vec<u8>),
    Play {
        seq: u64,
        index: Option<u64>,
        packet: Option<Vec<u8>>,
        arrived: u64,
        played: u64,
    },
    End,
}

enum FromScreen {
    Ready,
    Refresh,
}

#[derive(Default)]
struct SenderCounters {
    training: AtomicU64,
    waiting: AtomicU64,
    queue_full: AtomicU64,
    capture_dropped: AtomicU64,
    media_bytes: AtomicU64,
}

fn us(epoch: Instant) -> u64 {
    epoch.elapsed().as_micros() as u64
}

/// Capture → analysis → coder, on the calling thread until the source ends or `stop`.
#[allow(clippy::too_many_arguments)]
fn sender_pipeline(
    source: Box<dyn FrameSource>,
    info: SourceInfo,
    k: Box<dyn Kernels>,
    opts: &CallOptions,
    model: FaceModel,
    to_net: mpsc::Sender<Outgoing>,
    (rate, go): (Arc<AtomicU32>, Arc<AtomicBool>),
    counters: Arc<SenderCounters>,
) -> Result<()> {
    let paced = source.info().clone();
    let period = Duration::from_secs_f64(paced.fps_den.max(1) as f64 / paced.fps_num.max(1) as f64);
    let cap = spawn_capture(source, 2, true);
    let dropped = cap.dropped_counter();
    let mut tracker = Tracker::new(k.as_ref(), &info, model)?;
    let mut coder: Option<FrameCoder> = None;
    let mut first: Option<(Instant, u64)> = None;
    let mut coded = 0usize;
    let mut announced = false;
    let result = loop {
        if opts.stop.load(Ordering::Relaxed) {
            break Ok(());
        }
        let frame = match cap.frames.recv_timeout(Duration::from_millis(100)) {
            Ok(Ok(f)) => f,
            Ok(Err(e)) => break Err(anyhow!("camera: {e}")),
            Err(cb::RecvTimeoutError::Timeout) => continue,
            Err(cb::RecvTimeoutError::Disconnected) => break Ok(()),
        };
        let picked = us(opts.epoch);
        let (t0, pts0) = *first.get_or_insert((Instant::now(), frame.pts));
        let rel = frame.pts.saturating_sub(pts0);
        if opts.max_frames.is_some_and(|m| rel >= m) {
            break Ok(());
        }
        let capture = (t0 + period * rel as u32).saturating_duration_since(opts.epoch);
        let mesh = tracker.track(k.as_ref(), &frame.rgba)?;
        let analysed = us(opts.epoch);
        let c = match coder.as_mut() {
            Some(c) => c,
            None => {
                counters.training.fetch_add(1, Ordering::Relaxed);
                if tracker.kept_faces() < opts.train_frames {
                    if !announced
                        && tracker.kept_faces() == 0
                        && rel as f64 > 10.0 / period.as_secs_f64()
                    {
                        announced = true;
                        tracing::warn!("no face in view yet: the call starts when one is");
                    }
                    continue;
                }
                let an = tracker.take_analysis()?;
                let c = prepare(k.as_ref(), &an, &opts.encoder)?;
                if to_net
                    .blocking_send(Outgoing::Setup(c.setup_packet.clone()))
                    .is_err()
                {
                    break Ok(());
                }
                coder = Some(c);
                continue;
            }
        };
        if !go.load(Ordering::Relaxed) {
            counters.waiting.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        let target = f32::from_bits(rate.load(Ordering::Relaxed));
        if (target - c.kbps()).abs() > 0.05 {
            c.set_kbps(target);
        }
        let packet = c.code(k.as_ref(), coded, &frame.rgba, mesh.as_deref())?;
        coded += 1;
        let times = SendTimes {
            capture: capture.as_micros() as u64,
            picked,
            analysed,
            encoded: us(opts.epoch),
            ..Default::default()
        };
        counters
            .media_bytes
            .fetch_add(packet.len() as u64, Ordering::Relaxed);
        match to_net.try_send(Outgoing::Frame {
            index: rel,
            packet,
            times,
        }) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => {
                counters.queue_full.fetch_add(1, Ordering::Relaxed);
            }
            Err(mpsc::error::TrySendError::Closed(_)) => break Ok(()),
        }
    };
    counters
        .capture_dropped
        .store(dropped.load(Ordering::Relaxed), Ordering::Relaxed);
    result
}

/// A coded stream sent as if live, paced at `period` from the first frame.
fn coded_pipeline(
    stream: Stream,
    period: Duration,
    looped: bool,
    opts: &CallOptions,
    to_net: mpsc::Sender<Outgoing>,
    go: Arc<AtomicBool>,
    counters: Arc<SenderCounters>,
) -> Result<()> {
    if stream.frames.is_empty() {
        anyhow::bail!("the stream has no frames");
    }
    if to_net.blocking_send(Outgoing::Setup(stream.setup)).is_err() {
        return Ok(());
    }
    // The stream starts from its first frame once the peer can decode it.
    while !go.load(Ordering::Relaxed) {
        if opts.stop.load(Ordering::Relaxed) || to_net.is_closed() {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let start = Instant::now();
    let n = stream.frames.len() as u64;
    for i in 0u64.. {
        if opts.stop.load(Ordering::Relaxed)
            || opts.max_frames.is_some_and(|m| i >= m)
            || (!looped && i >= n)
        {
            break;
        }
        let due = start + period * i as u32;
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let packet = stream.frames[(i % n) as usize].clone();
        let at = due.saturating_duration_since(opts.epoch).as_micros() as u64;
        let times = SendTimes {
            capture: at,
            picked: at,
            analysed: at,
            encoded: us(opts.epoch),
            ..Default::default()
        };
        counters
            .media_bytes
            .fetch_add(packet.len() as u64, Ordering::Relaxed);
        match to_net.try_send(Outgoing::Frame {
            index: i,
            packet,
            times,
        }) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => {
                counters.queue_full.fetch_add(1, Ordering::Relaxed);
            }
            Err(mpsc::error::TrySendError::Closed(_)) => break,
        }
    }
    Ok(())
}

#[derive(Default)]
struct ScreenCounters {
    first_index: AtomicU64,
    received: AtomicU64,
    concealed: AtomicU64,
    damaged: AtomicU64,
    skipped: AtomicU64,
}

/// Decode → screen, on the calling thread until `End`.
fn receiver_pipeline(
    rx: cb::Receiver<Inbound>,
    k: Box<dyn Kernels>,
    renderer: Option<Arc<MeshRenderer>>,
    mut screen: Box<dyn Screen>,
    to_net: mpsc::UnboundedSender<FromScreen>,
    epoch: Instant,
    counters: Arc<ScreenCounters>,
) -> Result<Vec<RecvTimes>> {
    let mut dec: Option<Decoder> = None;
    let mut last_index: Option<u64> = None;
    let mut times = Vec::new();
    let mut bad_run = 0u32;
    while let Ok(m) = rx.recv() {
        match m {
            Inbound::Setup(bytes) => match Decoder::new(&bytes, renderer.clone()) {
                Ok(d) => {
                    screen.start(&d.setup)?;
                    dec = Some(d);
                    let _ = to_net.send(FromScreen::Ready);
                }
                Err(e) => {
                    tracing::warn!("the other side's setup does not decode: {e}; asking again");
                    let _ = to_net.send(FromScreen::Refresh);
                }
            },
            Inbound::Play {
                seq,
                index,
                packet,
                arrived,
                played,
            } => {
                let Some(d) = dec.as_mut() else {
                    continue;
                };
                let index = index.unwrap_or_else(|| last_index.map_or(0, |l| l + 1));
                if let Some(l) = last_index {
                    if index <= l {
                        // Only possible after guessing a lost frame's index: keep the count.
                        continue;
                    }
                    for i in l + 1..index {
                        counters.skipped.fetch_add(1, Ordering::Relaxed);
                        screen.show(
                            &d.hold(),
                            Shown {
                                index: i,
                                concealed: false,
                                skipped: true,
                            },
                        )?;
                    }
                }
                if last_index.is_none() {
                    counters.first_index.store(index, Ordering::Relaxed);
                }
                last_index = Some(index);
                let (img, concealed) = match packet.map(|p| d.frame(k.as_ref(), &p)) {
                    Some(Ok((_, img))) => {
                        bad_run = 0;
                        (img, false)
                    }
                    Some(Err(e)) => {
                        counters.damaged.fetch_add(1, Ordering::Relaxed);
                        bad_run += 1;
                        if bad_run == 25 {
                            tracing::warn!("25 frames in a row do not decode ({e}); asking for the setup again");
                            let _ = to_net.send(FromScreen::Refresh);
                        }
                        (d.hold(), true)
                    }
                    None => (d.hold(), true),
                };
                let decoded = us(epoch);
                if concealed {
                    counters.concealed.fetch_add(1, Ordering::Relaxed);
                } else {
                    counters.received.fetch_add(1, Ordering::Relaxed);
                }
                screen.show(
                    &img,
                    Shown {
                        index,
                        concealed,
                        skipped: false,
                    },
                )?;
                if !concealed && times.len() < 1_000_000 {
                    times.push(RecvTimes {
                        seq,
                        arrived,
                        played,
                        decoded,
                        shown: us(epoch),
                    });
                }
            }
            Inbound::End => break,
        }
    }
    screen.finish()?;
    Ok(times)
}

/// Runs the call on a paired session until either side hangs up or the link dies.
pub async fn run(session: Session, io: CallIo, opts: CallOptions) -> Result<CallReport> {
    let epoch = opts.epoch;
    let Session {
        endpoint,
        conn,
        mut ctl_send,
        mut ctl_recv,
        ..
    } = session;
    let user_kbps = opts.encoder.kbps;
    let rate = Arc::new(AtomicU32::new(user_kbps.to_bits()));
    // Set when the peer can decode our frames: nothing is coded for nobody before.
    let go = Arc::new(AtomicBool::new(false));
    let mut rc = RateControl::new(user_kbps);
    let CallIo {
        media,
        decode_kernels,
        renderer,
        screen,
    } = io;
    let (clip_fps, pace_us) = match &media {
        Media::Live {
            source, codec_info, ..
        } => {
            let i = source.info();
            (
                codec_info.fps_num.max(1) as f64 / codec_info.fps_den.max(1) as f64,
                (1e6 * i.fps_den.max(1) as f64 / i.fps_num.max(1) as f64).round() as u32,
            )
        }
        Media::Coded { stream, period, .. } => {
            let fps = open_setup(&stream.setup)
                .and_then(|b| Setup::from_bytes(&b))
                .map(|s| s.fps())
                .context("the stream's setup")?;
            (fps, period.as_micros().clamp(1000, u32::MAX as u128) as u32)
        }
    };
    // A frame waits up to a little over a frame period for a second one to share its
    // datagram, but never more than 50 ms: where frames come slower than that, bundling would
    // only add latency, so they go out alone.
    let bundle_wait = Duration::from_micros(pace_us as u64 * 11 / 10);
    let bundle = if bundle_wait <= Duration::from_millis(50) {
        opts.bundle.clamp(1, media::MAX_BUNDLE)
    } else {
        1
    };

    // The two pipelines on their own threads.
    let (out_tx, mut out_rx) = mpsc::channel::<Outgoing>(8);
    let send_counters = Arc::new(SenderCounters::default());
    let opts = Arc::new(opts);
    let sender = {
        let (rate, counters, opts, tx, go) = (
            rate.clone(),
            send_counters.clone(),
            opts.clone(),
            out_tx.clone(),
            go.clone(),
        );
        std::thread::Builder::new()
            .name("call-send".into())
            .spawn(move || {
                let r = match media {
                    Media::Live {
                        source,
                        codec_info,
                        kernels,
                        model,
                    } => sender_pipeline(
                        source,
                        codec_info,
                        kernels,
                        &opts,
                        *model,
                        tx.clone(),
                        (rate, go),
                        counters,
                    ),
                    Media::Coded {
                        stream,
                        period,
                        looped,
                    } => coded_pipeline(stream, period, looped, &opts, tx.clone(), go, counters),
                };
                let _ = tx.blocking_send(Outgoing::End(r.map_err(|e| format!("{e:#}"))));
            })?
    };
    drop(out_tx);
    let (in_tx, in_rx) = cb::bounded::<Inbound>(64);
    let (scr_tx, mut scr_rx) = mpsc::unbounded_channel::<FromScreen>();
    let screen_counters = Arc::new(ScreenCounters::default());
    let receiver = {
        let counters = screen_counters.clone();
        std::thread::Builder::new()
            .name("call-recv".into())
            .spawn(move || {
                receiver_pipeline(
                    in_rx,
                    decode_kernels,
                    renderer,
                    screen,
                    scr_tx,
                    epoch,
                    counters,
                )
            })?
    };

    // The network side.
    let (dg_tx, mut dg_rx) = mpsc::channel::<(Bytes, u64)>(256);
    let reader = {
        let conn = conn.clone();
        tokio::spawn(async move {
            while let Ok(d) = conn.read_datagram().await {
                if dg_tx.try_send((d, us(epoch))).is_err() {
                    // The network loop is behind: drop, as the network would.
                }
            }
        })
    };
    let (setup_tx, mut setup_rx) = mpsc::channel::<Vec<u8>>(2);
    let setups = {
        let conn = conn.clone();
        tokio::spawn(async move {
            while let Ok(mut s) = conn.accept_uni().await {
                match s.read_to_end(8 << 20).await {
                    Ok(b) => {
                        if setup_tx.send(b).await.is_err() {
                            break;
                        }
                    }
                    Err(e) => tracing::warn!("setup stream: {e}"),
                }
            }
        })
    };
    let (ctl_tx, mut ctl_rx) = mpsc::channel::<Result<Control>>(16);
    let controls = tokio::spawn(async move {
        loop {
            let m = read_control(&mut ctl_recv).await;
            let end = !matches!(m, Ok(Some(_)));
            if ctl_tx
                .send(m.and_then(|m| m.ok_or_else(|| anyhow!("control stream ended"))))
                .await
                .is_err()
                || end
            {
                break;
            }
        }
    });

    let mut report = CallReport::default();
    let mut jitter: Option<JitterBuffer> = None;
    let mut peer_period_us: Option<u32> = None;
    let mut reasm = Reassembler::default();
    let mut seq_hi = 0u64;
    let mut got_any = false;
    let mut index_hi = 0u64;
    let mut my_setup: Option<Vec<u8>> = None;
    let mut peer_ready = false;
    // The media phase starts when both setups are through: (when, UDP bytes and datagrams
    // sent until then, frames sent until then).
    let mut ready_at: Option<(Instant, u64, u64, u64)> = None;
    let mut my_ready = false;
    let mut sent = 0u64;
    let mut send_times: Vec<SendTimes> = Vec::new();
    let mut local_done = false;
    let mut bye_sent = false;
    let mut peer_bye: Option<(u64, Instant)> = None;
    let mut peer_done = false;
    let mut local_error: Option<String> = None;
    let ended;
    let mut first_sent: Option<Instant> = None;
    let mut pending: Vec<(u64, Vec<u8>, SendTimes)> = Vec::new();
    let mut pending_since = Instant::now();
    let mut last_sent = Instant::now();
    let mut tick = tokio::time::interval(Duration::from_millis(5));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last_rate = Instant::now();
    let mut last_report = Instant::now();
    let started = Instant::now();
    let mut local_bye_at: Option<Instant> = None;
    let play = |p: Playout, arrived: u64, played: u64| -> Inbound {
        match p {
            Playout::Frame { seq, index, packet } => Inbound::Play {
                seq,
                index: Some(index),
                packet: Some(packet),
                arrived,
                played,
            },
            Playout::Lost { seq } => Inbound::Play {
                seq,
                index: None,
                packet: None,
                arrived,
                played,
            },
        }
    };
    let mut arrivals: std::collections::HashMap<u64, u64> = Default::default();
    let mut closed_reason: Option<String> = None;

    loop {
        if local_done && !bye_sent {
            bye_sent = true;
            local_bye_at = Some(Instant::now());
            let _ = write_control(&mut ctl_send, &Control::Bye { sent }).await;
        }
        if bye_sent && peer_done {
            ended = match (&local_error, peer_bye.is_some()) {
                (Some(e), _) => format!("this side failed: {e}"),
                (None, true)
                    if local_bye_at.is_some_and(|t| peer_bye.is_some_and(|(_, p)| p < t)) =>
                {
                    "the other side hung up".into()
                }
                _ => "hung up".into(),
            };
            break;
        }
        if let Some(r) = &closed_reason {
            ended = format!("the link dropped: {r}");
            break;
        }
        if local_bye_at.is_some_and(|t| t.elapsed() > Duration::from_secs(15)) {
            ended = "the other side did not answer the hang-up".into();
            break;
        }
        tokio::select! {
            m = out_rx.recv(), if !local_done => match m {
                Some(Outgoing::Setup(bytes)) => {
                    report.setup_bytes_sent = bytes.len() as u64;
                    my_setup = Some(bytes.clone());
                    let _ = write_control(&mut ctl_send, &Control::Pace { period_us: pace_us }).await;
                    spawn_setup(conn.clone(), bytes);
                }
                Some(Outgoing::Frame { index, packet, times }) => {
                    if !peer_ready {
                        send_counters.queue_full.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                    match frame_bits(&packet) {
                        Ok(bits) => {
                            if pending.is_empty() {
                                pending_since = Instant::now();
                            }
                            pending.push((index, bits.to_vec(), times));
                        }
                        Err(e) => tracing::warn!("frame not sent: {e}"),
                    }
                    if pending.len() >= bundle {
                        sent += flush(&conn, &mut pending, sent, epoch, &mut report, &mut send_times);
                    }
                    first_sent.get_or_insert_with(Instant::now);
                    last_sent = Instant::now();
                }
                Some(Outgoing::End(r)) => {
                    sent += flush(&conn, &mut pending, sent, epoch, &mut report, &mut send_times);
                    local_done = true;
                    if let Err(e) = r {
                        tracing::error!("{e}");
                        local_error = Some(e);
                    }
                }
                None => {
                    sent += flush(&conn, &mut pending, sent, epoch, &mut report, &mut send_times);
                    local_done = true;
                }
            },
            d = dg_rx.recv() => {
                let Some((d, arrived)) = d else { continue };
                let Some(jb) = jitter.as_mut() else { continue };
                let Ok(p) = media::parse(&d) else {
                    report.damaged_frames += 1;
                    continue;
                };
                let seq = media::extend(seq_hi, p.seq);
                let index = media::extend(index_hi, p.index);
                let frames: Vec<(u64, u64, Vec<u8>)> = match p.body {
                    Body::Whole(b) => vec![(seq, index, b.to_vec())],
                    Body::Part { part, count, bytes } => reasm
                        .add(seq, index, part, count, bytes)
                        .map(|f| vec![(seq, index, f)])
                        .unwrap_or_default(),
                    Body::Bundle(items) => items
                        .into_iter()
                        .enumerate()
                        .map(|(k, (off, b))| (seq + k as u64, index + off, b.to_vec()))
                        .collect(),
                };
                for (seq, index, bits) in frames {
                    seq_hi = seq_hi.max(seq);
                    index_hi = index_hi.max(index);
                    got_any = true;
                    // The codec's own framing back on (QUIC vouched for the bytes).
                    let packet = frame_from_bits(seq as u8, &bits);
                    if arrivals.len() < 4096 {
                        arrivals.insert(seq, arrived);
                    }
                    jb.push(arrived, seq, index, packet);
                }
            }
            s = setup_rx.recv() => {
                let Some(bytes) = s else { continue };
                let fps = open_setup(&bytes).and_then(|b| Setup::from_bytes(&b)).map(|s| s.fps());
                match fps {
                    Ok(fps) => {
                        report.setup_bytes_received = bytes.len() as u64;
                        let period = peer_period_us.map_or(1e6 / fps, |p| p as f64);
                        if jitter.is_none() {
                            jitter = Some(JitterBuffer::new(JitterConfig::for_fps(1e6 / period)));
                        }
                        let _ = in_tx.send(Inbound::Setup(bytes));
                    }
                    Err(e) => {
                        tracing::warn!("the other side's setup is unreadable: {e}; asking again");
                        let _ = write_control(&mut ctl_send, &Control::Refresh).await;
                    }
                }
            }
            c = ctl_rx.recv() => match c {
                Some(Ok(Control::Ready)) => {
                    peer_ready = true;
                    go.store(true, Ordering::Relaxed);
                }
                Some(Ok(Control::Pace { period_us })) => peer_period_us = Some(period_us.clamp(1_000, 10_000_000)),
                Some(Ok(Control::Refresh)) => {
                    if let Some(s) = &my_setup {
                        spawn_setup(conn.clone(), s.clone());
                    }
                }
                Some(Ok(Control::Report { played, lost, late, .. })) => report.peer_view = (played, lost, late),
                Some(Ok(Control::Bye { sent: n })) => {
                    peer_bye = Some((n, Instant::now()));
                    opts.stop.store(true, Ordering::Relaxed);
                }
                Some(Ok(m)) => tracing::warn!("unexpected control message {m:?}"),
                // After the peer's Bye its stream ends; the tick flushes what is on the way.
                Some(Err(e)) if peer_bye.is_none() => {
                    closed_reason = Some(conn.close_reason().map_or_else(|| e.to_string(), |r| r.to_string()));
                }
                Some(Err(_)) => {}
                None => {}
            },
            f = scr_rx.recv() => match f {
                Some(FromScreen::Ready) => {
                    my_ready = true;
                    let _ = write_control(&mut ctl_send, &Control::Ready).await;
                }
                Some(FromScreen::Refresh) => { let _ = write_control(&mut ctl_send, &Control::Refresh).await; }
                None => {}
            },
            _ = tick.tick() => {
                let now = us(epoch);
                if ready_at.is_none() && peer_ready && my_ready {
                    tracing::debug!("QUIC when both setups are through: {:?}", conn.stats());
                    let u = conn.stats().udp_tx;
                    ready_at = Some((Instant::now(), u.bytes, u.datagrams, sent));
                }
                if !pending.is_empty() && pending_since.elapsed() >= bundle_wait {
                    sent += flush(&conn, &mut pending, sent, epoch, &mut report, &mut send_times);
                }
                if let Some(jb) = jitter.as_mut() {
                    for p in jb.poll(now) {
                        let seq = match &p { Playout::Frame { seq, .. } | Playout::Lost { seq } => *seq };
                        let arrived = arrivals.remove(&seq).unwrap_or(now);
                        if in_tx.try_send(play(p, arrived, now)).is_err() {
                            report.late_frames += 1;
                        }
                    }
                    reasm.forget_before(jb.next_seq());
                    if let Some((n, at)) = peer_bye {
                        // What is still on the way gets the play-out delay and half a second.
                        let grace = Duration::from_micros(jb.delay_us()) + Duration::from_millis(500);
                        if !peer_done && (jb.next_seq() >= n || at.elapsed() > grace) {
                            for p in jb.finish(n) {
                                let _ = in_tx.send(play(p, now, now));
                            }
                            peer_done = true;
                        }
                    }
                } else if peer_bye.is_some() {
                    peer_done = true;
                }
                if last_rate.elapsed() >= Duration::from_millis(250) {
                    last_rate = Instant::now();
                    let st = conn.stats();
                    let t = rc.update(now, &PathSample {
                        rtt_us: st.path.rtt.as_micros() as u64,
                        cwnd_bytes: st.path.cwnd,
                        send_drops: report.send_drops,
                    });
                    rate.store(t.to_bits(), Ordering::Relaxed);
                }
                if last_report.elapsed() >= Duration::from_secs(5) {
                    last_report = Instant::now();
                    if let Some(jb) = &jitter {
                        let s = &jb.stats;
                        let _ = write_control(&mut ctl_send, &Control::Report {
                            played: s.played,
                            lost: s.lost,
                            late: s.late,
                            delay_ms: s.delay_ms.min(65_535.0) as u16,
                        }).await;
                    }
                }
                if let Some(r) = conn.close_reason() {
                    // After the peer's Bye its close is the normal end; what is buffered still plays.
                    if peer_bye.is_none() {
                        closed_reason = Some(r.to_string());
                    }
                }
            }
        }
    }

    // Wind down: both pipelines stop; the control stream is finished and, before closing,
    // the peer has read it to the end (our Bye with it), or a second has passed.
    opts.stop.store(true, Ordering::Relaxed);
    if closed_reason.is_none() && ctl_send.finish().is_ok() {
        let _ = tokio::time::timeout(Duration::from_secs(1), ctl_send.stopped()).await;
    }
    // What is still buffered is shown; what never came before the end is concealed.
    if !peer_done {
        if let Some(jb) = jitter.as_mut() {
            let heard = if got_any { seq_hi + 1 } else { 0 };
            let end = peer_bye.map_or(jb.next_seq().max(heard), |(n, _)| n);
            let now = us(epoch);
            for p in jb.finish(end) {
                let _ = in_tx.send(play(p, now, now));
            }
        }
    }
    let _ = in_tx.send(Inbound::End);
    drop(in_tx);
    let st = conn.stats();
    let wall = started.elapsed().as_secs_f64();
    let media_secs = first_sent.map_or(0.0, |f| (last_sent - f).as_secs_f64());
    report.sent_frames = sent;
    report.seconds = wall;
    report.rtt_ms = st.path.rtt.as_secs_f64() * 1e3;
    report.wire_bytes_total = st.udp_tx.bytes;
    report.kbps_media = if media_secs > 0.0 {
        send_counters.media_bytes.load(Ordering::Relaxed) as f64 * 8.0 / media_secs / 1e3
    } else {
        0.0
    };
    if std::env::var_os("FACECALL_DEBUG_QUIC").is_some() {
        eprintln!("END {st:?}");
    }
    report.quic_frames = QuicFrames {
        datagram: st.frame_tx.datagram,
        ack: st.frame_tx.acks,
        stream: st.frame_tx.stream,
        ping: st.frame_tx.ping,
    };
    if let Some((t, b, n, f)) = ready_at {
        report.wire_datagrams = st.udp_tx.datagrams - n;
        if sent > f {
            report.kbps_wire_clip =
                (st.udp_tx.bytes - b) as f64 * 8.0 / ((sent - f) as f64 / clip_fps) / 1e3;
        }
        let secs = t.elapsed().as_secs_f64();
        if secs > 0.0 {
            report.kbps_wire = (st.udp_tx.bytes - b) as f64 * 8.0 / secs / 1e3;
        }
    }
    if sent > 0 {
        report.kbps_media_clip = send_counters.media_bytes.load(Ordering::Relaxed) as f64 * 8.0
            / (sent as f64 / clip_fps)
            / 1e3;
    }
    report.target_kbps = rc.target() as f64;
    if let Some(jb) = &jitter {
        report.jitter_delay_ms = jb.stats.delay_ms;
        report.late_frames += jb.stats.late;
    }
    conn.close(CLOSE_BYE.into(), b"bye");
    reader.abort();
    setups.abort();
    controls.abort();
    let recv_times = tokio::task::spawn_blocking(move || receiver.join())
        .await
        .map_err(|e| anyhow!("{e}"))?
        .map_err(|_| anyhow!("the receiving pipeline panicked"))??;
    let _ = tokio::task::spawn_blocking(move || sender.join()).await;
    let _ = tokio::time::timeout(Duration::from_secs(1), endpoint.wait_idle()).await;
    report.received_frames = screen_counters.received.load(Ordering::Relaxed);
    report.concealed_frames = screen_counters.concealed.load(Ordering::Relaxed);
    report.damaged_frames += screen_counters.damaged.load(Ordering::Relaxed);
    report.peer_skipped = screen_counters.skipped.load(Ordering::Relaxed);
    let shown = report.received_frames + report.concealed_frames;
    report.loss = if shown > 0 {
        report.concealed_frames as f64 / shown as f64
    } else {
        0.0
    };
    report.training_frames = send_counters.training.load(Ordering::Relaxed);
    report.waiting_frames = send_counters.waiting.load(Ordering::Relaxed);
    report.first_index = screen_counters.first_index.load(Ordering::Relaxed);
    report.skipped_capture = send_counters.capture_dropped.load(Ordering::Relaxed);
    report.skipped_network_queue = send_counters.queue_full.load(Ordering::Relaxed);
    report.send_times = send_times;
    report.recv_times = recv_times;
    report.ended = ended;
    Ok(report)
}

fn spawn_setup(conn: quinn::Connection, bytes: Vec<u8>) {
    tokio::spawn(async move {
        let r = async {
            let mut s = conn.open_uni().await?;
            s.write_all(&bytes).await?;
            s.finish()?;
            anyhow::Ok(())
        }
        .await;
        if let Err(e) = r {
            tracing::warn!("sending the setup: {e}");
        }
    });
}

/// Sends the frames waiting for a datagram (two or more as a bundle where they fit), from
/// sequence number `seq` on; returns how many went out.
fn flush(
    conn: &quinn::Connection,
    pending: &mut Vec<(u64, Vec<u8>, SendTimes)>,
    seq: u64,
    epoch: Instant,
    report: &mut CallReport,
    log: &mut Vec<SendTimes>,
) -> u64 {
    if pending.is_empty() {
        return 0;
    }
    let max = conn.max_datagram_size().unwrap_or(0);
    let frames: Vec<(u64, &[u8])> = pending.iter().map(|(i, b, _)| (*i, &b[..])).collect();
    let datagrams: Vec<Vec<u8>> = match media::bundle(seq, &frames, max) {
        Some(d) => vec![d],
        None => pending
            .iter()
            .enumerate()
            .flat_map(|(k, (index, bits, _))| {
                media::packetize(seq + k as u64, *index, bits, max).unwrap_or_else(|e| {
                    tracing::warn!("frame {} not sent: {e}", seq + k as u64);
                    Vec::new()
                })
            })
            .collect(),
    };
    let total: usize = datagrams.iter().map(Vec::len).sum();
    if conn.datagram_send_buffer_space() < total {
        report.send_drops += datagrams.len() as u64;
    }
    for d in datagrams {
        if let Err(e) = conn.send_datagram(Bytes::from(d)) {
            tracing::warn!("datagram: {e}");
            report.send_drops += 1;
        }
    }
    let now = us(epoch);
    let n = pending.len() as u64;
    for (k, (_, _, mut t)) in pending.drain(..).enumerate() {
        t.seq = seq + k as u64;
        t.sent = now;
        if log.len() < 1_000_000 {
            log.push(t);
        }
    }
    n
}
