//! One side of a call: its own face captured, analysed and coded on one thread, the other
//! person's frames decoded and shown on another, the sound captured and played on the network
//! loop (20 ms of Opus is a fraction of a millisecond), and the network on tokio. This file is
//! the I/O shell: the protocol itself is `call_state::CallState`, fed here with what quinn,
//! the pipelines and the sound devices bring, and emptied of what it wants sent, shown and
//! played. The threads hand over through bounded channels that never block the producer: a
//! frame the network side cannot take is dropped and counted, never queued behind.

use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use bytes::Bytes;
use crossbeam_channel as cb;
use tokio::sync::mpsc;

use super::call_state::{CallConfig, CallState, Event, PathStats, Transmit};
use super::control::Control;
use super::link::{read_control, write_control, Session, CLOSE_BYE};
use super::media;
use super::receiver::{receiver_pipeline, FromScreen, Inbound, ScreenCounters};
pub use super::receiver::{Recorder, Screen, Shown};
use super::report::{us, QuicFrames};
pub use super::report::{CallReport, Ending, RecvTimes, SendTimes};
pub use super::sender::Media;
use super::sender::{spawn_sender, Outgoing, SenderCounters, ToNet};
use super::watch::{Phase, Watch};
use crate::audio::io::{Silent, VoiceSink, VoiceSource};
use crate::codec::encoder::EncoderConfig;
use crate::gpu::kernels::Kernels;
use crate::render::MeshRenderer;

pub struct CallOptions {
    pub encoder: EncoderConfig,
    /// The voice's rate, kbit/s (when this side has a voice source).
    pub voice_kbps: f32,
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
    /// A live sender's progressive setup: a quick one at once, the trained one when made
    /// (`pipeline::sender::Sender::progressive`); off: the trained one only.
    pub progressive: bool,
}

/// The pipelines' ends: the camera (or a replayed clip) and the GPU work of each direction,
/// the microphone (None: this side sends no sound) and the loudspeaker.
pub struct CallIo {
    pub media: Media,
    pub decode_kernels: Box<dyn Kernels>,
    pub renderer: Option<Arc<MeshRenderer>>,
    pub screen: Box<dyn Screen>,
    pub voice_source: Option<Box<dyn VoiceSource>>,
    pub voice_sink: Box<dyn VoiceSink>,
}

