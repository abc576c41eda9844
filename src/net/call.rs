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

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use bytes::Bytes;
use crossbeam_channel as cb;
use tokio::sync::mpsc;

use super::control::Control;
use super::jitter::{JitterBuffer, JitterConfig, Playout};
use super::link::{read_control, write_control, Session, CLOSE_BYE};
use super::media::{self, Body, Reassembler};
use super::rate::{PathSample, RateControl};
use super::receiver::{receiver_pipeline, FromScreen, Inbound, ScreenCounters};
pub use super::receiver::{Recorder, Screen, Shown};
use super::report::{us, QuicFrames};
pub use super::report::{CallReport, Ending, RecvTimes, SendTimes};
pub use super::sender::Media;
use super::sender::{coded_pipeline, sender_pipeline, Outgoing, SenderCounters, ToNet};
use super::watch::{Phase, Watch};
use crate::codec::encoder::EncoderConfig;
use crate::codec::packet::{frame_bits, frame_from_bits, open_setup};
use crate::codec::setup::Setup;
use crate::gpu::kernels::Kernels;
use crate::render::MeshRenderer;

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
    /// The app's live view of the call and its bitrate slider (None: headless).
    pub watch: Option<Arc<Watch>>,
}

/// The pipelines' ends: the camera (or a replayed clip) and the GPU work of each direction.
pub struct CallIo {
    pub media: Media,
    pub decode_kernels: Box<dyn Kernels>,
    pub renderer: Option<Arc<MeshRenderer>>,
    pub screen: Box<dyn Screen>,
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
        Media::Coded { fps, period, .. } => (
            *fps,
            period.as_micros().clamp(1000, u32::MAX as u128) as u32,
        ),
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
        let net = ToNet {
            tx: out_tx.clone(),
            rate: rate.clone(),
            go: go.clone(),
            counters: send_counters.clone(),
        };
        let opts = opts.clone();
        std::thread::Builder::new()
            .name("call-send".into())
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
    let mut incoming = Incoming::new(in_tx);
    let mut outbox = Outbox::new(conn.clone(), bundle, bundle_wait, epoch);
    let mut my_setup: Option<Vec<u8>> = None;
    // The media phase starts when both setups are through: (when, UDP bytes and datagrams
    // sent until then, frames sent until then).
    let mut ready_at: Option<(Instant, u64, u64, u64)> = None;
    let mut my_ready = false;
    let mut local_done = false;
    let mut bye_sent = false;
    let mut peer_bye: Option<(u64, Instant)> = None;
    let mut peer_done = false;
    let mut local_error: Option<String> = None;
    let ended;
    let mut tick = tokio::time::interval(Duration::from_millis(5));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last_rate = Instant::now();
    let mut last_report = Instant::now();
    let started = Instant::now();
    let mut local_bye_at: Option<Instant> = None;
    // How the link closed under us, if it did (before the peer's Bye).
    let mut closed_reason: Option<Ending> = None;
    let mut peer_queue_ms = 0u32;
    report.lowest_target_kbps = user_kbps as f64;
    let mut user_kbps_now = user_kbps;
    let mut live = LiveSampler::default();

