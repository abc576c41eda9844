//! One participant in a room: its own face coded on one thread (the direct call's sending
//! pipeline), each other participant's decoded on a thread of its own into its recording,
//! the voices on the network loop, and the relay link on tokio. The protocol is
//! `state::RoomState`; this file moves what it says between the link, the pipelines and the
//! recordings.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use crossbeam_channel as cb;
use serde::Serialize;
use tokio::sync::mpsc;

use super::link::{participant_name, RoomLink};
use super::seal::Track;
use super::state::{KeyUpdate, RoomEvent, RoomState};
use crate::audio::io::{Silent, SpeechRecorder, VoiceSink, VoiceSource};
use crate::codec::encoder::EncoderConfig;
use crate::net::call::CallOptions;
use crate::net::headless::Side;
use crate::net::rate::{PathSample, RateControl, OWN_QUEUE_MS};
use crate::net::receiver::{
    receiver_pipeline, FromScreen, Inbound, Recorder, Screen, ScreenCounters,
};
use crate::net::report::us;
use crate::net::sender::{spawn_sender, Media, Outgoing, SenderCounters, ToNet};
use crate::net::watch::Watch;

#[derive(Clone, Debug, Default, Serialize)]
pub struct PeerReport {
    pub id: String,
    pub name: Option<String>,
    pub received_frames: u64,
    pub concealed_frames: u64,
    /// Frames it did not code (its capture could not keep up): the recording holds its last
    /// picture for them, in step with its camera.
    pub skipped_frames: u64,
    pub audio_received_frames: u64,
    pub audio_concealed_frames: u64,
    /// Sealed bytes this participant published that reached us, kbit/s over its media time.
    pub kbps_wire: f64,
    /// From its broadcast's announcement to its setup decoded, ms.
    pub setup_ms: Option<f64>,
    /// From our joining the room to its first frame due on our screen (its first frame's
    /// arrival and the jitter buffer's delay), ms.
    pub first_frame_ms: Option<f64>,
    pub setup_bytes: u64,
    /// Objects that did not open or parse.
    pub damaged: u64,
    pub first_index: u64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct RoomReport {
    pub id: String,
    pub room: String,
    pub seconds: f64,
    pub sent_frames: u64,
    pub audio_sent_frames: u64,
    /// Our media key epoch at the end (one more for each rekeying after someone left).
    pub key_epoch: u16,
    pub training_frames: u64,
    pub setup_bytes_sent: u64,
    /// Sealed media bytes we published, kbit/s over our media time; and the whole
    /// connection's bytes both ways from our first frame on (QUIC and MoQ framing, acks,
    /// retransmissions, the others' setups as they join).
    pub kbps_published: f64,
    /// Sealed bytes and objects published per track: setup, video, audio, control.
    pub published_bytes: [u64; 4],
    pub published_objects: [u64; 4],
    pub kbps_wire: f64,
    pub kbps_wire_received: f64,
    pub rtt_ms: f64,
    /// The lowest rate (video and voice) our rate control asked for (it lowers ours only
    /// when our own path to the relay holds a queue, or when every
    /// watcher's view of our frames shows one).
    pub lowest_target_kbps: f64,
    pub peers: Vec<PeerReport>,
    /// Participants whose broadcast was seen but none of whose objects opened (a wrong
    /// code, a forger).
    pub unverified: u64,
    pub ended: String,
}

impl RoomReport {
    pub fn json_line(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }
}

/// One participant's ends: its camera (or clip), microphone, and what each other
/// participant is shown on and heard through.
pub struct RoomIo {
    pub media: Media,
    pub voice_source: Option<Box<dyn VoiceSource>>,
    /// The kernels each other participant's frames are decoded with, and the renderer
    /// (None: drawn on the CPU into pictures).
    pub kernels: KernelSource,
    pub renderer: Option<Arc<crate::render::MeshRenderer>>,
    /// Each other participant's screen and, for a recording, a loudspeaker of its own (None:
    /// its voice goes to `speaker`, mixed with the others').
    pub outputs: Box<dyn FnMut(u32) -> Result<Outputs> + Send>,
    pub speaker: Option<Box<dyn VoiceSink>>,
    /// Who is in the room as it stands, for a live view.
    pub roster: Option<Arc<Mutex<Roster>>>,
}

/// Makes a decoder's kernels (one set for each other participant's thread).
pub type KernelSource = Box<dyn Fn() -> Result<Box<dyn crate::gpu::Kernels>> + Send>;

/// A participant's screen and its own loudspeaker, if it has one.
pub type Outputs = (Box<dyn Screen>, Option<Box<dyn VoiceSink>>);

pub struct RoomOptions {
    pub name: String,
    pub coder: EncoderConfig,
    pub voice_kbps: f32,
    pub train_frames: usize,
    pub max_frames: Option<u64>,
    /// A joiner gives up when no one's setup has opened in this time.
    pub join_wait: Option<Duration>,
    pub stop: Arc<AtomicBool>,
    /// The app's self view and bitrate slider.
    pub watch: Option<Arc<Watch>>,
    /// When our source ends: stay to watch (and record) the others to their end, or leave.
    /// Hanging up (`stop`) leaves at once.
    pub linger: bool,
}

/// The room at a glance: each other participant as it stands, and the link's round trip.
#[derive(Clone, Debug, Default)]
pub struct Roster {
    pub members: Vec<PeerReport>,
    pub rtt_ms: f64,
    pub sent_frames: u64,
    pub key_epoch: u16,
}

/// How long a joiner waits for anyone's setup before it gives up on the room.
pub const JOIN_WAIT: Duration = Duration::from_secs(20);

struct PeerIo {
    tx: cb::Sender<Inbound>,
    thread: std::thread::JoinHandle<Result<Vec<crate::net::report::RecvTimes>>>,
    counters: Arc<ScreenCounters>,
    /// Its own loudspeaker (a recording); None: it is heard through the mixed one.
    sink: Option<Box<dyn VoiceSink>>,
    ended: bool,
    audio_done: bool,
}

/// What is left of a participant's voice into its recording, which then ends.
fn finish_audio(st: &mut RoomState, id: u32, p: &mut PeerIo) -> Result<()> {
    if p.audio_done {
        return Ok(());
    }
    p.audio_done = true;
    let tail = st.finish_audio(id)?;
    if let Some(sink) = p.sink.as_mut() {
        for x in tail {
            if sink.play(x.seq, &x.samples).is_err() {
                break;
            }
        }
        if let Err(e) = sink.finish() {
            tracing::warn!("room: {id:08x}'s sound: {e:#}");
        }
    }
    Ok(())
}

/// A headless participant: `side`'s clip and speech sent, each other participant recorded
/// to `record_dir/<id>.y4m` and `.wav`.
pub async fn run_headless(
    link: RoomLink,
    side: &Side,
    name: String,
    record_dir: Option<PathBuf>,
    join_wait: Option<Duration>,
    stop: Arc<AtomicBool>,
    linger: bool,
) -> Result<RoomReport> {
    let mut side = side.clone();
    side.record = None;
    side.record_audio = None;
    let (io, _) = crate::net::headless::io(&side)?;
    if let Some(d) = &record_dir {
        std::fs::create_dir_all(d)?;
    }
    let outputs = move |id: u32| -> Result<Outputs> {
        let name = participant_name(id);
        Ok(match &record_dir {
            Some(d) => (
                Box::new(Recorder::new(d.join(format!("{name}.y4m")))),
                Some(Box::new(SpeechRecorder::create(
                    &d.join(format!("{name}.wav")),
                )?)),
            ),
            None => (
                Box::new(crate::net::headless::Nowhere),
                Some(Box::new(Silent::default())),
            ),
        })
    };
    let io = RoomIo {
        media: io.media,
        voice_source: io.voice_source,
        kernels: {
            let c = side.compute;
            Box::new(move || Ok(c.kernels()?))
        },
        renderer: side.compute.renderer(),
        outputs: Box::new(outputs),
        speaker: None,
        roster: None,
    };
    let opts = RoomOptions {
        name,
        coder: side.coder.clone(),
        voice_kbps: side.audio_kbps,
        train_frames: side.train_frames,
        max_frames: side.frames,
        join_wait,
        stop,
        watch: None,
        linger,
    };
    run(link, io, opts).await
}

/// Runs this participant until its source ends (or `stop`) and the others are done; one
/// who joins (`join_wait`) gives up when no one's setup has opened in that time.
pub async fn run(mut link: RoomLink, io: RoomIo, ro: RoomOptions) -> Result<RoomReport> {
    let RoomIo {
        media,
        voice_source,
        kernels,
        renderer,
        mut outputs,
        mut speaker,
        roster,
    } = io;
    let stop = ro.stop.clone();
    let join_wait = ro.join_wait;
    let opts = CallOptions {
        encoder: ro.coder.clone(),
        voice_kbps: ro.voice_kbps,
        train_frames: ro.train_frames,
        max_frames: ro.max_frames,
        epoch: link.epoch,
        stop: stop.clone(),
        bundle: 1,
        watch: ro.watch.clone(),
        progressive: false,
    };
    let epoch = opts.epoch;
    let pace_us = match &media {
        Media::Live { source, .. } => {
            let i = source.info();
            (1e6 * i.fps_den.max(1) as f64 / i.fps_num.max(1) as f64).round() as u32
        }
        Media::Coded { period, .. } => period.as_micros().clamp(1000, u32::MAX as u128) as u32,
    };
    let side_kbps = ro.coder.kbps;
    let mut voice_source = voice_source;
    let mut st = RoomState::new(
        link.me,
        ro.name,
        pace_us,
        voice_source.is_some().then_some(ro.voice_kbps),
    )?;

    let (out_tx, mut out_rx) = mpsc::channel::<Outgoing>(8);
    let send_counters = Arc::new(SenderCounters::default());
    let go = Arc::new(AtomicBool::new(false));
    let opts = Arc::new(opts);
    let rate = Arc::new(AtomicU32::new(side_kbps.to_bits()));
    let step = Arc::new(AtomicU32::new(1));
    let voice_kbps = voice_source.is_some().then_some(ro.voice_kbps);
    let mut rc = RateControl::for_media(side_kbps, voice_kbps);
    let mut lowest_target = rc.target();
    let mut min_rtt_us = u64::MAX;
    let mut last_rate = Instant::now();
    let sender = {
        let net = ToNet {
            tx: out_tx.clone(),
            rate: rate.clone(),
            step: step.clone(),
            go: go.clone(),
            // A room's setup is one (a late joiner takes it from the relay as it is).
            peer_generation: Arc::new(AtomicU32::new(0)),
            narrow: Arc::new(AtomicBool::new(true)),
            counters: send_counters.clone(),
        };
        spawn_sender("room-send", media, opts.clone(), net)?
    };
    drop(out_tx);

    let mut mixed = 0u64;
    let mut last_roster = Instant::now();
    let (scr_tx, mut scr_rx) = mpsc::unbounded_channel::<FromScreen>();
    let mut peers: BTreeMap<u32, PeerIo> = BTreeMap::new();
    let mut joined_at: BTreeMap<u32, u64> = BTreeMap::new();
    let started = Instant::now();
    let mut tick = tokio::time::interval(Duration::from_millis(5));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut local_error: Option<String> = None;
    let mut media_start: Option<Instant> = None;
    // The connection's bytes (sent, received) when the first frame went: the wire rates are
    // the media phase's, the setups' bytes left out.
    let mut wire_at_media = (0u64, 0u64);

    let ended = loop {
        let now = us(epoch);
        if st.ended(now) {
            break if local_error.is_some() {
                "failed"
            } else {
                "left"
            };
        }
        if !link.connected() {
            break "relay connection lost";
        }
        if join_wait.is_some_and(|w| started.elapsed() > w)
            && !st.peers().any(|p| p.counts.payload_bytes > 0)
        {
            // A wrong code names another, empty room: nothing of anyone's ever opens. (On a
            // slow path the setups may take long, but the voices and names open first.)
            break "nobody";
        }
        if stop.load(Ordering::Relaxed) && !st.local_done() {
            st.handle(RoomEvent::HangUp, now)?;
        }
        let source_end = if ro.linger {
            RoomEvent::LocalEnd
        } else {
            RoomEvent::HangUp
        };
        tokio::select! {
            m = out_rx.recv(), if !st.local_done() => match m {
                Some(Outgoing::Setup(bytes)) => st.handle(RoomEvent::LocalSetup(bytes), now)?,
                Some(Outgoing::Frame { index, packet, .. }) => {
                    if media_start.is_none() {
                        media_start = Some(Instant::now());
                        let (_, sent, received) = link.stats();
                        wire_at_media = (sent.unwrap_or(0), received.unwrap_or(0));
                    }
                    st.handle(RoomEvent::LocalFrame { index, packet }, now)?
                }
                Some(Outgoing::End(r)) => {
                    if let Err(e) = r {
                        tracing::warn!("room: our side stopped: {e}");
                        local_error = Some(e);
                    }
                    st.handle(source_end, now)?
                }
                None => st.handle(source_end, now)?,
            },
            e = link.events.recv() => match e {
                Some((ev, at)) => {
                    if let RoomEvent::PeerJoined(id) = &ev {
                        joined_at.entry(*id).or_insert(at);
                    }
                    st.handle(ev, at)?
                }
                None => break "relay connection lost",
            },
            _ = scr_rx.recv() => {}
            _ = tick.tick() => {
                if let Some(src) = voice_source.as_mut() {
                    while let Some(f) = src.next_frame(now) {
                        st.handle(RoomEvent::Voice(f), now)?;
                    }
                }
                for (&id, p) in peers.iter_mut() {
                    if p.audio_done {
                        continue;
                    }
                    if st.peer(id).is_none_or(|x| x.finished) {
                        // It said goodbye or left: its last frames, then its recording ends.
                        finish_audio(&mut st, id, p)?;
                        continue;
                    }
                    let Some(sink) = p.sink.as_mut() else {
                        continue;
                    };
                    while sink.wants(now) {
                        let lat = sink.latency_us();
                        let r = match st.pull_audio(id, now, lat)? {
                            Some(x) => sink.play(x.seq, &x.samples),
                            None => sink.play(None, &[0.0; crate::audio::FRAME_SAMPLES]),
                        };
                        if let Err(e) = r {
                            tracing::warn!("room: {id:08x}'s sound: {e:#}");
                            *sink = Box::new(Silent::default());
                        }
                    }
                }
                // The others who have no loudspeaker of their own, summed into ours.
                if let Some(spk) = speaker.as_mut() {
                    while spk.wants(now) {
                        let lat = spk.latency_us();
                        let mut mix = vec![0.0f32; crate::audio::FRAME_SAMPLES];
                        for (&id, p) in peers.iter() {
                            if p.sink.is_some() || p.audio_done {
                                continue;
                            }
                            if let Some(x) = st.pull_audio(id, now, lat)? {
                                for (m, v) in mix.iter_mut().zip(&x.samples) {
                                    *m += v;
                                }
                            }
                        }
                        for m in mix.iter_mut() {
                            *m = m.clamp(-1.0, 1.0);
                        }
                        if let Err(e) = spk.play(Some(mixed), &mix) {
                            tracing::warn!("room: the loudspeaker: {e:#}; the room goes on silent");
                            *spk = Box::new(Silent::default());
                            break;
                        }
                        mixed += 1;
                    }
                }
                if let Some(r) = &roster {
                    if last_roster.elapsed() >= Duration::from_millis(500) {
                        last_roster = Instant::now();
                        let members = peers
                            .iter()
                            .filter_map(|(&id, p)| {
                                Some(peer_report(id, &p.counters, st.peer(id)?, &joined_at))
                            })
                            .collect();
                        if let Ok(mut r) = r.lock() {
                            r.members = members;
                            r.rtt_ms = link.stats().0.map_or(0.0, |t| t.as_secs_f64() * 1e3);
                            r.sent_frames = st.sent_frames();
                            r.key_epoch = st.epoch();
                        }
                    }
                }
                if last_rate.elapsed() >= Duration::from_millis(250) {
                    last_rate = Instant::now();
                    if let Some(w) = &ro.watch {
                        rc.set_user(w.kbps() + voice_kbps.unwrap_or(0.0));
                    }
                    let rtt_us = link.stats().0.map_or(0, |t| t.as_micros() as u64);
                    if rtt_us > 0 {
                        min_rtt_us = min_rtt_us.min(rtt_us);
                    }
                    let excess = (rtt_us.saturating_sub(min_rtt_us) / 1000) as u32;
                    // The watchers' view of our frames, or, when our own path to the relay
                    // (on every watcher's way) holds a standing queue, that: it is seen
                    // before any watcher has our setup to measure with.
                    let queue_ms = if excess > OWN_QUEUE_MS {
                        excess
                    } else {
                        st.room_queue_ms(now)
                    };
                    let t = rc.update(
                        now,
                        &PathSample {
                            rtt_us,
                            // MoQ does not show QUIC's window; the queues decide.
                            cwnd_bytes: 1 << 30,
                            send_drops: 0,
                            queue_ms,
                            rtt_excess_ms: excess,
                        },
                    );
                    lowest_target = lowest_target.min(t);
                    let share = crate::net::call_state::share(t, voice_kbps);
                    rate.store(share.video_kbps.to_bits(), Ordering::Relaxed);
                    step.store(share.frame_step, Ordering::Relaxed);
                    if let Some(k) = share.voice_kbps {
                        st.set_voice_kbps(k)?;
                    }
                }
                st.handle_timeout(now);
            }
        }
        go.store(st.setup_sent(), Ordering::Relaxed);
        while let Some(k) = st.poll_keys() {
            match k {
                KeyUpdate::Ours { epoch, key } => {
                    tracing::info!("room: our media keys move to epoch {epoch}");
                    link.rekey(epoch, &key)?;
                }
                KeyUpdate::Theirs { peer, epoch, key } => link.add_peer_key(peer, epoch, &key),
            }
        }
        while let Some((track, payload)) = st.poll_publish() {
            if let Err(e) = link.publish(track, &payload) {
                tracing::warn!("room: publishing {}: {e:#}", track.name());
            }
        }
        // A participant gets its screen and loudspeaker once something of its opened: its
        // voice flows before its setup, a forger's never opens.
        let heard: Vec<u32> = st
            .peers()
            .filter(|p| p.counts.payload_bytes > 0 && !peers.contains_key(&p.id))
            .map(|p| p.id)
            .collect();
        for id in heard {
            let (screen, sink) = outputs(id)?;
            peers.insert(
                id,
                peer_io(
                    id,
                    screen,
                    sink,
                    kernels()?,
                    renderer.clone(),
                    &scr_tx,
                    epoch,
                )?,
            );
        }
        while let Some((id, m)) = st.poll_screen() {
            if let Some(p) = peers.get_mut(&id) {
                if matches!(m, Inbound::End) {
                    p.ended = true;
                }
                // A full screen queue drops the frame (the decoder conceals it).
                let _ = p.tx.try_send(m);
            }
        }
    };

    stop.store(true, Ordering::Relaxed);
    let (rtt, sent, received) = link.stats();
    let mut report = RoomReport {
        id: participant_name(link.me),
        room: String::new(),
        seconds: started.elapsed().as_secs_f64(),
        sent_frames: st.sent_frames(),
        audio_sent_frames: st.voice_out().map_or(0, |v| v.sent()),
        key_epoch: st.epoch(),
        training_frames: send_counters.training.load(Ordering::Relaxed),
        setup_bytes_sent: link.sent_bytes[Track::Setup as usize],
        rtt_ms: rtt.map_or(0.0, |r| r.as_secs_f64() * 1e3),
        lowest_target_kbps: lowest_target as f64,
        ended: ended.to_string(),
        ..Default::default()
    };
    // The voice flows from the start, the frames from the setup on: each over its own time.
    let media_secs = media_start.map_or(0.0, |t| t.elapsed().as_secs_f64());
    let voice_secs = report.seconds;
    if media_secs > 0.0 && voice_secs > 0.0 {
        let b = &link.sent_bytes;
        report.kbps_published = ((b[Track::Video as usize] + b[Track::Control as usize]) as f64
            / media_secs
            + b[Track::Audio as usize] as f64 / voice_secs)
            * 8.0
            / 1e3;
    }
    report.published_bytes = link.sent_bytes;
    report.published_objects = link.sent_objects;
    if media_secs > 0.0 {
        let kbps = |now: Option<u64>, then: u64| {
            now.unwrap_or(0).saturating_sub(then) as f64 * 8.0 / media_secs / 1e3
        };
        report.kbps_wire = kbps(sent, wire_at_media.0);
        report.kbps_wire_received = kbps(received, wire_at_media.1);
    }
    for (id, mut p) in std::mem::take(&mut peers) {
        finish_audio(&mut st, id, &mut p)?;
        if !p.ended {
            // The room ended before this participant did: what it showed is all it gets.
            let _ = p.tx.send(Inbound::End);
        }
        let joined = tokio::task::spawn_blocking(move || p.thread.join())
            .await
            .map_err(|e| anyhow!("{e}"))?;
        if !matches!(joined, Ok(Ok(_))) {
            tracing::warn!("room: {id:08x}'s screen failed");
        }
        let Some(peer) = st.peer(id) else { continue };
        report
            .peers
            .push(peer_report(id, &p.counters, peer, &joined_at));
    }
    report.unverified = st
        .peers()
        .filter(|p| !p.has_setup() && p.counts.payload_bytes == 0)
        .count() as u64;
    link.leave().await;
    // Nothing reads the sender's channel any more: a send it is blocked in fails.
    drop(out_rx);
    let _ = tokio::task::spawn_blocking(move || sender.join()).await;
    Ok(report)
}

/// What we know of one other participant.
fn peer_report(
    id: u32,
    counters: &ScreenCounters,
    peer: &super::state::Peer,
    joined_at: &BTreeMap<u32, u64>,
) -> PeerReport {
    let c = &peer.counts;
    let v = peer.voice().stats();
    let heard_secs = match (c.setup_at_us, c.last_heard_us) {
        (Some(f), Some(l)) => l.saturating_sub(f) as f64 / 1e6,
        _ => 0.0,
    };
    PeerReport {
        id: participant_name(id),
        name: peer.name.clone(),
        received_frames: counters.received.load(Ordering::Relaxed),
        concealed_frames: counters.concealed.load(Ordering::Relaxed),
        skipped_frames: counters.skipped.load(Ordering::Relaxed),
        audio_received_frames: v.jitter.played + v.jitter.recovered,
        audio_concealed_frames: v.jitter.concealed,
        kbps_wire: if heard_secs > 0.0 {
            c.media_bytes as f64 * 8.0 / heard_secs / 1e3
        } else {
            0.0
        },
        setup_ms: c
            .setup_at_us
            .zip(joined_at.get(&id))
            .map(|(s, &j)| s.saturating_sub(j) as f64 / 1e3),
        first_frame_ms: c
            .first_frame_us
            .map(|f| (f + peer.jitter().map_or(0, |j| j.delay_us())) as f64 / 1e3),
        setup_bytes: c.setup_bytes,
        damaged: c.damaged,
        first_index: counters.first_index.load(Ordering::Relaxed),
    }
}

fn peer_io(
    id: u32,
    screen: Box<dyn Screen>,
    sink: Option<Box<dyn VoiceSink>>,
    kernels: Box<dyn crate::gpu::Kernels>,
    renderer: Option<Arc<crate::render::MeshRenderer>>,
    scr_tx: &mpsc::UnboundedSender<FromScreen>,
    epoch: Instant,
) -> Result<PeerIo> {
    let name = participant_name(id);
    let (tx, rx) = cb::bounded::<Inbound>(64);
    let counters = Arc::new(ScreenCounters::default());
    let thread = {
        let counters = counters.clone();
        let scr_tx = scr_tx.clone();
        std::thread::Builder::new()
            .name(format!("room-recv-{name}"))
            .spawn(move || {
                receiver_pipeline(rx, kernels, renderer, screen, scr_tx, epoch, counters)
            })?
    };
    Ok(PeerIo {
        tx,
        thread,
        counters,
        sink,
        ended: false,
        audio_done: false,
    })
}
