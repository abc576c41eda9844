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

use super::keys::{hex, random32, unhex, KeyAgent};
use super::seal::Track;
use crate::codec::packet::{frame_bits, frame_from_bits, open_setup};
use crate::codec::setup::Setup;
use crate::codec::varint;
use crate::net::jitter::{JitterBuffer, JitterConfig, Playout, TransitFloor};
use crate::net::receiver::Inbound;
use crate::net::voice_link::{Pulled, VoiceIn, VoiceOut};
use crate::net::voice_wire;

/// What goes on the control track, each message the whole of it (a late joiner gets only
/// the newest): who this is, its key agreement's public key, its media key epoch with that
/// epoch's key wrapped for each other participant (none on epoch 0, the room code's), and
/// at the end its goodbye with the counts sent.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Message {
    pub name: String,
    pub pace_us: u32,
    pub key: String,
    pub epoch: u16,
    #[serde(default)]
    pub wraps: Vec<Wrap>,
    #[serde(default)]
    pub bye: Option<(u64, u64)>,
    /// The participants whose frames queue on their way to us (id, ms): their senders lower
    /// their rate only when everyone who watches them reports a queue.
    #[serde(default)]
    pub queues: Vec<(u32, u16)>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Wrap {
    pub to: u32,
    pub key: String,
}

/// A media key to start using (ours) or to open a participant's objects with (theirs).
#[derive(Clone, Debug, PartialEq)]
pub enum KeyUpdate {
    Ours {
        epoch: u16,
        key: [u8; 32],
    },
    Theirs {
        peer: u32,
        epoch: u16,
        key: [u8; 32],
    },
}

/// How long after sending its new key's wraps a sender waits before sealing with it: the
/// others must have it before the first object it seals.
pub const REKEY_DELAY_US: u64 = 500_000;

pub enum RoomEvent {
    LocalSetup(Vec<u8>),
    LocalFrame {
        index: u64,
        packet: Vec<u8>,
    },
    /// Our source ended: a goodbye, and we stay to watch the others to their end.
    LocalEnd,
    /// We hang up: a goodbye, and we leave.
    HangUp,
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
    /// Its key agreement's public key, and the newest media epoch it gave us.
    public: Option<[u8; 32]>,
    pub epoch: u16,
    pace_us: Option<u32>,
    jitter: Option<JitterBuffer>,
    voice: VoiceIn,
    bye: Option<(u64, u64)>,
    /// When its goodbye came: its last frames may still be on their way behind it.
    bye_at: Option<u64>,
    left: bool,
    /// Its leaving has been answered with a new key of ours.
    rekeyed: bool,
    /// Played out to the end: nothing more comes to its screen.
    pub finished: bool,
    pub counts: PeerCounts,
    /// The queue it last reported on our frames' way to it (ms), and when.
    queue_for_us: (u16, u64),
}