    loop {
        if local_done && !bye_sent {
            bye_sent = true;
            local_bye_at = Some(Instant::now());
            let _ = write_control(&mut ctl_send, &Control::Bye { sent: outbox.sent }).await;
        }
        if bye_sent && peer_done {
            ended = match (&local_error, peer_bye.is_some()) {
                (Some(e), _) => Ending::SideFailed(e.clone()),
                (None, true)
                    if local_bye_at.is_some_and(|t| peer_bye.is_some_and(|(_, p)| p < t)) =>
                {
                    Ending::PeerHungUp
                }
                _ => Ending::HungUp,
            };
            break;
        }
        if let Some(r) = &closed_reason {
            ended = match &local_error {
                Some(e) => Ending::SideFailed(e.clone()),
                None => r.clone(),
            };
            break;
        }
        if local_bye_at.is_some_and(|t| t.elapsed() > Duration::from_secs(15)) {
            ended = match &local_error {
                Some(e) => Ending::SideFailed(e.clone()),
                None => Ending::HangUpUnanswered,
            };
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
                    if go.load(Ordering::Relaxed) {
                        outbox.push(index, &packet, times);
                    } else {
                        send_counters.queue_full.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Some(Outgoing::End(r)) => {
                    outbox.flush();
                    local_done = true;
                    if let Err(e) = r {
                        tracing::error!("{e}");
                        local_error = Some(e);
                    }
                }
                None => {
                    outbox.flush();
                    local_done = true;
                }
            },
            d = dg_rx.recv() => {
                if let Some((d, arrived)) = d {
                    if !incoming.datagram(&d, arrived) {
                        report.damaged_frames += 1;
                    }
                }
            }
            s = setup_rx.recv() => {
                let Some(bytes) = s else { continue };
                let n = bytes.len() as u64;
                match incoming.setup(&bytes) {
                    Ok(()) => report.setup_bytes_received = n,
                    Err(e) => {
                        tracing::warn!("the other side's setup is unreadable: {e}; asking again");
                        let _ = write_control(&mut ctl_send, &Control::Refresh).await;
                    }
                }
            }
            c = ctl_rx.recv() => match c {
                Some(Ok(Control::Ready)) => go.store(true, Ordering::Relaxed),
                Some(Ok(Control::Pace { period_us })) => incoming.peer_period_us = Some(period_us.clamp(1_000, 10_000_000)),
                Some(Ok(Control::Refresh)) => {
                    if let Some(s) = &my_setup {
                        spawn_setup(conn.clone(), s.clone());
                    }
                }
                Some(Ok(Control::Report { played, lost, late, queue_ms, .. })) => {
                    report.peer_view = (played, lost, late);
                    peer_queue_ms = queue_ms as u32;
                    report.peak_queue_ms = report.peak_queue_ms.max(queue_ms as u32);
                }
                Some(Ok(Control::Bye { sent: n })) => {
                    peer_bye = Some((n, Instant::now()));
                    opts.stop.store(true, Ordering::Relaxed);
                }
                Some(Ok(m)) => tracing::warn!("unexpected control message {m:?}"),
                // After the peer's Bye its stream ends; the tick flushes what is on the way.
                Some(Err(e)) if peer_bye.is_none() => {
                    closed_reason = Some(conn.close_reason().map_or_else(|| Ending::LinkDropped(e.to_string()), |r| closed_by(&r, bye_sent)));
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
                if ready_at.is_none() && my_ready && go.load(Ordering::Relaxed) {
                    tracing::debug!("QUIC when both setups are through: {:?}", conn.stats());
                    let u = conn.stats().udp_tx;
                    ready_at = Some((Instant::now(), u.bytes, u.datagrams, outbox.sent));
                }
                if outbox.due() {
                    outbox.flush();
                }
                report.late_frames += incoming.play_due(now);
                if let Some((n, at)) = peer_bye {
                    // What is still on the way gets the play-out delay and half a second.
                    let grace = Duration::from_micros(incoming.delay_us()) + Duration::from_millis(500);
                    if !peer_done && (incoming.next_seq() >= n || at.elapsed() > grace) {
                        incoming.end(Some(n), now);
                        peer_done = true;
                    }
                }
                if last_rate.elapsed() >= Duration::from_millis(250) {
                    last_rate = Instant::now();
                    let st = conn.stats();
                    if let Some(w) = &opts.watch {
                        if (w.kbps() - user_kbps_now).abs() > 0.01 {
                            user_kbps_now = w.kbps();
                            rc.set_user(user_kbps_now);
                        }
                        let phase = if ready_at.is_some() {
                            Phase::Connected
                        } else if my_setup.is_some() {
                            Phase::WaitingForPeer
                        } else {
                            Phase::Training {
                                faces: send_counters.faces.load(Ordering::Relaxed),
                                needed: opts.train_frames as u64,
                            }
                        };
                        live.sample(w, phase, &st, outbox.sent, &screen_counters, &send_counters);
                    }
                    let t = rc.update(now, &PathSample {
                        rtt_us: st.path.rtt.as_micros() as u64,
                        cwnd_bytes: st.path.cwnd,
                        send_drops: outbox.drops,
                        queue_ms: peer_queue_ms,
                        rtt_excess_ms: st.path.rtt.saturating_sub(st.path.min_rtt).as_millis() as u32,
                    });
                    rate.store(t.to_bits(), Ordering::Relaxed);
                    if let Some(w) = &opts.watch {
                        w.update(|s| s.target_kbps = t as f64);
                    }
                    report.lowest_target_kbps = report.lowest_target_kbps.min(t as f64);
                }
                // The receiver's view every few seconds; four times a second while a queue shows,
                // so that the sender's rate follows a bottleneck within a second.
                let queue_ms = incoming.jitter.as_ref().map_or(0, |j| j.queue_us(now) / 1000);
                let every = if queue_ms > 60 { Duration::from_millis(250) } else { Duration::from_secs(5) };
                if last_report.elapsed() >= every {
                    last_report = Instant::now();
                    if let Some(jb) = &incoming.jitter {
                        let s = &jb.stats;
                        let _ = write_control(&mut ctl_send, &Control::Report {
                            played: s.played,
                            lost: s.lost,
                            late: s.late,
                            delay_ms: s.delay_ms.min(65_535.0) as u16,
                            queue_ms: queue_ms.min(65_535) as u16,
                        }).await;
                    }
                }
                if let Some(r) = conn.close_reason() {
                    // After the peer's Bye its close is the normal end; what is buffered still plays.
                    if peer_bye.is_none() {
                        closed_reason = Some(closed_by(&r, bye_sent));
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
        incoming.end(peer_bye.map(|(n, _)| n), us(epoch));
    }
    let _ = incoming.to_screen.send(Inbound::End);
    let st = conn.stats();
    let wall = started.elapsed().as_secs_f64();
    let sent = outbox.sent;
    let media_secs = outbox
        .first
        .map_or(0.0, |f| (outbox.last - f).as_secs_f64());
    report.sent_frames = sent;
    report.send_drops = outbox.drops;
    report.seconds = wall;
    report.rtt_ms = st.path.rtt.as_secs_f64() * 1e3;
    report.wire_bytes_total = st.udp_tx.bytes;
    report.kbps_media = if media_secs > 0.0 {
        send_counters.media_bytes.load(Ordering::Relaxed) as f64 * 8.0 / media_secs / 1e3
    } else {
        0.0
    };
    tracing::debug!("QUIC at the end: {st:?}");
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
    if let Some(jb) = &incoming.jitter {
        report.jitter_delay_ms = jb.stats.delay_ms;
        report.late_frames += jb.stats.late;
    }
    conn.close(CLOSE_BYE.into(), BYE_REASON);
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
    report.send_times = std::mem::take(&mut outbox.log);
    report.recv_times = recv_times;
    if let Some(w) = &opts.watch {
        w.update(|s| s.phase = Phase::Ended);
    }
    report.ended = ended;
    Ok(report)
}

/// The reason a hang-up's close carries.
const BYE_REASON: &[u8] = b"bye";

/// How a call ends when its connection closes before the other side's Bye came: a peer that
/// closes with the hang-up code hung up (its Bye crossed ours, or was lost with the stream);
/// anything else is the link dropping.
fn closed_by(r: &quinn::ConnectionError, bye_sent: bool) -> Ending {
    match r {
        // The code alone is not enough: quinn closes a dropped connection with code 0 too.
        quinn::ConnectionError::ApplicationClosed(c)
            if c.error_code == CLOSE_BYE.into() && c.reason.as_ref() == BYE_REASON =>
        {
            if bye_sent {
                Ending::HungUp
            } else {
                Ending::PeerHungUp
            }
        }
        _ => Ending::LinkDropped(r.to_string()),
    }
}

/// The previous sample the live figures are differences from.
#[derive(Default)]
struct LiveSampler {
    last: Option<(Instant, u64, u64, u64, u64, u64)>,
    /// The phase last published: a change goes out at once, not with the next rates (the
    /// app said "waiting for the other person" over their face for up to a second).
    phase: Option<Phase>,
}

impl LiveSampler {
    /// Updates `w` at most twice a second from the connection's and the pipelines' counters.
    fn sample(
        &mut self,
        w: &Watch,
        phase: Phase,
        st: &quinn::ConnectionStats,
        sent: u64,
        screen: &ScreenCounters,
        sender: &SenderCounters,
    ) {
        if self.phase != Some(phase) {
            self.phase = Some(phase);
            w.update(|s| s.phase = phase);
        }
        let now = Instant::now();
        let received = screen.received.load(Ordering::Relaxed);
        let concealed = screen.concealed.load(Ordering::Relaxed);
        let cur = (
            now,
            st.udp_tx.bytes,
            st.udp_rx.bytes,
            sent,
            received,
            concealed,
        );
        let Some(prev) = self.last else {
            self.last = Some(cur);
            return;
        };
        let dt = now.duration_since(prev.0).as_secs_f64();
        if dt < 0.5 {
            return;
        }
        self.last = Some(cur);
        let shown = (received - prev.4) + (concealed - prev.5);
        let ms = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed) as f64 / 1e3;
        w.update(|s| {
            s.phase = phase;
            s.rtt_ms = st.path.rtt.as_secs_f64() * 1e3;
            s.kbps_sent = (cur.1 - prev.1) as f64 * 8.0 / dt / 1e3;
            s.kbps_received = (cur.2 - prev.2) as f64 * 8.0 / dt / 1e3;
            s.fps_sent = (cur.3 - prev.3) as f64 / dt;
            s.fps_received = (received - prev.4) as f64 / dt;
            s.loss = if shown > 0 {
                (concealed - prev.5) as f64 / shown as f64
            } else {
                0.0
            };
            s.concealed = concealed;
            s.dropped = sender.queue_full.load(Ordering::Relaxed)
                + sender.capture_dropped.load(Ordering::Relaxed);
            s.analysis_ms = ms(&sender.analysis_us);
            s.encode_ms = ms(&sender.encode_us);
            s.decode_ms = ms(&screen.decode_us);
        });
    }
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

/// The other direction as it arrives: datagrams put back into frames, the jitter buffer, and
/// when each frame came (for the latency figures); what is due goes to the screen thread.
struct Incoming {
    jitter: Option<JitterBuffer>,
    peer_period_us: Option<u32>,
    reasm: Reassembler,
    seq_hi: u64,
    index_hi: u64,
    heard: bool,
    arrivals: HashMap<u64, u64>,
    to_screen: cb::Sender<Inbound>,
}

impl Incoming {
    fn new(to_screen: cb::Sender<Inbound>) -> Self {
        Self {
            jitter: None,
            peer_period_us: None,
            reasm: Reassembler::default(),
            seq_hi: 0,
            index_hi: 0,
            heard: false,
            arrivals: HashMap::new(),
            to_screen,
        }
    }

    /// The peer's setup (parsed here, once, for its frame rate and for the decoder): the
    /// jitter buffer runs at its pace from now on.
    fn setup(&mut self, bytes: &[u8]) -> Result<()> {
        let setup = Setup::from_bytes(&open_setup(bytes)?)?;
        let period = self.peer_period_us.map_or(1e6 / setup.fps(), |p| p as f64);
        if self.jitter.is_none() {
            self.jitter = Some(JitterBuffer::new(JitterConfig::for_fps(1e6 / period)));
        }
        let _ = self.to_screen.send(Inbound::Setup(Box::new(setup)));
        Ok(())
    }

    /// One datagram; false if it does not parse. Nothing is taken before the setup.
    fn datagram(&mut self, d: &[u8], arrived: u64) -> bool {
        if self.jitter.is_none() {
            return true;
        }
        let Ok(p) = media::parse(d) else {
            return false;
        };
        let seq = media::extend(self.seq_hi, p.seq);
        let index = media::extend(self.index_hi, p.index);
        match p.body {
            Body::Whole(b) => self.frame(seq, index, b, arrived),
            Body::Part { part, count, bytes } => {
                if let Some(f) = self.reasm.add(seq, index, part, count, bytes) {
                    self.frame(seq, index, &f, arrived);
                }
            }
            Body::Bundle(items) => {
                for (k, (off, b)) in items.into_iter().enumerate() {
                    self.frame(seq + k as u64, index + off, b, arrived);
                }
            }
        }
        true
    }

    /// One whole frame's bits into the jitter buffer.
    fn frame(&mut self, seq: u64, index: u64, bits: &[u8], arrived: u64) {
        let Some(jb) = self.jitter.as_mut() else {
            return;
        };
        self.seq_hi = self.seq_hi.max(seq);
        self.index_hi = self.index_hi.max(index);
        self.heard = true;
        if self.arrivals.len() < 4096 {
            self.arrivals.insert(seq, arrived);
        }
        // The codec's own framing back on (QUIC vouched for the bytes).
        jb.push(arrived, seq, index, frame_from_bits(seq as u8, bits));
    }

    fn next_seq(&self) -> u64 {
        self.jitter.as_ref().map_or(0, |j| j.next_seq())
    }

    fn delay_us(&self) -> u64 {
        self.jitter.as_ref().map_or(0, |j| j.delay_us())
    }

    fn play(&mut self, p: Playout, now: u64) -> Inbound {
        let (seq, index, packet) = match p {
            Playout::Frame { seq, index, packet } => (seq, Some(index), Some(packet)),
            Playout::Lost { seq } => (seq, None, None),
        };
        Inbound::Play {
            seq,
            index,
            packet,
            arrived: self.arrivals.remove(&seq).unwrap_or(now),
            played: now,
        }
    }

    /// Hands what is due to the screen; returns how many the screen was too busy for.
    fn play_due(&mut self, now: u64) -> u64 {
        let Some(jb) = self.jitter.as_mut() else {
            return 0;
        };
        let due = jb.poll(now);
        let next = jb.next_seq();
        let mut late = 0;
        for p in due {
            let m = self.play(p, now);
            if self.to_screen.try_send(m).is_err() {
                late += 1;
            }
        }
        self.reasm.forget_before(next);
        late
    }

    /// The end of the peer's stream (`end` frames sent, where it said so): what is buffered
    /// is shown and what never came is concealed.
    fn end(&mut self, end: Option<u64>, now: u64) {
        let heard = if self.heard { self.seq_hi + 1 } else { 0 };
        let Some(jb) = self.jitter.as_mut() else {
            return;
        };
        let end = end.unwrap_or(jb.next_seq().max(heard));
        for p in jb.finish(end) {
            let m = self.play(p, now);
            let _ = self.to_screen.send(m);
        }
    }
}

/// This side's frames on their way into datagrams: up to `bundle` consecutive ones share one,
/// the first waiting at most `wait` for the rest.
struct Outbox {
    conn: quinn::Connection,
    pending: Vec<(u64, Vec<u8>, SendTimes)>,
    since: Instant,
    bundle: usize,
    wait: Duration,
    epoch: Instant,
    /// Frames sent (the next sequence number).
    sent: u64,
    /// Datagrams dropped unsent (quinn's send buffer full: it drops the oldest).
    drops: u64,
    first: Option<Instant>,
    last: Instant,
    log: Vec<SendTimes>,
}

impl Outbox {
    fn new(conn: quinn::Connection, bundle: usize, wait: Duration, epoch: Instant) -> Self {
        Self {
            conn,
            pending: Vec::new(),
            since: Instant::now(),
            bundle,
            wait,
            epoch,
            sent: 0,
            drops: 0,
            first: None,
            last: Instant::now(),
            log: Vec::new(),
        }
    }

    fn push(&mut self, index: u64, packet: &[u8], times: SendTimes) {
        match frame_bits(packet) {
            Ok(bits) => {
                if self.pending.is_empty() {
                    self.since = Instant::now();
                }
                self.pending.push((index, bits.to_vec(), times));
            }
            Err(e) => tracing::warn!("frame not sent: {e}"),
        }
        if self.pending.len() >= self.bundle {
            self.flush();
        }
        self.first.get_or_insert_with(Instant::now);
        self.last = Instant::now();
    }

    /// Whether the oldest waiting frame has waited long enough.
    fn due(&self) -> bool {
        !self.pending.is_empty() && self.since.elapsed() >= self.wait
    }

    /// Sends what waits (two or more frames as a bundle where they fit in a datagram).
    fn flush(&mut self) {
        if self.pending.is_empty() {
            return;
        }
        let seq = self.sent;
        let max = self.conn.max_datagram_size().unwrap_or(0);
        let frames: Vec<(u64, &[u8])> = self.pending.iter().map(|(i, b, _)| (*i, &b[..])).collect();
        let datagrams: Vec<Vec<u8>> = match media::bundle(seq, &frames, max) {
            Some(d) => vec![d],
            None => self
                .pending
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
        if self.conn.datagram_send_buffer_space() < total {
            self.drops += datagrams.len() as u64;
        }
        for d in datagrams {
            if let Err(e) = self.conn.send_datagram(Bytes::from(d)) {
                tracing::warn!("datagram: {e}");
                self.drops += 1;
            }
        }
        let now = us(self.epoch);
        self.sent = seq + self.pending.len() as u64;
        for (k, (_, _, mut t)) in self.pending.drain(..).enumerate() {
            t.seq = seq + k as u64;
            t.sent = now;
            if self.log.len() < 1_000_000 {
                self.log.push(t);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn closed(code: u32, reason: &'static [u8]) -> quinn::ConnectionError {
        quinn::ConnectionError::ApplicationClosed(quinn::ApplicationClose {
            error_code: code.into(),
            reason: Bytes::from_static(reason),
        })
    }

    #[test]
    fn a_close_is_a_hang_up_only_with_the_hang_up_code_and_reason() {
        assert_eq!(
            closed_by(&closed(CLOSE_BYE, BYE_REASON), true),
            Ending::HungUp
        );
        assert_eq!(
            closed_by(&closed(CLOSE_BYE, BYE_REASON), false),
            Ending::PeerHungUp
        );
        // A dropped connection (a caller that gave up pairing) closes with code 0, no reason.
        assert!(closed_by(&closed(0, b""), false).failed());
        assert!(closed_by(&quinn::ConnectionError::TimedOut, true).failed());
    }
}
