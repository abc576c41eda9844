//! One participant's side of a room, as a state machine on a fake clock (the shell in
//! `call` feeds it what the relay brings, already opened, and publishes what it emits,
//! sealed): its own setup, frames and voice out, one track each; per other participant, the
//! setup that starts its decoder, a jitter buffer for its frames, its voice, its hello and
//! goodbye. Nothing here knows MoQ, tokio or the keys.
//!
//! Order: a participant publishes its hello (name, frame pace) and its setup, then its
//! frames; voice flows from the start. Whoever comes later gets each broadcast's setup first
//! (the relay keeps the latest group of a track) and its frames after it, from the newest on.
//! Leaving: a goodbye with the counts sent; the others play out what is on its way and
//! conceal the tail that never came. A participant that vanishes without one (its
//! broadcast ends) is played out the same way.

use std::collections::{BTreeMap, VecDeque};

use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::seal::Track;
use crate::codec::packet::{frame_bits, frame_from_bits, open_setup};
use crate::codec::setup::Setup;
use crate::net::jitter::{JitterBuffer, JitterConfig, Playout};
use crate::net::receiver::Inbound;
use crate::net::voice_link::{Pulled, VoiceIn, VoiceOut};
use crate::net::voice_wire;

/// What goes on the control track.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Message {
    Hello { name: String, pace_us: u32 },
    Bye { video: u64, voice: u64 },
}

pub enum RoomEvent {
    LocalSetup(Vec<u8>),
    LocalFrame {
        index: u64,
        packet: Vec<u8>,
    },
    LocalEnd,
    /// One captured 20-ms voice frame.
    Voice(Vec<f32>),
    PeerJoined(u32),
    /// An object of `peer`'s `track`, opened; `group` is its MoQ group sequence.
    PeerObject {
        peer: u32,
        track: Track,
        group: u64,
        payload: Vec<u8>,
        /// Its size as it came, sealed.
        sealed: usize,
    },
    /// An object of `peer`'s that did not open (forged, replayed, sealed with another key).
    PeerDamaged {
        peer: u32,
        track: Track,
    },
    /// `peer`'s broadcast is gone from the relay.
    PeerLeft(u32),
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct PeerCounts {
    pub setup_bytes: u64,
    pub video_objects: u64,
    pub audio_objects: u64,
    /// Objects that did not open or did not parse.
    pub damaged: u64,
    pub late_frames: u64,
    /// Payload bytes received from this participant (after opening), all tracks; and the
    /// sealed bytes of its media (video, audio, control) after its setup, as they came.
    pub payload_bytes: u64,
    pub media_bytes: u64,
    pub last_heard_us: Option<u64>,
    /// When its first object and its setup came, µs.
    pub first_heard_us: Option<u64>,
    pub setup_at_us: Option<u64>,
    /// When its first frame after the setup came.
    pub first_frame_us: Option<u64>,
}

pub struct Peer {
    pub id: u32,
    pub name: Option<String>,
    pace_us: Option<u32>,
    jitter: Option<JitterBuffer>,
    voice: VoiceIn,
    bye: Option<(u64, u64)>,
    left: bool,
    /// Played out to the end: nothing more comes to its screen.
    pub finished: bool,
    pub counts: PeerCounts,
}

impl Peer {
    fn new(id: u32) -> Result<Self> {
        Ok(Self {
            id,
            name: None,
            pace_us: None,
            jitter: None,
            voice: VoiceIn::new()?,
            bye: None,
            left: false,
            finished: false,
            counts: PeerCounts::default(),
        })
    }

    pub fn voice(&self) -> &VoiceIn {
        &self.voice
    }

    pub fn jitter(&self) -> Option<&JitterBuffer> {
        self.jitter.as_ref()
    }

    pub fn has_setup(&self) -> bool {
        self.jitter.is_some()
    }

