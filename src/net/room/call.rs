//! One participant in a room: its own face coded on one thread (the direct call's sending
//! pipeline), each other participant's decoded on a thread of its own into its recording,
//! the voices on the network loop, and the relay link on tokio. The protocol is
//! `state::RoomState`; this file moves what it says between the link, the pipelines and the
//! recordings.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use crossbeam_channel as cb;
use serde::Serialize;
use tokio::sync::mpsc;

use super::link::{participant_name, RoomLink};
use super::seal::Track;
use super::state::{KeyUpdate, RoomEvent, RoomState};
use crate::audio::io::{Silent, SpeechRecorder, VoiceSink};
use crate::net::headless::Side;
use crate::net::receiver::{
    receiver_pipeline, FromScreen, Inbound, Recorder, Screen, ScreenCounters,
};
use crate::net::report::us;
use crate::net::sender::{coded_pipeline, sender_pipeline, Media, Outgoing, SenderCounters, ToNet};

#[derive(Clone, Debug, Default, Serialize)]
pub struct PeerReport {
    pub id: String,
    pub name: Option<String>,
    pub received_frames: u64,
    pub concealed_frames: u64,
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

/// How long a joiner waits for anyone's setup before it gives up on the room.
pub const JOIN_WAIT: Duration = Duration::from_secs(20);

struct PeerIo {
    tx: cb::Sender<Inbound>,
    thread: std::thread::JoinHandle<Result<Vec<crate::net::report::RecvTimes>>>,
    counters: Arc<ScreenCounters>,
    sink: Box<dyn VoiceSink>,
    ended: bool,
    audio_done: bool,
}

/// What is left of a participant's voice into its recording, which then ends.
fn finish_audio(st: &mut RoomState, id: u32, p: &mut PeerIo) -> Result<()> {
    if p.audio_done {
        return Ok(());
    }
    p.audio_done = true;
    for x in st.finish_audio(id)? {
        if p.sink.play(x.seq, &x.samples).is_err() {
            break;
        }
    }
    if let Err(e) = p.sink.finish() {
        tracing::warn!("room: {id:08x}'s sound: {e:#}");
    }
    Ok(())
}

/// Runs this participant until its source ends (or `stop`) and the others are done; one
/// who joins (`join_wait`) gives up when no one's setup has opened in that time.
pub async fn run(
    mut link: RoomLink,
    side: &Side,
    name: String,
    record_dir: Option<PathBuf>,
    join_wait: Option<Duration>,
    stop: Arc<AtomicBool>,
) -> Result<RoomReport> {
    let mut side = side.clone();
    side.record = None;
    side.record_audio = None;
    let (io, mut opts) = crate::net::headless::io(&side)?;
    opts.stop = stop.clone();
    opts.epoch = link.epoch;
    let epoch = opts.epoch;
    let pace_us = match &io.media {
        Media::Live { source, .. } => {
            let i = source.info();
            (1e6 * i.fps_den.max(1) as f64 / i.fps_num.max(1) as f64).round() as u32
        }
        Media::Coded { period, .. } => period.as_micros().clamp(1000, u32::MAX as u128) as u32,
    };
    let mut voice_source = io.voice_source;
    let mut st = RoomState::new(
        link.me,
        name,
        pace_us,
        voice_source.is_some().then_some(side.audio_kbps),
    )?;
    if let Some(d) = &record_dir {
        std::fs::create_dir_all(d)?;
    }

    let (out_tx, mut out_rx) = mpsc::channel::<Outgoing>(8);
    let send_counters = Arc::new(SenderCounters::default());
    let go = Arc::new(AtomicBool::new(false));
    let opts = Arc::new(opts);
    let sender = {
        let net = ToNet {
            tx: out_tx.clone(),
            rate: Arc::new(AtomicU32::new(side.coder.kbps.to_bits())),
            step: Arc::new(AtomicU32::new(1)),
            go: go.clone(),
            counters: send_counters.clone(),
        };
        let opts = opts.clone();
        let media = io.media;
        std::thread::Builder::new()
            .name("room-send".into())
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

    let renderer = side.compute.renderer();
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
        if join_wait.is_some_and(|w| started.elapsed() > w) && !st.peers().any(|p| p.has_setup()) {
            // A wrong code names another, empty room: nobody's setup ever opens.
            break "nobody";
        }
        if stop.load(Ordering::Relaxed) && !st.local_done() {
            st.handle(RoomEvent::LocalEnd, now)?;
        }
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
                    st.handle(RoomEvent::LocalEnd, now)?
                }
                None => st.handle(RoomEvent::LocalEnd, now)?,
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
                    while p.sink.wants(now) {
                        let lat = p.sink.latency_us();
                        let r = match st.pull_audio(id, now, lat)? {
                            Some(x) => p.sink.play(x.seq, &x.samples),
                            None => p.sink.play(None, &[0.0; crate::audio::FRAME_SAMPLES]),
                        };
                        if let Err(e) = r {
                            tracing::warn!("room: {id:08x}'s sound: {e:#}");
                            p.sink = Box::new(Silent::default());
                        }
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
            peers.insert(
                id,
                peer_io(id, &record_dir, &side, renderer.clone(), &scr_tx, epoch)?,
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
        let c = &peer.counts;
        let v = peer.voice().stats();
        let heard_secs = match (c.setup_at_us, c.last_heard_us) {
            (Some(f), Some(l)) => l.saturating_sub(f) as f64 / 1e6,
            _ => 0.0,
        };
        report.peers.push(PeerReport {
            id: participant_name(id),
            name: peer.name.clone(),
            received_frames: p.counters.received.load(Ordering::Relaxed),
            concealed_frames: p.counters.concealed.load(Ordering::Relaxed),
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
            first_index: p.counters.first_index.load(Ordering::Relaxed),
        });
    }
    report.unverified = st
        .peers()
        .filter(|p| !p.has_setup() && p.counts.payload_bytes == 0)
        .count() as u64;
    link.leave().await;
    let _ = tokio::task::spawn_blocking(move || sender.join()).await;
    Ok(report)
}

fn peer_io(
    id: u32,
    record_dir: &Option<PathBuf>,
    side: &Side,
    renderer: Option<Arc<crate::render::MeshRenderer>>,
    scr_tx: &mpsc::UnboundedSender<FromScreen>,
    epoch: Instant,
) -> Result<PeerIo> {
    let name = participant_name(id);
    let screen: Box<dyn Screen> = match record_dir {
        Some(d) => Box::new(Recorder::new(d.join(format!("{name}.y4m")))),
        None => Box::new(crate::net::headless::Nowhere),
    };
    let sink: Box<dyn VoiceSink> = match record_dir {
        Some(d) => Box::new(SpeechRecorder::create(&d.join(format!("{name}.wav")))?),
        None => Box::new(Silent::default()),
    };
    let (tx, rx) = cb::bounded::<Inbound>(64);
    let counters = Arc::new(ScreenCounters::default());
    let kernels = side.compute.kernels()?;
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