impl CallIo {
    /// No sound either way from this side's devices (it still plays the peer's to nobody,
    /// which keeps the lip-sync clock).
    pub fn silent(
        media: Media,
        decode_kernels: Box<dyn Kernels>,
        renderer: Option<Arc<MeshRenderer>>,
        screen: Box<dyn Screen>,
    ) -> Self {
        Self {
            media,
            decode_kernels,
            renderer,
            screen,
            voice_source: None,
            voice_sink: Box::new(Silent::default()),
        }
    }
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
    let step = Arc::new(AtomicU32::new(1));
    // Set when the peer can decode our frames: nothing is coded for nobody before.
    let go = Arc::new(AtomicBool::new(false));
    // The highest setup generation the peer decoded, + 1 (0: none yet); the rate its pieces go at.
    let peer_generation = Arc::new(AtomicU32::new(0));
    let setup_pace = Arc::new(AtomicU32::new(0f32.to_bits()));
    let narrow = Arc::new(AtomicBool::new(true));
    let CallIo {
        media,
        decode_kernels,
        renderer,
        screen,
        mut voice_source,
        mut voice_sink,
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
    let bundle_wait_us = pace_us as u64 * 11 / 10;
    let bundle = if bundle_wait_us <= 50_000 {
        opts.bundle.clamp(1, media::MAX_BUNDLE)
    } else {
        1
    };
    let connected_us = us(epoch);
    tracing::debug!("connected at {} ms", connected_us / 1000);
    let mut st = CallState::new(CallConfig {
        video_kbps: user_kbps,
        voice_kbps: voice_source.is_some().then_some(opts.voice_kbps),
        pace_us,
        bundle,
        bundle_wait_us,
    })?;

    // The two pipelines on their own threads.
    let (out_tx, mut out_rx) = mpsc::channel::<Outgoing>(8);
    let send_counters = Arc::new(SenderCounters::default());
    let opts = Arc::new(opts);
    let sender = {
        let net = ToNet {
            tx: out_tx.clone(),
            rate: rate.clone(),
            step: step.clone(),
            go: go.clone(),
            peer_generation: peer_generation.clone(),
            narrow: narrow.clone(),
            counters: send_counters.clone(),
        };
        spawn_sender("call-send", media, opts.clone(), net)?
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
    // The media phase starts when both setups are through: (when, UDP bytes and datagrams
    // sent until then, frames sent until then).
    let mut ready_at: Option<(Instant, u64, u64, u64)> = None;
    let mut send_drops = 0u64;
    let mut tick = tokio::time::interval(Duration::from_millis(5));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last_stats = Instant::now() - Duration::from_secs(1);
    let started = Instant::now();
    let mut user_kbps_now = user_kbps;
    let mut live = LiveSampler::default();
    let mut sink_error: Option<String> = None;
    // The voice figures' previous sample: (when, payload bytes, frames heard, concealed).
    let mut voice_prev: Option<(Instant, u64, u64, u64)> = None;

    let ended = loop {
        if let Some(e) = st.ended() {
            break e.clone();
        }
        let now = us(epoch);
        tokio::select! {
            m = out_rx.recv(), if !st.local_done() => {
                let ev = match m {
                    Some(Outgoing::Setup(bytes)) => Event::LocalSetup(bytes),
                    Some(Outgoing::Frame { index, packet, times }) => {
                        if !st.go() {
                            send_counters.queue_full.fetch_add(1, Ordering::Relaxed);
                        }
                        Event::LocalFrame { index, packet, times }
                    }
                    Some(Outgoing::End(r)) => Event::LocalEnd(r),
                    None => Event::LocalEnd(Ok(())),
                };
                st.handle(ev, now)?;
            }
            d = dg_rx.recv() => {
                if let Some((d, arrived)) = d {
                    st.handle(Event::Datagram(d.to_vec()), arrived)?;
                }
            }
            s = setup_rx.recv() => {
                if let Some(bytes) = s {
                    st.handle(Event::PeerSetup(bytes), now)?;
                }
            }
            c = ctl_rx.recv() => match c {
                Some(Ok(m)) => st.handle(Event::Control(m), now)?,
                // After the peer's Bye its stream ends; the state knows to ignore that.
                Some(Err(e)) => {
                    let why = conn.close_reason().map_or_else(
                        || Ending::LinkDropped(e.to_string()),
                        |r| closed_by(&r, st.bye_sent()),
                    );
                    st.handle(Event::ControlEnded(why), now)?;
                }
                None => {}
            },
            f = scr_rx.recv() => {
                if let Some(f) = f {
                    st.handle(Event::Screen(f), now)?;
                }
            }
            _ = tick.tick() => {
                // The sound: what the microphone captured, what the loudspeaker wants.
                if let Some(src) = voice_source.as_mut() {
                    while let Some(f) = src.next_frame(now) {
                        st.handle(Event::Voice(f), now)?;
                    }
                }
                while voice_sink.wants(now) {
                    let lat = voice_sink.latency_us();
                    let r = match st.pull_audio(now, lat)? {
                        Some(p) => voice_sink.play(p.seq, &p.samples),
                        None => voice_sink.play(None, &[0.0; crate::audio::FRAME_SAMPLES]),
                    };
                    if let Err(e) = r {
                        if sink_error.is_none() {
                            tracing::warn!("sound out: {e:#}; the call goes on silent");
                            sink_error = Some(format!("{e:#}"));
                        }
                        voice_sink = Box::new(Silent::default());
                    }
                }
                if last_stats.elapsed() >= Duration::from_millis(250) {
                    last_stats = Instant::now();
                    let s = conn.stats();
                    st.set_path(PathStats {
                        rtt_us: s.path.rtt.as_micros() as u64,
                        min_rtt_us: s.path.min_rtt.as_micros() as u64,
                        cwnd_bytes: s.path.cwnd,
                        max_datagram: conn.max_datagram_size().unwrap_or(0),
                        send_drops,
                    });
                    if let Some(w) = &opts.watch {
                        if (w.kbps() - user_kbps_now).abs() > 0.01 {
                            user_kbps_now = w.kbps();
                            st.set_user_kbps(user_kbps_now);
                        }
                        let phase = if ready_at.is_some() {
                            Phase::Connected
                        } else if st.setup_sent() {
                            Phase::WaitingForPeer
                        } else {
                            Phase::Training {
                                faces: send_counters.faces.load(Ordering::Relaxed),
                                needed: opts.train_frames as u64,
                            }
                        };
                        live.sample(w, phase, &s, st.sent_frames(), &screen_counters, &send_counters);
                        let share = st.share();
                        let vin = st.voice_in().stats();
                        let bytes = st.voice_out().map_or(0, |v| v.stats.payload_bytes);
                        let heard = vin.jitter.played + vin.jitter.recovered + vin.jitter.concealed;
                        let (t0, b0, h0, c0) = *voice_prev.get_or_insert((Instant::now(), bytes, heard, vin.jitter.concealed));
                        let dt = t0.elapsed().as_secs_f64();
                        if dt >= 0.5 {
                            voice_prev = Some((Instant::now(), bytes, heard, vin.jitter.concealed));
                            let delay = st.voice_in().target_ms() as f64;
                            w.update(|x| {
                                x.kbps_voice = (bytes - b0) as f64 * 8.0 / dt / 1e3;
                                x.voice_delay_ms = delay;
                                x.voice_concealed = (vin.jitter.concealed - c0) as f64 / (heard - h0).max(1) as f64;
                            });
                        }
                        w.update(|x| {
                            x.target_kbps = share.video_kbps as f64;
                            x.target_voice_kbps = share.voice_kbps.unwrap_or(0.0) as f64;
                        });
                    }
                }
                st.handle_timeout(now)?;
                if ready_at.is_none() && st.media_started() {
                    tracing::debug!("QUIC when both setups are through: {:?}", conn.stats());
                    let u = conn.stats().udp_tx;
                    ready_at = Some((Instant::now(), u.bytes, u.datagrams, st.sent_frames()));
                }
                if let Some(r) = conn.close_reason() {
                    st.handle(Event::LinkClosed(closed_by(&r, st.bye_sent())), now)?;
                }
            }
        }
        // What the state wants done: the pipelines told, the datagrams and messages sent,
        // the due frames shown.
        st.decode_us = screen_counters.decode_us.load(Ordering::Relaxed);
        go.store(st.go(), Ordering::Relaxed);
        peer_generation.store(
            st.peer_generation().map_or(0, |g| g as u32 + 1),
            Ordering::Relaxed,
        );
        narrow.store(st.narrow_path(), Ordering::Relaxed);
        let share = st.share();
        rate.store(st.coder_kbps().to_bits(), Ordering::Relaxed);
        setup_pace.store(st.setup_kbps().to_bits(), Ordering::Relaxed);
        step.store(share.frame_step, Ordering::Relaxed);
        if st.stopping() {
            opts.stop.store(true, Ordering::Relaxed);
        }
        while let Some(t) = st.poll_transmit() {
            match t {
                Transmit::Datagram(d) => {
                    if conn.datagram_send_buffer_space() < d.len() {
                        send_drops += 1;
                    }
                    if let Err(e) = conn.send_datagram(Bytes::from(d)) {
                        tracing::warn!("datagram: {e}");
                        send_drops += 1;
                    }
                }
                Transmit::Control(m) => {
                    let _ = write_control(&mut ctl_send, &m).await;
                }
                // A progressive sender's setups are paced (`CallState::setup_kbps`); one
                // setup alone goes at once (the frames wait for it).
                Transmit::Setup(b) => spawn_setup(
                    conn.clone(),
                    b,
                    st.setup_paced().then(|| setup_pace.clone()),
                ),
            }
        }
        while let Some(m) = st.poll_screen() {
            if in_tx.try_send(m).is_err() {
                st.screen_busy();
            }
        }
    };

    // Wind down: both pipelines stop; the control stream is finished and, before closing,
    // the peer has read it to the end (our Bye with it), or a second has passed.
    opts.stop.store(true, Ordering::Relaxed);
    // Nothing reads the sender's channel from here: a send it is blocked in (a setup, its
    // end) fails instead of waiting for ever, and its thread can be joined.
    drop(out_rx);
    let link_closed = conn.close_reason().is_some();
    if !link_closed && ctl_send.finish().is_ok() {
        let _ = tokio::time::timeout(Duration::from_secs(1), ctl_send.stopped()).await;
    }
    // What is still buffered is shown and played; what never came before the end concealed.
    let tail = st.finish(us(epoch))?;
    for p in &tail {
        if voice_sink.play(p.seq, &p.samples).is_err() {
            break;
        }
    }
    if let Err(e) = voice_sink.finish() {
        tracing::warn!("sound out: {e:#}");
    }
    while let Some(m) = st.poll_screen() {
        let _ = in_tx.send(m);
    }
    let _ = in_tx.send(Inbound::End);
    let st_q = conn.stats();
    let wall = started.elapsed().as_secs_f64();
    let sent = st.sent_frames();
    let media_secs = st
        .first_last_frame()
        .map_or(0.0, |(f, l)| l.saturating_sub(f) as f64 / 1e6);
    report.sent_frames = sent;
    report.send_drops = send_drops;
    report.seconds = wall;
    report.rtt_ms = st_q.path.rtt.as_secs_f64() * 1e3;
    report.wire_bytes_total = st_q.udp_tx.bytes;
    report.kbps_media = if media_secs > 0.0 {
        send_counters.media_bytes.load(Ordering::Relaxed) as f64 * 8.0 / media_secs / 1e3
    } else {
        0.0
    };
    tracing::debug!("QUIC at the end: {st_q:?}");
    report.quic_frames = QuicFrames {
        datagram: st_q.frame_tx.datagram,
        ack: st_q.frame_tx.acks,
        stream: st_q.frame_tx.stream,
        ping: st_q.frame_tx.ping,
    };
    if let Some((t, b, n, f)) = ready_at {
        report.wire_datagrams = st_q.udp_tx.datagrams - n;
        if sent > f {
            report.kbps_wire_clip =
                (st_q.udp_tx.bytes - b) as f64 * 8.0 / ((sent - f) as f64 / clip_fps) / 1e3;
        }
        let secs = t.elapsed().as_secs_f64();
        if secs > 0.0 {
            report.kbps_wire = (st_q.udp_tx.bytes - b) as f64 * 8.0 / secs / 1e3;
        }
    }
    if sent > 0 {
        report.kbps_media_clip = send_counters.media_bytes.load(Ordering::Relaxed) as f64 * 8.0
            / (sent as f64 / clip_fps)
            / 1e3;
    }
    report.target_kbps = st.target_kbps() as f64;
    if let Some(jb) = st.video_jitter() {
        report.jitter_delay_ms = jb.stats.delay_ms;
        report.late_frames += jb.stats.late;
    }
    let c = st.counts.clone();
    report.late_frames += c.late_frames;
    report.damaged_frames += c.damaged_frames;
    report.peer_view = c.peer_view;
    report.peak_queue_ms = c.peak_queue_ms;
    report.lowest_target_kbps = c.lowest_target_kbps;
    report.setup_bytes_sent = c.setup_bytes_sent;
    report.first_picture_ms = match screen_counters.first_shown_us.load(Ordering::Relaxed) {
        0 => None,
        t => Some(t.saturating_sub(connected_us) as f64 / 1e3),
    };
    report.setup_bytes_received = c.setup_bytes_received;
    report.voice(&st);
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
    report.av_offset_ms = super::report::av_offsets(&st.video_log, &st.audio_log, &recv_times);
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
    report.skipped_for_rate = send_counters.rate_skipped.load(Ordering::Relaxed);
    report.send_times = st.take_send_log();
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

fn spawn_setup(conn: quinn::Connection, bytes: Vec<u8>, pace: Option<Arc<AtomicU32>>) {
    tokio::spawn(async move {
        let r = async {
            let mut s = conn.open_uni().await?;
            match pace {
                None => s.write_all(&bytes).await?,
                Some(kbps) => {
                    // Small pieces at the rate the state gives the setup now (read again each
                    // piece), so the frames and the voice keep their share of a narrow path.
                    for piece in bytes.chunks(SETUP_PIECE) {
                        let k = f32::from_bits(kbps.load(Ordering::Relaxed)).max(0.5) as f64;
                        conn.set_send_window(send_window(k));
                        s.write_all(piece).await?;
                        let wait = piece.len() as f64 * 8.0 / (k * 1e3);
                        tokio::time::sleep(Duration::from_secs_f64(wait.min(2.0))).await;
                    }
                }
            }
            s.finish()?;
            anyhow::Ok(())
        }
        .await;
        if let Err(e) = r {
            tracing::warn!("sending the setup: {e}");
        }
    });
}

/// Bytes of a paced setup written at a time.
const SETUP_PIECE: usize = 200;

/// The stream bytes in flight unacknowledged while a setup goes at `kbps`: what the pace
/// carries in a quarter of a second, two pieces at least. Lost stream data goes again
/// coalesced, and QUIC's least congestion window is two full packets: on a 16 kbit/s path a
/// 1200-byte packet holds the link 600 ms, so the second of a pair meets a full queue, goes
/// again, and nothing else (voice, frames) crosses for as long as the setup lasts (seen over
/// `--impair rate=16kbit` with voice: 30 s of 1200-byte pairs, every second one dropped).
/// The control stream shares the window: its few bytes wait a round trip behind a setup's
/// pieces at most, and not at all once the setup is acknowledged.
fn send_window(kbps: f64) -> u64 {
    ((kbps * 1e3 / 8.0 * 0.25) as u64).max(2 * SETUP_PIECE as u64)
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
    fn a_setup_on_a_narrow_path_never_holds_the_link_past_its_queue() {
        // A window's stream data, sent again in one packet after a loss, at 16 kbit/s: it
        // must leave the link before a voice frame queued behind it is dropped (300 ms).
        let ms = |bytes: u64, kbps: f64| bytes as f64 * 8.0 / kbps;
        assert!(ms(send_window(16.0) + 60, 16.0) < 300.0);
        assert!(
            send_window(1.0) >= SETUP_PIECE as u64,
            "a piece always fits"
        );
        // A fast path is not held back: 4 Mbit/s puts 125 KB in flight.
        assert!(send_window(4000.0) >= 100_000);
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