    fn done(&self) -> bool {
        self.left || self.bye.is_some()
    }
}

pub struct RoomState {
    name: String,
    pace_us: u32,
    voice_out: Option<VoiceOut>,
    peers: BTreeMap<u32, Peer>,
    publish: VecDeque<(Track, Vec<u8>)>,
    to_screen: VecDeque<(u32, Inbound)>,
    setup_sent: bool,
    sent_frames: u64,
    local_done_at: Option<u64>,
    /// Malformed or hostile objects are counted, the first few logged.
    warned: u32,
}

/// After our own end, how long the others have to say goodbye before we leave anyway.
pub const LINGER_US: u64 = 20_000_000;
/// At most this many others in a room (the product's bound: four people).
pub const MAX_PEERS: usize = 8;

impl RoomState {
    pub fn new(name: String, pace_us: u32, voice_kbps: Option<f32>) -> Result<Self> {
        let mut voice_out = voice_kbps.map(VoiceOut::new).transpose()?;
        if let Some(v) = voice_out.as_mut() {
            // Each voice datagram is a group of its own on a QUIC stream the relay resends
            // when lost: copies of earlier frames would only cost rate.
            v.set_loss(0.0)?;
        }
        Ok(Self {
            name,
            pace_us,
            voice_out,
            peers: BTreeMap::new(),
            publish: VecDeque::new(),
            to_screen: VecDeque::new(),
            setup_sent: false,
            sent_frames: 0,
            local_done_at: None,
            warned: 0,
        })
    }

    pub fn peers(&self) -> impl Iterator<Item = &Peer> {
        self.peers.values()
    }

    pub fn peer(&self, id: u32) -> Option<&Peer> {
        self.peers.get(&id)
    }

    pub fn sent_frames(&self) -> u64 {
        self.sent_frames
    }

    pub fn setup_sent(&self) -> bool {
        self.setup_sent
    }

    pub fn voice_out(&self) -> Option<&VoiceOut> {
        self.voice_out.as_ref()
    }

    pub fn poll_publish(&mut self) -> Option<(Track, Vec<u8>)> {
        self.publish.pop_front()
    }

    pub fn poll_screen(&mut self) -> Option<(u32, Inbound)> {
        self.to_screen.pop_front()
    }

    /// Our side is over (the source ended, or we hang up), and every other participant has
    /// said goodbye or gone, or has had its time to.
    pub fn ended(&self, now: u64) -> bool {
        let Some(t) = self.local_done_at else {
            return false;
        };
        self.peers.values().all(|p| p.finished) || now >= t + LINGER_US
    }

    pub fn local_done(&self) -> bool {
        self.local_done_at.is_some()
    }

    fn warn(&mut self, what: std::fmt::Arguments) {
        self.warned += 1;
        if self.warned <= 5 {
            tracing::warn!("room: {what}");
        }
    }

    pub fn handle(&mut self, ev: RoomEvent, now: u64) -> Result<()> {
        match ev {
            RoomEvent::LocalSetup(bytes) => {
                let hello = Message::Hello {
                    name: self.name.clone(),
                    pace_us: self.pace_us,
                };
                self.publish
                    .push_back((Track::Control, serde_json::to_vec(&hello)?));
                self.publish.push_back((Track::Setup, bytes));
                self.setup_sent = true;
            }
            RoomEvent::LocalFrame { index, packet } => {
                if self.local_done_at.is_some() {
                    return Ok(());
                }
                let bits = frame_bits(&packet)?;
                let mut o = Vec::with_capacity(bits.len() + 4);
                put_varint(&mut o, index);
                o.extend_from_slice(bits);
                self.publish.push_back((Track::Video, o));
                self.sent_frames += 1;
            }
            RoomEvent::LocalEnd => {
                if self.local_done_at.is_none() {
                    self.local_done_at = Some(now);
                    let bye = Message::Bye {
                        video: self.sent_frames,
                        voice: self.voice_out.as_ref().map_or(0, |v| v.sent()),
                    };
                    self.flush_voice();
                    self.publish
                        .push_back((Track::Control, serde_json::to_vec(&bye)?));
                }
            }
            RoomEvent::Voice(pcm) => {
                if self.local_done_at.is_none() {
                    if let Some(v) = self.voice_out.as_mut() {
                        v.push(&pcm, now)?;
                    }
                }
            }
            RoomEvent::PeerJoined(id) => {
                if !self.peers.contains_key(&id) {
                    if self.peers.len() >= MAX_PEERS {
                        self.warn(format_args!("a ninth participant ({id:08x}) is not taken"));
                        return Ok(());
                    }
                    self.peers.insert(id, Peer::new(id)?);
                }
            }
            RoomEvent::PeerObject {
                peer,
                track,
                group,
                payload,
                sealed,
            } => self.object(peer, track, group, payload, sealed, now),
            RoomEvent::PeerDamaged { peer, track } => {
                if let Some(p) = self.peers.get_mut(&peer) {
                    p.counts.damaged += 1;
                }
                self.warn(format_args!(
                    "an object on {peer:08x}'s {} track does not open",
                    track.name()
                ));
            }
            RoomEvent::PeerLeft(id) => {
                if let Some(p) = self.peers.get_mut(&id) {
                    p.left = true;
                }
                self.finish_peers(now);
            }
        }
        Ok(())
    }

