//! This side's face on its way out: capture → the frame pipeline's `Sender` on one thread (or
//! a coded stream replayed at its own pace), handing frame packets to the network without ever
//! waiting on it: a frame the network side cannot take is dropped and counted.

use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use crossbeam_channel as cb;
use tokio::sync::mpsc;

use super::call::CallOptions;
use super::report::{us, SendTimes};
use crate::analysis::overlay::Seen;
use crate::capture::{spawn_capture, FrameSource, SourceInfo};
use crate::codec::fcv::Stream;
use crate::gpu::kernels::Kernels;
use crate::model::FaceModel;
use crate::pipeline::sender::{Sender, Step};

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
        /// The stream's own frame rate (its setup's), and the period it is sent at.
        fps: f64,
        period: Duration,
        looped: bool,
    },
}

pub(super) enum Outgoing {
    Setup(Vec<u8>),
    Frame {
        index: u64,
        packet: Vec<u8>,
        times: SendTimes,
    },
    /// The local pipeline stopped; `Err` says why when it failed.
    End(Result<(), String>),
}

#[derive(Default)]
pub(super) struct SenderCounters {
    pub(super) training: AtomicU64,
    pub(super) waiting: AtomicU64,
    pub(super) queue_full: AtomicU64,
    pub(super) capture_dropped: AtomicU64,
    pub(super) rate_skipped: AtomicU64,
    pub(super) media_bytes: AtomicU64,
    /// Face frames the coder has to train on so far, and the last frame's analysis and
    /// coding times (µs): the app's live figures.
    pub(super) faces: AtomicU64,
    pub(super) analysis_us: AtomicU64,
    pub(super) encode_us: AtomicU64,
}

/// What a sending pipeline shares with the network side: the queue of packets, the rate the
/// network asks for, whether the peer can decode yet, and the counters.
pub(super) struct ToNet {
    pub(super) tx: mpsc::Sender<Outgoing>,
    pub(super) rate: Arc<AtomicU32>,
    /// Code every n-th captured frame (the rate control's lower frame rate).
    pub(super) step: Arc<AtomicU32>,
    pub(super) go: Arc<AtomicBool>,
    /// The highest of this side's setup generations the peer decoded, + 1 (0: none yet).
    pub(super) peer_generation: Arc<AtomicU32>,
    /// The path may be narrow (`CallState::narrow_path`; true until the network side knows).
    pub(super) narrow: Arc<AtomicBool>,
    pub(super) counters: Arc<SenderCounters>,
}