impl Peer {
    fn new(id: u32) -> Result<Self> {
        Ok(Self {
            id,
            name: None,
            public: None,
            epoch: 0,
            pace_us: None,
            jitter: None,
            voice: VoiceIn::new()?,
            bye: None,
            bye_at: None,
            left: false,
            rekeyed: false,
            finished: false,
            counts: PeerCounts::default(),
            queue_for_us: (0, 0),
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
    me: u32,
    agent: KeyAgent,
    /// Our media epoch and its key (None on epoch 0, the room code's), and the one we move
    /// to when its time comes.
    epoch: u16,
    epoch_key: Option<[u8; 32]>,
    next_epoch: Option<(u64, u16, [u8; 32])>,
    keys_out: VecDeque<KeyUpdate>,
    bye: Option<(u64, u64)>,
    name: String,
    pace_us: u32,
    /// Our frames' delay from capture to publishing: the watchers see it as a queue, and a
    /// coder behind on a busy machine is no path to slow down for (`CallState`'s too).
    pipeline: TransitFloor,
    voice_out: Option<VoiceOut>,
    peers: BTreeMap<u32, Peer>,
    publish: VecDeque<(Track, Vec<u8>)>,
    to_screen: VecDeque<(u32, Inbound)>,
    setup_sent: bool,
    sent_frames: u64,
    local_done_at: Option<u64>,
    hung_up: bool,
    /// Malformed or hostile objects are counted, the first few logged.
    warned: u32,
    warned_later: Vec<String>,
    /// A participant's first key came while we are past epoch 0: our message goes again.
    reannounce: bool,
    /// The queues we last reported, and when we looked.
    queues: Vec<(u32, u16)>,
    queues_at: (u64, u64),
}

/// A receiver's queue on a sender's frames above this is reported (ms), below it is not;
/// while one shows it is reported again every second, and a report older than three is
/// taken as gone.
pub const QUEUE_REPORT_MS: u64 = 60;
const QUEUE_RECHECK_US: u64 = 250_000;
const QUEUE_REFRESH_US: u64 = 1_000_000;
const QUEUE_STALE_US: u64 = 3_000_000;

/// After our own end, how long the others have to say goodbye before we leave anyway.
pub const LINGER_US: u64 = 20_000_000;
/// After a goodbye, how long its last frames have to come (they may travel behind it: the
/// relay serves the control track first).
pub const BYE_GRACE_US: u64 = 2_000_000;
/// At most this many others in a room (the product's bound: four people).
pub const MAX_PEERS: usize = 8;

impl RoomState {
    pub fn new(me: u32, name: String, pace_us: u32, voice_kbps: Option<f32>) -> Result<Self> {
        let mut voice_out = voice_kbps.map(VoiceOut::new).transpose()?;
        if let Some(v) = voice_out.as_mut() {
            // Each voice datagram is a group of its own on a QUIC stream the relay resends
            // when lost: copies of earlier frames would only cost rate.
            v.set_loss(0.0)?;
        }
        Ok(Self {
            me,
            agent: KeyAgent::new(me)?,
            epoch: 0,
            epoch_key: None,
            next_epoch: None,
            keys_out: VecDeque::new(),
            bye: None,
            name,
            pace_us,
            pipeline: TransitFloor::default(),
            voice_out,
            peers: BTreeMap::new(),
            publish: VecDeque::new(),
            to_screen: VecDeque::new(),
            setup_sent: false,
            sent_frames: 0,
            local_done_at: None,
            hung_up: false,
            warned: 0,
            warned_later: Vec::new(),
            reannounce: false,
            queues: Vec::new(),
            queues_at: (0, 0),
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

    /// Our voice's coding rate, as the rate control shares the room's out.
    pub fn set_voice_kbps(&mut self, kbps: f32) -> Result<()> {
        match self.voice_out.as_mut() {
            Some(v) => v.set_kbps(kbps),
            None => Ok(()),
        }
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
        self.hung_up || self.peers.values().all(|p| p.finished) || now >= t + LINGER_US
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
                self.setup_sent = true;
                self.announce()?;
                self.publish.push_back((Track::Setup, bytes));
            }
            RoomEvent::LocalFrame { index, packet } => {
                if self.local_done_at.is_some() {
                    return Ok(());
                }
                self.pipeline.push_frame(now, index, self.pace_us as u64);
                let bits = frame_bits(&packet)?;
                let mut o = Vec::with_capacity(bits.len() + 4);
                varint::put(index, &mut o);
                o.extend_from_slice(bits);
                self.publish.push_back((Track::Video, o));
                self.sent_frames += 1;
            }
            RoomEvent::HangUp => {
                self.hung_up = true;
                self.handle(RoomEvent::LocalEnd, now)?;
            }
            RoomEvent::LocalEnd => {
                if self.local_done_at.is_none() {
                    self.local_done_at = Some(now);
                    self.bye = Some((
                        self.sent_frames,
                        self.voice_out.as_ref().map_or(0, |v| v.sent()),
                    ));
                    self.flush_voice();
                    self.announce()?;
                }
            }
            RoomEvent::Voice(pcm) => {
                // Into an empty room it would reach no one (the relay keeps no voice for
                // whoever comes later): not coded, not counted.
                if self.local_done_at.is_none() && !self.peers.is_empty() {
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
                    if self.local_done_at.is_some() && track != Track::Control {
                        // We said goodbye and they rekeyed without us: nothing more of
                        // theirs is ours to see.
                        p.left = true;
                    }
                }
                self.finish_peers(now)?;
                self.warn(format_args!(
                    "an object on {peer:08x}'s {} track does not open",
                    track.name()
                ));
            }
            RoomEvent::PeerLeft(id) => {
                if let Some(p) = self.peers.get_mut(&id) {
                    p.left = true;
                }
                self.finish_peers(now)?;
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
        // A frame object's index, and then the bytes it took.
        let mut used = 0;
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
            Track::Video => match varint::get(&payload, &mut used) {
                Some(index) => {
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
                Ok(m) => {
                    p.name = Some(m.name.chars().take(64).collect());
                    if p.jitter.is_none() {
                        p.pace_us = Some(m.pace_us.clamp(1_000, 10_000_000));
                    }
                    let first_key = p.public.is_none();
                    match unhex(&m.key).and_then(|k| <[u8; 32]>::try_from(k).ok()) {
                        // A participant's key pair is its for the call: a second one is not
                        // taken (it would be someone else's word for it).
                        Some(k) if p.public.is_none_or(|x| x == k) => p.public = Some(k),
                        _ => {}
                    }
                    if let (Some(public), true) = (p.public, m.epoch > p.epoch) {
                        let mine = m.wraps.iter().find(|w| w.to == self.me);
                        match mine.and_then(|w| unhex(&w.key)) {
                            Some(w) => match self.agent.unwrap(id, &public, m.epoch, &w) {
                                Ok(key) => {
                                    p.epoch = m.epoch;
                                    self.keys_out.push_back(KeyUpdate::Theirs {
                                        peer: id,
                                        epoch: m.epoch,
                                        key,
                                    });
                                }
                                Err(e) => self.warned_later.push(format!("{id:08x}'s key: {e}")),
                            },
                            None => self
                                .warned_later
                                .push(format!("{id:08x} moved to epoch {} without us", m.epoch)),
                        }
                    }
                    if m.bye.is_some() {
                        p.bye = m.bye;
                        p.bye_at.get_or_insert(now);
                    }
                    let q = m.queues.iter().find(|q| q.0 == self.me).map_or(0, |q| q.1);
                    p.queue_for_us = (q, now);
                    // Someone new, once we are past the code's keys: our key for them too.
                    if first_key && p.public.is_some() && self.epoch > 0 {
                        self.reannounce = true;
                    }
                    None
                }
                Err(e) => Some(format!("control: {e}")),
            },
        };
        if let Some(why) = bad {
            p.counts.damaged += 1;
            self.warn(format_args!("{id:08x}: {why}"));
        }
        for w in std::mem::take(&mut self.warned_later) {
            self.warn(format_args!("{w}"));
        }
        if std::mem::take(&mut self.reannounce) {
            let _ = self.announce();
        }
        let _ = self.finish_peers(now);
    }

    /// Our control message as things stand.
    fn announce(&mut self) -> Result<()> {
        if !self.setup_sent && self.bye.is_none() {
            return Ok(());
        }
        let mut wraps = Vec::new();
        if let Some(key) = self.next_epoch.map(|n| n.2).or(self.epoch_key) {
            let epoch = self.next_epoch.map_or(self.epoch, |n| n.1);
            // Whoever is still here: one who said goodbye may still be watching.
            for p in self.peers.values().filter(|p| !p.left) {
                if let Some(public) = p.public {
                    let w = self.agent.wrap(p.id, &public, epoch, &key)?;
                    wraps.push(Wrap {
                        to: p.id,
                        key: hex(&w),
                    });
                }
            }
        }
        let m = Message {
            name: self.name.clone(),
            pace_us: self.pace_us,
            key: hex(&self.agent.public),
            epoch: self.next_epoch.map_or(self.epoch, |n| n.1),
            wraps,
            bye: self.bye,
            queues: self.queues.clone(),
        };
        self.publish
            .push_back((Track::Control, serde_json::to_vec(&m)?));
        Ok(())
    }

    /// Someone who could open our media left: a new key for those still here.
    fn rekey(&mut self, now: u64) -> Result<()> {
        if self.bye.is_some() {
            return Ok(());
        }
        let epoch = self
            .next_epoch
            .map_or(self.epoch, |n| n.1)
            .wrapping_add(1)
            .max(1);
        self.next_epoch = Some((now + REKEY_DELAY_US, epoch, random32()?));
        self.announce()
    }

    /// The next media key we seal with, when its time has come.
    pub fn poll_keys(&mut self) -> Option<KeyUpdate> {
        self.keys_out.pop_front()
    }

    pub fn epoch(&self) -> u16 {
        self.epoch
    }

    /// Peers that left, or said goodbye and have had their last frames played (or the time
    /// for them to come): what is buffered is shown, the tail that never came concealed,
    /// and their screen ends. One who could open our media and left (not one who only
    /// stopped sending and still watches): we rekey.
    fn finish_peers(&mut self, now: u64) -> Result<()> {
        let mut rekey = false;
        for p in self.peers.values_mut() {
            if p.left && !p.rekeyed {
                p.rekeyed = true;
                rekey |= p.public.is_some();
            }
            if p.finished {
                continue;
            }
            let played_out = match (&p.jitter, p.bye) {
                (Some(jb), Some((frames, _))) => jb.next_seq() >= frames,
                (None, Some(_)) => true,
                _ => false,
            };
            let bye_over = p
                .bye_at
                .is_some_and(|t| played_out || now >= t + BYE_GRACE_US);
            if !(p.left || bye_over) {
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
        if rekey {
            self.rekey(now)?;
        }
        Ok(())
    }

    fn flush_voice(&mut self) {
        if let Some(v) = self.voice_out.as_mut() {
            if let Some(d) = v.take(false, usize::MAX) {
                self.publish.push_back((Track::Audio, d));
            }
        }
    }

    /// The queue on our frames' way to the room, for our rate: the smallest any watcher
    /// reports, so one slow subscriber (whose share the relay drops) does not lower what
    /// the others get, and a slow path of our own (everyone sees it) does. No watchers, or
    /// one with a stale report: none. Less what our own pipeline's delay rose by.
    pub fn room_queue_ms(&self, now: u64) -> u32 {
        let own = (self.pipeline.queue_us(now) / 1000) as u32;
        self.peers
            .values()
            .filter(|p| p.public.is_some() && !p.done())
            .map(|p| {
                let (q, at) = p.queue_for_us;
                if now <= at + QUEUE_STALE_US {
                    q as u32
                } else {
                    0
                }
            })
            .min()
            .unwrap_or(0)
            .saturating_sub(own)
    }

    /// Our view of each sender's queue: reported when who is queued changes, again each
    /// second while someone is.
    fn check_queues(&mut self, now: u64) {
        let (looked, sent) = self.queues_at;
        if now < looked + QUEUE_RECHECK_US {
            return;
        }
        let queues: Vec<(u32, u16)> = self
            .peers
            .values()
            .filter(|p| !p.finished)
            .filter_map(|p| {
                let q = p.jitter.as_ref()?.queue_us(now) / 1000;
                (q > QUEUE_REPORT_MS).then_some((p.id, q.min(65_535) as u16))
            })
            .collect();
        let changed = queues
            .iter()
            .map(|q| q.0)
            .ne(self.queues.iter().map(|q| q.0));
        let refresh = !queues.is_empty() && now >= sent + QUEUE_REFRESH_US;
        self.queues_at.0 = now;
        if changed || refresh {
            self.queues = queues;
            self.queues_at.1 = now;
            let _ = self.announce();
        }
    }

    pub fn handle_timeout(&mut self, now: u64) {
        if self.bye.is_none() {
            self.check_queues(now);
        }
        let _ = self.finish_peers(now);
        if let Some((at, epoch, key)) = self.next_epoch {
            if now >= at {
                self.next_epoch = None;
                self.epoch = epoch;
                self.epoch_key = Some(key);
                self.keys_out.push_back(KeyUpdate::Ours { epoch, key });
            }
        }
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
    Inbound::played(p, now, now)
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::net::testing::coded;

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
        let mut a = RoomState::new(1, "Alice".into(), 40_000, None).unwrap();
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

    /// Time passes (a frame period a step) until `peer`'s screen ends: when it did.
    fn play_out(b: &mut RoomState, peer: u32, mut now: u64, seen: &mut Vec<(u32, Inbound)>) -> u64 {
        while !b.peer(peer).unwrap().finished {
            assert!(now < 60_000_000, "never played out");
            now += 40_000;
            b.handle_timeout(now);
            seen.extend(screen(b));
        }
        now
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
        let mut b = RoomState::new(2, "Bob".into(), 40_000, None).unwrap();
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
        // The goodbye came right behind the last frame, which is still to be played.
        assert!(!b.peer(7).unwrap().finished);
        now = play_out(&mut b, 7, now, &mut seen);
        assert!(
            now < 1_000_000 + 20 * 40_000,
            "waited {now} µs for frames played out"
        );
        // She stopped sending, she did not leave: no new key.
        assert!(b.poll_keys().is_none());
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
        let mut b = RoomState::new(2, "Bob".into(), 40_000, None).unwrap();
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
        let bye = now;
        now = play_out(&mut b, 7, now, &mut seen);
        // The last two never come: concealed once their time is up.
        assert!(now >= bye + BYE_GRACE_US, "{now}");
        let p = plays(&seen);
        assert_eq!(p.first(), Some(&(25, true)), "{p:?}");
        assert_eq!(p.len(), 15, "{p:?}");
        let lost: Vec<u64> = p.iter().filter(|x| !x.1).map(|x| x.0).collect();
        assert_eq!(lost, vec![30, 38, 39]);
    }

    #[test]
    fn hostile_objects_are_counted_and_nothing_stops() {
        let objects = alice_sends(10);
        let mut b = RoomState::new(2, "Bob".into(), 40_000, None).unwrap();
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

    /// Everything `from` published, into `to` (control and setup only: enough for keys).
    fn deliver(from_id: u32, from: &mut RoomState, tos: &mut [&mut RoomState], now: u64) {
        for (track, group, payload) in published(from) {
            for to in tos.iter_mut() {
                to.handle(RoomEvent::PeerJoined(from_id), now).unwrap();
                let ev = RoomEvent::PeerObject {
                    peer: from_id,
                    track,
                    group,
                    sealed: payload.len(),
                    payload: payload.clone(),
                };
                to.handle(ev, now).unwrap();
            }
        }
    }

    #[test]
    fn when_someone_leaves_the_others_get_a_new_key_and_the_one_who_left_does_not() {
        let setup = coded().setup.clone();
        let mut a = RoomState::new(1, "A".into(), 40_000, None).unwrap();
        let mut b = RoomState::new(2, "B".into(), 40_000, None).unwrap();
        let mut c = RoomState::new(3, "C".into(), 40_000, None).unwrap();
        for s in [&mut a, &mut b, &mut c] {
            s.handle(RoomEvent::LocalSetup(setup.clone()), 0).unwrap();
        }
        deliver(1, &mut a, &mut [&mut b, &mut c], 0);
        deliver(2, &mut b, &mut [&mut a, &mut c], 0);
        deliver(3, &mut c, &mut [&mut a, &mut b], 0);
        // All on the code's keys so far.
        assert!(a.poll_keys().is_none() && b.poll_keys().is_none());
        // C leaves: A and B each draw a new key, wrapped for the other alone.
        a.handle(RoomEvent::PeerLeft(3), 1_000).unwrap();
        b.handle(RoomEvent::PeerLeft(3), 1_000).unwrap();
        deliver(1, &mut a, &mut [&mut b, &mut c], 1_000);
        deliver(2, &mut b, &mut [&mut a, &mut c], 1_000);
        let ka = std::iter::from_fn(|| a.poll_keys()).collect::<Vec<_>>();
        let kb = std::iter::from_fn(|| b.poll_keys()).collect::<Vec<_>>();
        assert!(
            matches!(
                kb.as_slice(),
                [KeyUpdate::Theirs {
                    peer: 1,
                    epoch: 1,
                    ..
                }]
            ),
            "{kb:?}"
        );
        assert!(
            matches!(
                ka.as_slice(),
                [KeyUpdate::Theirs {
                    peer: 2,
                    epoch: 1,
                    ..
                }]
            ),
            "{ka:?}"
        );
        assert!(c.poll_keys().is_none(), "the one who left got a key");
        // A seals with its new key once B has had time to get it, and it is the one B got.
        a.handle_timeout(1_000 + REKEY_DELAY_US);
        let ours = a.poll_keys().unwrap();
        let (KeyUpdate::Ours { epoch, key }, KeyUpdate::Theirs { key: got, .. }) = (&ours, &kb[0])
        else {
            panic!("{ours:?}");
        };
        assert_eq!((*epoch, key), (1, got));
        assert_eq!(a.epoch(), 1);
        // Someone new, after: A's next message carries its key for them.
        let mut d = RoomState::new(4, "D".into(), 40_000, None).unwrap();
        d.handle(RoomEvent::LocalSetup(setup), 2_000).unwrap();
        deliver(4, &mut d, &mut [&mut a], 2_000);
        deliver(1, &mut a, &mut [&mut d], 2_000);
        let kd = std::iter::from_fn(|| d.poll_keys()).collect::<Vec<_>>();
        assert!(
            matches!(kd.as_slice(), [KeyUpdate::Theirs { peer: 1, epoch: 1, key: k }] if k == key),
            "{kd:?}"
        );
    }

    #[test]
    fn a_filling_queue_is_reported_to_its_sender() {
        // Alice's frames reach Bob 15 ms later each than the one before: a queue fills.
        let e = coded();
        let objects = alice_sends(60);
        let mut b = RoomState::new(2, "Bob".into(), 40_000, None).unwrap();
        b.handle(RoomEvent::LocalSetup(e.setup.clone()), 0).unwrap();
        let _ = published(&mut b);
        b.handle(RoomEvent::PeerJoined(1), 0).unwrap();
        let mut now = 0;
        let mut reports = Vec::new();
        for (i, (track, group, payload)) in objects.into_iter().enumerate() {
            now += 40_000 + if i > 20 { 15_000 } else { 0 };
            b.handle(
                RoomEvent::PeerObject {
                    peer: 1,
                    track,
                    group,
                    sealed: payload.len(),
                    payload,
                },
                now,
            )
            .unwrap();
            b.handle_timeout(now);
            for (t, _, p) in published(&mut b) {
                if t == Track::Control {
                    let m: Message = serde_json::from_slice(&p).unwrap();
                    reports.push((now, m.queues));
                }
            }
        }
        let first = reports.iter().find(|(_, q)| {
            q.iter()
                .any(|&(id, ms)| id == 1 && ms as u64 > QUEUE_REPORT_MS)
        });
        assert!(first.is_some(), "{reports:?}");
        // Not before the queue has had time to build (20 frames on time, then 15 ms a frame).
        assert!(first.unwrap().0 > 21 * 40_000 + 4 * 55_000, "{reports:?}");
        // While it shows, again each second, not every check.
        assert!(reports.len() < 8, "{reports:?}");
    }

    #[test]
    fn the_rate_follows_a_queue_only_when_every_watcher_sees_it() {
        let msg = |id: u32, queues: Vec<(u32, u16)>| {
            serde_json::to_vec(&Message {
                name: format!("p{id}"),
                pace_us: 40_000,
                key: hex(&[id as u8; 32]),
                epoch: 0,
                wraps: vec![],
                bye: None,
                queues,
            })
            .unwrap()
        };
        let mut a = RoomState::new(1, "Alice".into(), 40_000, None).unwrap();
        let control = |a: &mut RoomState, id: u32, queues, group, now| {
            let payload = msg(id, queues);
            a.handle(
                RoomEvent::PeerObject {
                    peer: id,
                    track: Track::Control,
                    group,
                    sealed: payload.len(),
                    payload,
                },
                now,
            )
            .unwrap()
        };
        assert_eq!(a.room_queue_ms(0), 0, "no one watches");
        for id in [2, 3] {
            a.handle(RoomEvent::PeerJoined(id), 0).unwrap();
        }
        // Bob's path is slow, Carol's is not: the relay drops Bob's share, Alice keeps hers.
        control(&mut a, 2, vec![(1, 200)], 0, 1_000);
        control(&mut a, 3, vec![], 0, 1_000);
        assert_eq!(a.room_queue_ms(1_000), 0);
        // Both see Alice's frames queue: her own path is slow.
        control(&mut a, 3, vec![(1, 120), (2, 300)], 1, 2_000);
        assert_eq!(a.room_queue_ms(2_000), 120);
        // A report not refreshed for three seconds is gone.
        assert_eq!(a.room_queue_ms(2_000 + QUEUE_STALE_US + 1), 0);
        // Both see it again, but Alice's own coder fell behind by as much (a busy machine):
        // her frames of the last second were handed over 120 ms after their time.
        let mut now = 0;
        for i in 0..50u64 {
            now = i * 40_000 + if i >= 25 { 120_000 } else { 0 };
            let packet = frame_from_bits(i as u8, &[7; 20]);
            a.handle(RoomEvent::LocalFrame { index: i, packet }, now)
                .unwrap();
        }
        control(&mut a, 3, vec![(1, 120), (2, 300)], 2, now);
        control(&mut a, 2, vec![(1, 200)], 1, now);
        assert_eq!(a.room_queue_ms(now), 0);
    }
}