    fn object(
        &mut self,
        id: u32,
        track: Track,
        group: u64,
        payload: Vec<u8>,
        sealed: usize,
        now: u64,
    ) {
        let Some(p) = self.peers.get_mut(&id) else {
            return;
        };
        p.counts.payload_bytes += payload.len() as u64;
        p.counts.first_heard_us.get_or_insert(now);
        p.counts.last_heard_us = Some(now);
        if track != Track::Setup && p.jitter.is_some() {
            p.counts.media_bytes += sealed as u64;
        }
        let bad = match track {
            Track::Setup => match open_setup(&payload).and_then(|b| Setup::from_bytes(&b)) {
                Ok(setup) => {
                    if p.jitter.is_none() {
                        let period = p.pace_us.map_or(1e6 / setup.fps(), |x| x as f64);
                        p.pace_us
                            .get_or_insert(period.round().clamp(1e3, 1e7) as u32);
                        p.jitter = Some(JitterBuffer::new(JitterConfig::for_fps(1e6 / period)));
                        p.counts.setup_bytes = payload.len() as u64;
                        p.counts.setup_at_us = Some(now);
                        self.to_screen
                            .push_back((id, Inbound::Setup(Box::new(setup))));
                    }
                    None
                }
                Err(e) => Some(format!("setup unreadable: {e}")),
            },
            Track::Video => match get_varint(&payload) {
                Some((index, used)) => {
                    if let Some(jb) = p.jitter.as_mut() {
                        p.counts.video_objects += 1;
                        p.counts.first_frame_us.get_or_insert(now);
                        jb.start_at(group);
                        let before = jb.stats.late;
                        jb.push(
                            now,
                            group,
                            index,
                            frame_from_bits(group as u8, &payload[used..]),
                        );
                        p.counts.late_frames += jb.stats.late - before;
                    }
                    None
                }
                None => Some("a frame without its index".to_string()),
            },
            Track::Audio => match voice_wire::parse(&payload) {
                Ok(v) => {
                    p.counts.audio_objects += 1;
                    p.voice.datagram(&v, now);
                    None
                }
                Err(e) => {
                    p.voice.damaged();
                    Some(format!("voice: {e}"))
                }
            },
            Track::Control => match serde_json::from_slice::<Message>(&payload) {
                Ok(Message::Hello { name, pace_us }) => {
                    p.name = Some(name.chars().take(64).collect());
                    if p.jitter.is_none() {
                        p.pace_us = Some(pace_us.clamp(1_000, 10_000_000));
                    }
                    None
                }
                Ok(Message::Bye { video, voice }) => {
                    p.bye = Some((video, voice));
                    None
                }
                Err(e) => Some(format!("control: {e}")),
            },
        };
        if let Some(why) = bad {
            p.counts.damaged += 1;
            self.warn(format_args!("{id:08x}: {why}"));
        }
        self.finish_peers(now);
    }

    /// Peers that said goodbye or left: what is buffered is shown, the tail that never came
    /// concealed, and their screen ends.
    fn finish_peers(&mut self, now: u64) {
        for p in self.peers.values_mut() {
            if p.finished || !p.done() {
                continue;
            }
            p.finished = true;
            if let Some(jb) = p.jitter.as_mut() {
                let end = p.bye.map_or(jb.next_seq(), |(v, _)| v.max(jb.next_seq()));
                for pl in jb.finish(end) {
                    self.to_screen.push_back((p.id, play(pl, now)));
                }
            }
            self.to_screen.push_back((p.id, Inbound::End));
        }
    }

    fn flush_voice(&mut self) {
        if let Some(v) = self.voice_out.as_mut() {
            if let Some(d) = v.take(false, usize::MAX) {
                self.publish.push_back((Track::Audio, d));
            }
        }
    }

    pub fn handle_timeout(&mut self, now: u64) {
        if self.voice_out.as_ref().is_some_and(|v| v.due(now)) {
            self.flush_voice();
        }
        for p in self.peers.values_mut() {
            if p.finished {
                continue;
            }
            if let Some(jb) = p.jitter.as_mut() {
                for pl in jb.poll(now) {
                    self.to_screen.push_back((p.id, play(pl, now)));
                }
            }
        }
    }