impl ToNet {
    /// Gives a frame packet to the network side without waiting: a full queue drops it
    /// (counted). False once the network side is gone.
    fn hand_over(&self, index: u64, packet: Vec<u8>, times: SendTimes) -> bool {
        self.counters
            .media_bytes
            .fetch_add(packet.len() as u64, Ordering::Relaxed);
        match self.tx.try_send(Outgoing::Frame {
            index,
            packet,
            times,
        }) {
            Ok(()) => true,
            Err(mpsc::error::TrySendError::Full(_)) => {
                self.counters.queue_full.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(mpsc::error::TrySendError::Closed(_)) => false,
        }
    }

    fn go(&self) -> bool {
        self.go.load(Ordering::Relaxed)
    }
}

/// Capture → analysis → coder, on the calling thread until the source ends or `stop`.
pub(super) fn sender_pipeline(
    source: Box<dyn FrameSource>,
    info: SourceInfo,
    k: Box<dyn Kernels>,
    model: FaceModel,
    opts: &CallOptions,
    net: &ToNet,
) -> Result<()> {
    let counters = &net.counters;
    let paced = source.info().clone();
    let period = Duration::from_secs_f64(paced.fps_den.max(1) as f64 / paced.fps_num.max(1) as f64);
    let cap = spawn_capture(source, 2, true);
    let dropped = cap.dropped_counter();
    let mut sender = Sender::new(
        k.as_ref(),
        &info,
        model,
        opts.train_frames,
        opts.encoder.clone(),
    )?;
    if opts.progressive {
        sender = sender.progressive();
    }
    let mut first: Option<(Instant, u64)> = None;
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
        let step = net.step.load(Ordering::Relaxed).max(1) as u64;
        if step > 1 && net.go() && rel % step != 0 {
            // A narrow path: fewer frames (the receiver holds the picture in between).
            counters.rate_skipped.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        sender.set_kbps(f32::from_bits(net.rate.load(Ordering::Relaxed)));
        if let Some(g) = net.peer_generation.load(Ordering::Relaxed).checked_sub(1) {
            sender.set_peer_generation(g.min(255) as u8);
        }
        sender.set_narrow_path(net.narrow.load(Ordering::Relaxed));
        let out = sender.frame(k.as_ref(), &frame.rgba, net.go())?;
        if let Some(setup) = out.upgrade {
            if net.tx.blocking_send(Outgoing::Setup(setup)).is_err() {
                break Ok(());
            }
        }
        let t = out.times;
        let analysed = picked + ((t.analysis + t.adaptation) * 1e3) as u64;
        counters
            .analysis_us
            .store(analysed.saturating_sub(picked), Ordering::Relaxed);
        counters
            .faces
            .store(sender.faces() as u64, Ordering::Relaxed);
        if let Some(w) = &opts.watch {
            w.show_self(|| Seen {
                index: rel,
                image: Arc::new(
                    image::RgbaImage::from_raw(frame.width, frame.height, frame.rgba.clone())
                        .unwrap_or_default(),
                ),
                marks: sender.marks().clone(),
                mesh: out.mesh.clone(),
            });
        }
        match out.step {
            Step::Training { faces } => {
                counters.training.fetch_add(1, Ordering::Relaxed);
                if !announced && faces == 0 && rel as f64 > 10.0 / period.as_secs_f64() {
                    announced = true;
                    tracing::warn!("no face in view yet: the call starts when one is");
                }
            }
            Step::Setup(setup) => {
                counters.training.fetch_add(1, Ordering::Relaxed);
                if net.tx.blocking_send(Outgoing::Setup(setup)).is_err() {
                    break Ok(());
                }
            }
            Step::Waiting | Step::Viewed => {
                counters.waiting.fetch_add(1, Ordering::Relaxed);
            }
            Step::Packet(packet) => {
                counters
                    .encode_us
                    .store(us(opts.epoch).saturating_sub(analysed), Ordering::Relaxed);
                let times = SendTimes {
                    capture: capture.as_micros() as u64,
                    picked,
                    analysed,
                    encoded: us(opts.epoch),
                    ..Default::default()
                };
                if !net.hand_over(rel, packet, times) {
                    break Ok(());
                }
            }
        }
    };
    counters
        .capture_dropped
        .store(dropped.load(Ordering::Relaxed), Ordering::Relaxed);
    result
}

/// A coded stream sent as if live, paced at `period` from the first frame.
pub(super) fn coded_pipeline(
    stream: Stream,
    period: Duration,
    looped: bool,
    opts: &CallOptions,
    net: &ToNet,
) -> Result<()> {
    if stream.frames.is_empty() {
        anyhow::bail!("the stream has no frames");
    }
    if net.tx.blocking_send(Outgoing::Setup(stream.setup)).is_err() {
        return Ok(());
    }
    // The stream starts from its first frame once the peer can decode it.
    while !net.go() {
        if opts.stop.load(Ordering::Relaxed) || net.tx.is_closed() {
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
        if !net.hand_over(i, packet, times) {
            break;
        }
    }
    Ok(())
}

/// The sending pipeline on a thread of its own: a live source analysed and coded, or a coded
/// stream replayed; its end (and why it failed) goes to the network side last.
pub(super) fn spawn_sender(
    name: &str,
    media: Media,
    opts: std::sync::Arc<super::call::CallOptions>,
    net: ToNet,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            let r = match media {
                Media::Live {
                    source,
                    codec_info,
                    kernels,
                    model,
                } => sender_pipeline(source, codec_info, kernels, *model, &opts, &net),
                Media::Coded {
                    stream,
                    period,
                    looped,
                    ..
                } => coded_pipeline(stream, period, looped, &opts, &net),
            };
            let _ = net
                .tx
                .blocking_send(Outgoing::End(r.map_err(|e| format!("{e:#}"))));
        })
}