    /// The next 20 ms of `peer`'s voice for its loudspeaker (None: nothing to play yet).
    pub fn pull_audio(&mut self, peer: u32, now: u64, latency_us: u64) -> Result<Option<Pulled>> {
        match self.peers.get_mut(&peer) {
            Some(p) => p.voice.pull(now, latency_us),
            None => Ok(None),
        }
    }

    /// What is left of `peer`'s voice at the end: what is held, and to the count its
    /// goodbye gave, the frames that never came concealed.
    pub fn finish_audio(&mut self, peer: u32) -> Result<Vec<Pulled>> {
        match self.peers.get_mut(&peer) {
            Some(p) => p.voice.finish(p.bye.map_or(0, |(_, v)| v)),
            None => Ok(Vec::new()),
        }
    }
}

fn play(p: Playout, now: u64) -> Inbound {
    let (seq, index, packet) = match p {
        Playout::Frame { seq, index, packet } => (seq, Some(index), Some(packet)),
        Playout::Lost { seq } => (seq, None, None),
    };
    Inbound::Play {
        seq,
        index,
        packet,
        arrived: now,
        played: now,
    }
}

fn put_varint(o: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        o.push((v as u8) | 0x80);
        v >>= 7;
    }
    o.push(v as u8);
}

fn get_varint(b: &[u8]) -> Option<(u64, usize)> {
    let mut v = 0u64;
    for (i, &x) in b.iter().enumerate().take(10) {
        v |= ((x & 0x7F) as u64) << (7 * i);
        if x & 0x80 == 0 {
            return Some((v, i + 1));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::OnceLock;

    /// A real coded clip: six frames of the sample, on the CPU with the generic model.
    fn coded() -> &'static crate::codec::encoder::Encoded {
        static E: OnceLock<crate::codec::encoder::Encoded> = OnceLock::new();
        E.get_or_init(|| {
            let k = crate::gpu::cpu::CpuKernels;
            let p = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/sample_cap12.y4m");
            let mut src = crate::capture::open_source(p).unwrap();
            let an = crate::pipeline::clip::analyse(
                &k,
                src.as_mut(),
                crate::model::FaceModel::generic(),
                Some(6),
                0,
                false,
            )
            .unwrap();
            let mut src = crate::capture::open_source(p).unwrap();
            let cfg = crate::codec::encoder::EncoderConfig::new(8.0);
            crate::pipeline::clip::encode(&k, &an, src.as_mut(), &cfg, false).unwrap()
        })
    }

    /// Alice's published objects as (track, group, payload), groups counted per track.
    fn published(a: &mut RoomState) -> Vec<(Track, u64, Vec<u8>)> {
        let mut groups = [0u64; 4];
        let mut out = Vec::new();
        while let Some((t, p)) = a.poll_publish() {
            out.push((t, groups[t as usize], p));
            groups[t as usize] += 1;
        }
        out
    }

    fn alice_sends(frames: usize) -> Vec<(Track, u64, Vec<u8>)> {
        let e = coded();
        let mut a = RoomState::new("Alice".into(), 40_000, None).unwrap();
        a.handle(RoomEvent::LocalSetup(e.setup.clone()), 0).unwrap();
        for i in 0..frames {
            let packet = e.frames[i % e.frames.len()].clone();
            a.handle(
                RoomEvent::LocalFrame {
                    index: i as u64,
                    packet,
                },
                0,
            )
            .unwrap();
        }
        a.handle(RoomEvent::LocalEnd, 0).unwrap();
        published(&mut a)
    }

    fn screen(b: &mut RoomState) -> Vec<(u32, Inbound)> {
        std::iter::from_fn(|| b.poll_screen()).collect()
    }

    fn plays(s: &[(u32, Inbound)]) -> Vec<(u64, bool)> {
        s.iter()
            .filter_map(|(_, m)| match m {
                Inbound::Play { seq, packet, .. } => Some((*seq, packet.is_some())),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn a_participant_s_setup_frames_and_goodbye_reach_the_other_in_order() {
        let objects = alice_sends(20);
        assert_eq!(objects[0].0, Track::Control);
        assert_eq!(objects[1].0, Track::Setup);
        let mut b = RoomState::new("Bob".into(), 40_000, None).unwrap();
        b.handle(RoomEvent::PeerJoined(7), 0).unwrap();
        let mut now = 0;
        let mut seen = Vec::new();
        for (track, group, payload) in objects {
            // Frames come a frame period apart.
            now += 40_000;
            b.handle(
                RoomEvent::PeerObject {
                    peer: 7,
                    track,
                    group,
                    sealed: payload.len(),
                    payload,
                },
                now,
            )
            .unwrap();
            b.handle_timeout(now);
            seen.extend(screen(&mut b));
        }
        assert!(matches!(seen[0].1, Inbound::Setup(_)));
        assert_eq!(b.peer(7).unwrap().name.as_deref(), Some("Alice"));
        let p = plays(&seen);
        assert_eq!(p.len(), 20, "{p:?}");
        assert!(p
            .iter()
            .enumerate()
            .all(|(i, &(s, got))| s == i as u64 && got));
        assert!(matches!(seen.last().unwrap().1, Inbound::End));
        assert!(b.peer(7).unwrap().finished);
        assert_eq!(b.peer(7).unwrap().counts.damaged, 0);
        // Our own end: the room is over once every other is done.
        assert!(!b.ended(now));
        b.handle(RoomEvent::LocalEnd, now).unwrap();
        assert!(b.ended(now));
    }

    #[test]
    fn a_late_joiner_starts_at_the_newest_frame_and_the_missing_tail_is_concealed() {
        let objects = alice_sends(40);
        let mut b = RoomState::new("Bob".into(), 40_000, None).unwrap();
        b.handle(RoomEvent::PeerJoined(7), 0).unwrap();
        // Hello and setup (the relay's latest groups), then frames 25.. with 30 and the
        // last two lost; the goodbye says 40 were sent.
        let mut now = 1_000_000;
        let mut seen = Vec::new();
        for (track, group, payload) in objects {
            if track == Track::Video && (group < 25 || group == 30 || group >= 38) {
                continue;
            }
            now += 40_000;
            b.handle(
                RoomEvent::PeerObject {
                    peer: 7,
                    track,
                    group,
                    sealed: payload.len(),
                    payload,
                },
                now,
            )
            .unwrap();
            b.handle_timeout(now);
            seen.extend(screen(&mut b));
        }
        let p = plays(&seen);
        assert_eq!(p.first(), Some(&(25, true)), "{p:?}");
        assert_eq!(p.len(), 15, "{p:?}");
        let lost: Vec<u64> = p.iter().filter(|x| !x.1).map(|x| x.0).collect();
        assert_eq!(lost, vec![30, 38, 39]);
    }

    #[test]
    fn hostile_objects_are_counted_and_nothing_stops() {
        let objects = alice_sends(10);
        let mut b = RoomState::new("Bob".into(), 40_000, None).unwrap();
        b.handle(RoomEvent::PeerJoined(7), 0).unwrap();
        let mut now = 0;
        for (track, group, payload) in &objects {
            for cut in [0, 1, payload.len() / 2] {
                now += 1000;
                let junk = payload[..cut.min(payload.len())].to_vec();
                let ev = RoomEvent::PeerObject {
                    peer: 7,
                    track: *track,
                    group: *group,
                    sealed: junk.len(),
                    payload: junk,
                };
                b.handle(ev, now).unwrap();
            }
            b.handle(
                RoomEvent::PeerDamaged {
                    peer: 7,
                    track: *track,
                },
                now,
            )
            .unwrap();
            // An unknown sender's objects are not taken.
            let ev = RoomEvent::PeerObject {
                peer: 9,
                track: *track,
                group: *group,
                payload: payload.clone(),
                sealed: payload.len(),
            };
            b.handle(ev, now).unwrap();
        }
        assert!(b.peer(9).is_none());
        assert!(b.peer(7).unwrap().counts.damaged >= objects.len() as u64);
        // Then the real thing plays.
        for (track, group, payload) in objects {
            now += 40_000;
            b.handle(
                RoomEvent::PeerObject {
                    peer: 7,
                    track,
                    group,
                    sealed: payload.len(),
                    payload,
                },
                now,
            )
            .unwrap();
            b.handle_timeout(now);
        }
        let p = plays(&screen(&mut b));
        assert!(p.iter().filter(|x| x.1).count() >= 8, "{p:?}");
    }
}
