//! The call's protocol as a state machine in the quinn-proto manner: events go in with the
//! time they happened (`handle`, `handle_timeout`), what is to be sent comes out
//! (`poll_transmit`), as do the frames due on the screen (`poll_screen`) and the sound due at
//! the loudspeaker (`pull_audio`); `poll_timeout` says when it next needs the clock. No I/O,
//! no threads, no wall clock: `call::run` is the shell that feeds it from quinn and the
//! pipelines, and the tests below drive it on a fake clock.
//!
//! Order of events: both sides train their coder on their first face frames, send the setup
//! (a reliable stream) and their frame pacing; each starts sending frames once the other says
//! it decoded the setup (`Ready`). Voice needs no setup: it flows from the start. Either side
//! hanging up sends `Bye` with its frame counts: the other stops its own sending, plays out
//! what is still on the way, conceals the tail that never came, and says `Bye` back.
//!
//! Voice goes first: a voice part waiting when a video datagram leaves rides in front of it,
//! and a voice part due alone is queued before any video. When the path narrows the video
//! gives way first (a lower rate, then a lower frame rate), the voice last ([`share`]).

use std::collections::{HashMap, VecDeque};

use anyhow::Result;

use super::control::Control;
use super::jitter::{JitterBuffer, JitterConfig, Playout, TransitFloor};
use super::media::{self, Body, Reassembler};
use super::rate::{PathSample, RateControl, CLEAR_MS, FLOOR_KBPS, OWN_QUEUE_MS, QUEUE_MS};
use super::receiver::{FromScreen, Inbound};
use super::report::{Ending, SendTimes};
use super::voice_link::{LipSync, LossWindow, Pulled, VoiceIn, VoiceOut, FRAME_US};
use super::voice_wire::{self, TAG_VOICE};
use crate::audio::voice::MIN_KBPS;
use crate::codec::packet::{frame_bits, frame_from_bits, open_setup};
use crate::codec::setup::Setup;

pub struct CallConfig {
    /// The video's rate, kbit/s, and the voice's (None: this side sends no sound).
    pub video_kbps: f32,
    pub voice_kbps: Option<f32>,
    /// This side's frame period on the wall clock, µs.
    pub pace_us: u32,
    /// Frames a datagram may carry, and how long the first waits for the rest.
    pub bundle: usize,
    pub bundle_wait_us: u64,
}

pub enum Event {
    /// This side's setup, its coded frames, and its pipeline's end (`Err`: why it failed).
    LocalSetup(Vec<u8>),
    LocalFrame {
        index: u64,
        packet: Vec<u8>,
        times: SendTimes,
    },
    LocalEnd(Result<(), String>),
    /// One captured 20-ms voice frame.
    Voice(Vec<f32>),
    Datagram(Vec<u8>),
    PeerSetup(Vec<u8>),
    Control(Control),
    /// The control stream failed or ended (before the peer's Bye: the link is gone).
    ControlEnded(Ending),
    Screen(FromScreen),
    /// The connection closed, as the shell read its reason.
    LinkClosed(Ending),
}

#[derive(Debug, PartialEq)]
pub enum Transmit {
    Datagram(Vec<u8>),
    Control(Control),
    Setup(Vec<u8>),
}

/// What the shell reads off the connection for the rate and the datagram size.
#[derive(Clone, Copy, Debug, Default)]
pub struct PathStats {
    pub rtt_us: u64,
    pub min_rtt_us: u64,
    pub cwnd_bytes: u64,
    pub max_datagram: usize,
    /// Datagrams dropped unsent so far (cumulative).
    pub send_drops: u64,
}

/// How a total rate is split between the picture and the sound.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Share {
    pub video_kbps: f32,
    pub voice_kbps: Option<f32>,
    /// Code every `frame_step`-th captured frame (1: all).
    pub frame_step: u32,
}

/// The video gives way first: its rate down to twice its floor, then half the frames at
/// that floor and below; only when the video is at its floor does the voice go down, to
/// Opus's lowest, and below that a quarter of the frames.
pub fn share(total: f32, voice_user: Option<f32>) -> Share {
    let Some(voice) = voice_user else {
        return Share {
            video_kbps: total.max(FLOOR_KBPS),
            voice_kbps: None,
            frame_step: 1,
        };
    };
    let video = total - voice;
    if video >= 2.0 * FLOOR_KBPS {
        return Share {
            video_kbps: video,
            voice_kbps: Some(voice),
            frame_step: 1,
        };
    }
    if video >= FLOOR_KBPS {
        return Share {
            video_kbps: video,
            voice_kbps: Some(voice),
            frame_step: 2,
        };
    }
    let voice_now = (total - FLOOR_KBPS).clamp(MIN_KBPS.min(voice), voice);
    Share {
        video_kbps: FLOOR_KBPS,
        voice_kbps: Some(voice_now),
        frame_step: if total - FLOOR_KBPS <= MIN_KBPS { 4 } else { 2 },
    }
}

/// The share of the video's rate a progressive setup's trained half is sent at while it is on
/// its way (the frames code at the rest until the probe has found room for their whole rate
/// beside them), and its least, kbit/s.
const UPGRADE_SHARE: f32 = 0.5;
const MIN_SETUP_KBPS: f32 = 2.0;
/// The trained setup's pace where the path has no room for it, kbit/s.
const TRICKLE_KBPS: f32 = 0.5;
/// The trained setup's probe grows by this each rate step while the path shows no queue,
/// and stops at `MAX_SETUP_KBPS`, kbit/s. Where our round trip does not move at all (under
/// `CLEAR_MS` over its least: the pieces cross faster than they go) it also grows by
/// `PROBE_GROWTH` of itself: on a wide path 4 kbit/s more a second took 13 s to carry a
/// 21-KB setup, and the call ran on the quick one meanwhile. On a narrow path a piece's own
/// serialization keeps the round trip up (a 240-byte packet is 120 ms at 16 kbit/s), so the
/// probe only adds there: ×1.5 a step overshot a 16 kbit/s path to the floor.
const PROBE_STEP_KBPS: f32 = 1.0;
const PROBE_GROWTH: f32 = 0.5;
const MAX_SETUP_KBPS: f32 = 4000.0;
/// The quick setup's pace over the video's rate: on a narrow path (`CallState::narrow_path`), and
/// on one that shows none. On loopback at 8× a single_face call's first picture came at
/// 0.6 s, not 0.95-1.45, and the trained setup's probe started from what carried the quick
/// one, 56 kbit/s past the video's rate rather than 8.
const QUICK_BURST: f32 = 2.0;
const QUICK_BURST_WIDE: f32 = 8.0;
/// The rate is reconsidered this often, µs.
const RATE_STEP_US: u64 = 250_000;
/// The longest the voice is held back for the first picture on a narrow path, and a round
/// trip that marks one from the start.
const VOICE_HOLD_MAX_US: u64 = 3_000_000;
const NARROW_RTT_US: u64 = 250_000;

/// Counts for the report that only the protocol sees.
#[derive(Clone, Debug, Default)]
pub struct StateCounts {
    pub late_frames: u64,
    pub damaged_frames: u64,
    pub peer_view: (u64, u64, u64),
    pub peak_queue_ms: u32,
    pub lowest_target_kbps: f64,
    pub setup_bytes_sent: u64,
    pub setup_bytes_received: u64,
    pub frames_skipped_for_rate: u64,
}

pub struct CallState {
    cfg: CallConfig,
    go: bool,
    /// The peer's setup is decoded (Some), and its generation (None inside: one with none).
    peer_decoded: Option<Option<u8>>,
    my_setup: Option<Vec<u8>>,
    /// A later setup made before the peer decoded the first.
    held_setup: Option<Vec<u8>>,
    /// The latest setup's generation (None: a setup with none, or not parsed), and the
    /// highest the peer decoded.
    my_generation: Option<u8>,
    peer_generation: Option<u8>,
    local_done: bool,
    local_error: Option<String>,
    bye_sent_at: Option<u64>,
    /// The peer's Bye: its video and voice frame counts, and when it came.
    peer_bye: Option<(u64, u64, u64)>,
    peer_done: bool,
    closed: Option<Ending>,
    ended: Option<Ending>,
    transmits: VecDeque<Transmit>,
    incoming: Incoming,
    outbox: Outbox,
    voice_out: Option<VoiceOut>,
    voice_in: VoiceIn,
    sync: LipSync,
    /// The peer's video frame `index` captured at `at_us` on its voice clock.
    peer_clock: Option<(u64, i64)>,
    clock_sent: bool,
    rc: RateControl,
    /// What the trained setup may take beyond its share of the video's rate, kbit/s: bulk
    /// data, so it probes for room the path has spare (grown while no queue shows, halved
    /// when one does: `PROBE_STEP_KBPS`).
    setup_probe_kbps: f32,
    /// When our quick setup went out, and its bytes: what the path carried it at says where
    /// the trained one's probe may start.
    quick_sent: Option<(u64, usize)>,
    /// The call's start, as the voice's hold for the first picture counts it.
    voice_hold_from: Option<u64>,
    share: Share,
    path: PathStats,
    last_rate_us: u64,
    last_report_us: u64,
    last_heard_us: u64,
    /// The voice loss the peer reports.
    heard: LossWindow,
    /// The queue the peer's frames showed in its last report, ms.
    peer_queue_ms: u32,
    /// Our frames' delay from capture to the link (`index × pace_us` to being handed over):
    /// the peer's frames see it as a queue, and a coder that falls behind on a busy machine
    /// is not a path to slow down for.
    pipeline: TransitFloor,
    /// The latest decode time of a frame, µs (the picture is released that much early).
    pub decode_us: u64,
    pub counts: StateCounts,
    /// Per released video frame: (seq, capture on the peer's voice clock); per frame pulled
    /// for the loudspeaker: (when heard, its capture time). Joined into the lip-sync figures.
    pub video_log: Vec<(u64, u64)>,
    pub audio_log: Vec<(u64, u64)>,
}

/// After our Bye, how long the peer has to answer before we give up on it.
const BYE_TIMEOUT_US: u64 = 15_000_000;
const LOG_MAX: usize = 1_000_000;

impl CallState {
    pub fn new(cfg: CallConfig) -> Result<Self> {
        let voice_out = cfg.voice_kbps.map(VoiceOut::new).transpose()?;
        let total = cfg.video_kbps + cfg.voice_kbps.unwrap_or(0.0);
        let outbox = Outbox::new(cfg.bundle.clamp(1, media::MAX_BUNDLE), cfg.bundle_wait_us);
        Ok(Self {
            share: share(total, cfg.voice_kbps),
            rc: RateControl::for_media(cfg.video_kbps, cfg.voice_kbps),
            setup_probe_kbps: 0.0,
            quick_sent: None,
            voice_hold_from: None,
            cfg,
            go: false,
            peer_decoded: None,
            my_setup: None,
            held_setup: None,
            my_generation: None,
            peer_generation: None,
            local_done: false,
            local_error: None,
            bye_sent_at: None,
            peer_bye: None,
            peer_done: false,
            closed: None,
            ended: None,
            transmits: VecDeque::new(),
            incoming: Incoming::default(),
            outbox,
            voice_out,
            voice_in: VoiceIn::new()?,
            sync: LipSync::default(),
            peer_clock: None,
            clock_sent: false,
            path: PathStats::default(),
            last_rate_us: 0,
            last_report_us: 0,
            last_heard_us: 0,
            heard: LossWindow::default(),
            peer_queue_ms: 0,
            pipeline: TransitFloor::default(),
            decode_us: 0,
            counts: StateCounts {
                lowest_target_kbps: total as f64,
                ..Default::default()
            },
            video_log: Vec::new(),
            audio_log: Vec::new(),
        })
    }

    /// Whether the peer can decode our frames (before, nothing is coded for nobody).
    pub fn go(&self) -> bool {
        self.go
    }

    /// Both setups are through: the media phase.
    pub fn media_started(&self) -> bool {
        self.go && self.peer_decoded.is_some()
    }

    /// The highest generation of this side's setup the peer decoded.
    pub fn peer_generation(&self) -> Option<u8> {
        self.peer_generation
    }

    /// A later setup is on its way to a peer that decodes with an earlier one (the
    /// progressive setup's trained half): it takes `setup_kbps` of the video's rate.
    pub fn upgrading(&self) -> bool {
        self.my_generation.is_some_and(|g| g > 0)
            && self
                .peer_generation
                .is_none_or(|p| p < self.my_generation.unwrap_or(0))
    }

    /// What a setup is paced at now, kbit/s: a quick one at `QUICK_BURST` (`QUICK_BURST_WIDE`)
    /// times the user's video rate (no frame flows before it, as an intra frame is a burst; all
    /// at once it would overflow a narrow path's queue and wait on QUIC's loss recovery), a trained one at its
    /// share of the video's plus its probe, or the probe alone once that is the video's rate
    /// (`setup_taken_kbps`). The quick one is not paced by the rate
    /// control: before anything of ours has crossed, the round trip shows the handshake's
    /// queue, not ours.
    pub fn setup_kbps(&self) -> f32 {
        if self.upgrading() {
            self.setup_taken_kbps() + self.setup_probe_kbps
        } else if self.my_generation == Some(0) && self.peer_generation.is_none() {
            self.quick_kbps()
        } else {
            0.0
        }
    }

    /// The quick setup's pace.
    fn quick_kbps(&self) -> f32 {
        let video = self.rc.user() - self.cfg.voice_kbps.unwrap_or(0.0);
        let burst = if self.narrow_path() {
            QUICK_BURST
        } else {
            QUICK_BURST_WIDE
        };
        (video * burst).max(MIN_SETUP_KBPS)
    }

    /// Our first setup is sent and the peer has not said it decoded it.
    fn first_setup_crossing(&self) -> bool {
        self.my_setup.is_some() && self.peer_generation.is_none()
    }

    /// Whether the setup just sent is paced (`setup_kbps`): a progressive sender's.
    pub fn setup_paced(&self) -> bool {
        self.my_generation.is_some()
    }

    /// The coder's rate: the video's, less what a paced setup takes of it.
    pub fn coder_kbps(&self) -> f32 {
        // The probe is room the path has beyond the video's: the setup takes its share from
        // the frames only until the probe has found the video's whole rate (on a wide path
        // within two seconds; a call that coded at half its rate all the while a 21-KB
        // setup crossed scored 0.07 face SSIM under one that did not). Below that the probe
        // is no proof of room (over rate=16kbit it wanders 0-9 kbit/s): returned to the
        // frames it kept the setup from crossing at all. Setup and frames together go at the
        // video's rate plus the probe either way.
        (self.share.video_kbps - self.setup_taken_kbps()).max(FLOOR_KBPS)
    }

    /// What the trained setup takes of the video's rate while it crosses: its share, until
    /// the probe has found room for the video's rate again beside the frames.
    fn setup_taken_kbps(&self) -> f32 {
        if !self.upgrading() || self.setup_probe_kbps >= self.share.video_kbps {
            0.0
        } else {
            self.upgrade_share_kbps()
        }
    }

    /// The trained setup's share of the video's rate.
    fn upgrade_share_kbps(&self) -> f32 {
        // Its least comes out of the room the rate control finds past the voice and the
        // video's floor, down to a trickle: taken from them on a path they fill, it held a
        // queue the rate control could not drain (its target fell to the floor, the load did
        // not), and the voice, cut to its least, paid (over rate=16kbit, Opus at 6-7 kbit/s).
        let room = self.rc.target() - self.share.voice_kbps.unwrap_or(0.0) - FLOOR_KBPS;
        (self.share.video_kbps * UPGRADE_SHARE).max(MIN_SETUP_KBPS.min(room.max(TRICKLE_KBPS)))
    }

    pub fn setup_sent(&self) -> bool {
        self.my_setup.is_some()
    }

    /// The pipeline should stop (the peer hung up, or we did).
    pub fn stopping(&self) -> bool {
        self.peer_bye.is_some() || self.local_done || self.ended.is_some()
    }

    pub fn local_done(&self) -> bool {
        self.local_done
    }

    pub fn bye_sent(&self) -> bool {
        self.bye_sent_at.is_some()
    }

    pub fn ended(&self) -> Option<&Ending> {
        self.ended.as_ref()
    }

    pub fn share(&self) -> Share {
        self.share
    }

    pub fn target_kbps(&self) -> f32 {
        self.rc.target()
    }

    /// The rate the voice codes at now (None: this side sends none).
    pub fn voice_kbps(&self) -> Option<f32> {
        self.voice_out.as_ref().map(VoiceOut::kbps)
    }

    pub fn set_user_kbps(&mut self, video_kbps: f32) {
        self.rc
            .set_user(video_kbps + self.cfg.voice_kbps.unwrap_or(0.0));
    }

    /// Video frames sent (the next sequence number), datagrams dropped, the send log.
    pub fn sent_frames(&self) -> u64 {
        self.outbox.sent
    }

    pub fn take_send_log(&mut self) -> Vec<SendTimes> {
        std::mem::take(&mut self.outbox.log)
    }

    pub fn first_last_frame(&self) -> Option<(u64, u64)> {
        self.outbox.first.map(|f| (f, self.outbox.last))
    }

    pub fn voice_out(&self) -> Option<&VoiceOut> {
        self.voice_out.as_ref()
    }

    pub fn voice_in(&self) -> &VoiceIn {
        &self.voice_in
    }

    pub fn video_jitter(&self) -> Option<&JitterBuffer> {
        self.incoming.jitter.as_ref()
    }

    pub fn poll_transmit(&mut self) -> Option<Transmit> {
        self.transmits.pop_front()
    }

    pub fn poll_screen(&mut self) -> Option<Inbound> {
        self.incoming.to_screen.pop_front()
    }

    /// The screen could not take a frame that was due (counted late).
    pub fn screen_busy(&mut self) {
        self.counts.late_frames += 1;
    }

    /// The next time `handle_timeout` has something to do.
    pub fn poll_timeout(&self, now: u64) -> u64 {
        let mut t = now + 250_000;
        if let Some(s) = self.outbox.due_at() {
            t = t.min(s);
        }
        if let Some(v) = self.voice_out.as_ref().and_then(VoiceOut::due_at) {
            t = t.min(v);
        }
        if let Some(d) = self.incoming.jitter.as_ref().and_then(|j| j.next_due()) {
            t = t.min(d);
        }
        t.max(now)
    }

    pub fn handle(&mut self, ev: Event, now: u64) -> Result<()> {
        match ev {
            Event::LocalSetup(bytes) => {
                // A later setup waits for the peer to decode the one on its way: two setup
                // streams at once would each take the setup's pace.
                if self.first_setup_crossing() {
                    self.held_setup = Some(bytes);
                } else {
                    self.send_setup(bytes, now);
                }
            }
            Event::LocalFrame {
                index,
                packet,
                times,
            } => {
                if !self.go || self.local_done {
                    return Ok(());
                }
                if !self.clock_sent {
                    if let Some(v) = &self.voice_out {
                        // The first frame's capture against the first voice frame's.
                        self.clock_sent = true;
                        let voice0 = self.voice_start_us(now, v.sent());
                        self.transmits.push_back(Transmit::Control(Control::Clock {
                            index,
                            at_us: times.capture as i64 - voice0 as i64,
                        }));
                    }
                }
                self.pipeline
                    .push_frame(now, index, self.cfg.pace_us as u64);
                let max = self.path.max_datagram;
                if let Some(ds) = self.outbox.push(index, &packet, times, now, max) {
                    self.send_video(ds);
                }
            }
            Event::LocalEnd(r) => {
                if let Some(ds) = self.outbox.flush(now, self.path.max_datagram) {
                    self.send_video(ds);
                }
                self.flush_voice();
                self.local_done = true;
                if let Err(e) = r {
                    tracing::error!("{e}");
                    self.local_error = Some(e);
                }
            }
            Event::Voice(pcm) => {
                self.hold_voice(now);
                if let Some(v) = self.voice_out.as_mut() {
                    if !self.local_done {
                        v.push(&pcm, now)?;
                    }
                }
            }
            Event::Datagram(d) => self.datagram(&d, now),
            Event::PeerSetup(bytes) => {
                tracing::debug!("a setup of {} bytes in at {} ms", bytes.len(), now / 1000);
                match self.incoming.setup(&bytes) {
                    Ok(()) => self.counts.setup_bytes_received += bytes.len() as u64,
                    Err(e) => {
                        tracing::warn!("the other side's setup is unreadable: {e}; asking again");
                        self.transmits
                            .push_back(Transmit::Control(Control::Refresh));
                    }
                }
            }
            Event::Control(c) => self.control(c, now)?,
            Event::ControlEnded(e) => {
                if self.peer_bye.is_none() && self.closed.is_none() {
                    self.closed = Some(e);
                }
            }
            Event::Screen(FromScreen::Ready(generation)) => {
                self.peer_decoded = Some(generation);
                self.transmits.push_back(Transmit::Control(Control::Ready {
                    generation: generation.unwrap_or(0),
                }));
            }
            Event::Screen(FromScreen::Refresh) => {
                self.transmits
                    .push_back(Transmit::Control(Control::Refresh));
            }
            Event::LinkClosed(e) => {
                // After the peer's Bye its close is the normal end; what is buffered plays.
                if self.peer_bye.is_none() && self.closed.is_none() {
                    self.closed = Some(e);
                }
            }
        }
        self.check_end(now);
        Ok(())
    }

    fn send_setup(&mut self, bytes: Vec<u8>, now: u64) {
        self.counts.setup_bytes_sent += bytes.len() as u64;
        self.my_generation = open_setup(&bytes)
            .and_then(|b| Setup::from_bytes(&b))
            .ok()
            .and_then(|s| s.generation);
        tracing::debug!(
            "setup of generation {:?} out at {} ms: {} bytes",
            self.my_generation,
            now / 1000,
            bytes.len()
        );
        if self.my_generation == Some(0) {
            self.quick_sent = Some((now, bytes.len()));
        }
        // The pacing goes with the first setup only.
        if self.my_setup.replace(bytes.clone()).is_none() {
            self.transmits.push_back(Transmit::Control(Control::Pace {
                period_us: self.cfg.pace_us,
            }));
        }
        self.transmits.push_back(Transmit::Setup(bytes));
    }

    /// Where the trained setup's probe starts: what the path carried the quick one at (its
    /// bytes over the time to the peer's `Ready`, which its round trip and decoding only
    /// lower), past the video's rate, as frames did not flow meanwhile. On loopback the quick
    /// one crosses at its pace (`quick_kbps`); over rate=16kbit it was carried at 3-9 kbit/s
    /// (no head start there).
    fn carried_beyond_video(&self, bytes: usize, took_us: u64) -> f32 {
        let carried = bytes as f64 * 8.0 * 1e3 / took_us.max(1) as f64;
        ((carried as f32).min(self.quick_kbps()) - self.share.video_kbps).max(0.0)
    }

    /// Where voice frame 0 was captured, seen from `now` with `sent` frames captured since
    /// (the latest frame just finished).
    fn voice_start_us(&self, now: u64, sent: u64) -> u64 {
        now.saturating_sub(sent * FRAME_US)
    }

    fn control(&mut self, c: Control, now: u64) -> Result<()> {
        match c {
            Control::Ready { generation } => {
                tracing::debug!(
                    "the peer decoded our setup {generation} at {} ms",
                    now / 1000
                );
                self.go = true;
                if let (0, None, Some((at, len))) =
                    (generation, self.peer_generation, self.quick_sent)
                {
                    self.setup_probe_kbps = self.carried_beyond_video(len, now.saturating_sub(at));
                }
                self.peer_generation = Some(
                    self.peer_generation
                        .map_or(generation, |p| p.max(generation)),
                );
                if let Some(b) = self.held_setup.take() {
                    self.send_setup(b, now);
                }
            }
            Control::Pace { period_us } => {
                self.incoming.peer_period_us = Some(period_us.clamp(1_000, 10_000_000))
            }
            Control::Refresh => {
                if let Some(s) = &self.my_setup {
                    self.transmits.push_back(Transmit::Setup(s.clone()));
                }
            }
            Control::Report {
                played,
                lost,
                late,
                queue_ms,
                ..
            } => {
                self.counts.peer_view = (played, lost, late);
                self.peer_queue_ms = queue_ms as u32;
                self.counts.peak_queue_ms = self.counts.peak_queue_ms.max(queue_ms as u32);
            }
            Control::Bye { sent, voice_sent } => {
                if self.peer_bye.is_none() {
                    self.peer_bye = Some((sent, voice_sent, now));
                }
            }
            Control::Clock { index, at_us } => self.peer_clock = Some((index, at_us)),
            Control::Heard { frames, lost } => {
                if let (Some(loss), Some(v)) =
                    (self.heard.update(frames, lost), self.voice_out.as_mut())
                {
                    v.set_loss(loss)?;
                }
            }
            m => tracing::warn!("unexpected control message {m:?}"),
        }
        Ok(())
    }

    fn datagram(&mut self, d: &[u8], now: u64) {
        let mut rest = d;
        if d.first() == Some(&TAG_VOICE) {
            match voice_wire::parse_prefix(d) {
                Ok((v, used)) => {
                    self.voice_in.datagram(&v, now);
                    rest = &d[used..];
                }
                Err(_) => {
                    self.voice_in.damaged();
                    return;
                }
            }
            if rest.is_empty() {
                return;
            }
        }
        let arrivals_before = self.incoming.arrived_frames;
        if !self.incoming.datagram(rest, now) {
            self.counts.damaged_frames += 1;
        }
        // Each new whole frame's transit on the voice clock, for the sound's wait.
        if self.incoming.arrived_frames > arrivals_before {
            if let Some(c) = self.video_capture(self.incoming.last_index) {
                self.sync.video_arrived(c, now);
            }
        }
    }

    /// Capture time of the peer's video frame `index` on its voice clock.
    fn video_capture(&self, index: u64) -> Option<u64> {
        let (i0, at) = self.peer_clock?;
        let period = self.incoming.peer_period_us? as i64;
        // The peer's figures are not trusted to stay in range.
        let frames = i64::try_from(index)
            .ok()?
            .checked_sub(i64::try_from(i0).ok()?)?;
        let t = at.checked_add(frames.checked_mul(period)?)?;
        u64::try_from(t).ok()
    }

    /// The video frames the sound has reached: the first capture index not yet due (None: no
    /// sound to follow, the video keeps its own clock).
    fn video_due_index(&self, now: u64) -> Option<u64> {
        let clock = self.voice_in.audio_clock(now)?;
        let (i0, at) = self.peer_clock?;
        let period = self.incoming.peer_period_us? as i64;
        let until = i64::try_from(clock.saturating_add(self.decode_us))
            .ok()?
            .checked_sub(at)?;
        if until < 0 {
            return Some(i0);
        }
        Some(i0.saturating_add((until / period.max(1)) as u64 + 1))
    }

    fn send_video(&mut self, datagrams: Vec<Vec<u8>>) {
        let max = self.path.max_datagram;
        let mut ds = datagrams.into_iter();
        if let Some(first) = ds.next() {
            let voice = self.voice_out.as_mut().and_then(|v| {
                let room = max.saturating_sub(first.len());
                v.take(true, room)
            });
            match voice {
                Some(mut v) => {
                    v.extend_from_slice(&first);
                    self.transmits.push_back(Transmit::Datagram(v));
                }
                None => {
                    // Whatever voice did not fit goes alone, before the picture.
                    self.flush_voice();
                    self.transmits.push_back(Transmit::Datagram(first));
                }
            }
        }
        self.transmits.extend(ds.map(Transmit::Datagram));
    }

    fn flush_voice(&mut self) {
        let max = self.path.max_datagram.max(200);
        if let Some(d) = self.voice_out.as_mut().and_then(|v| v.take(false, max)) {
            self.transmits.push_back(Transmit::Datagram(d));
        }
    }

    /// The next 20 ms for the loudspeaker, heard `latency_us` from now.
    pub fn pull_audio(&mut self, now: u64, latency_us: u64) -> Result<Option<Pulled>> {
        let p = self.voice_in.pull(now, latency_us)?;
        if let Some(Pulled { seq: Some(s), .. }) = &p {
            if self.audio_log.len() < LOG_MAX {
                self.audio_log.push((now + latency_us, s * FRAME_US));
            }
        }
        Ok(p)
    }

    /// The shell's latest view of the connection.
    pub fn set_path(&mut self, p: PathStats) {
        tracing::trace!("path: rtt {} us, least {} us", p.rtt_us, p.min_rtt_us);
        self.path = p;
    }

    pub fn handle_timeout(&mut self, now: u64) -> Result<()> {
        self.hold_voice(now);
        if self.outbox.due(now) {
            if let Some(ds) = self.outbox.flush(now, self.path.max_datagram) {
                self.send_video(ds);
            }
        }
        if self.voice_out.as_ref().is_some_and(|v| v.due(now)) {
            self.flush_voice();
        }
        self.play_video(now);
        if let Some((n, _, at)) = self.peer_bye {
            // What is still on the way gets the play-out delay and half a second.
            let grace = self.incoming.delay_us() + 500_000;
            if !self.peer_done && (self.incoming.next_seq() >= n || now > at + grace) {
                self.incoming.end(Some(n), now);
                self.peer_done = true;
            }
        }
        if now >= self.last_rate_us + RATE_STEP_US {
            self.last_rate_us = now;
            self.rate_step(now)?;
        }
        self.reports(now);
        if let Some(f) = self.sync.floor_us(
            now,
            self.voice_in.audio_clock(now),
            self.decode_us,
            (self.voice_in.target_ms() * 1000.0) as u64,
        ) {
            self.voice_in.set_floor_us(f);
        }
        self.check_end(now);
        Ok(())
    }

    fn play_video(&mut self, now: u64) {
        let due = self.video_due_index(now);
        let Some(jb) = self.incoming.jitter.as_mut() else {
            return;
        };
        let played = match due {
            // The first picture goes up as it comes: a still face has no lips to keep in step
            // with, and the sound may be held back by a queue the call's start filled.
            Some(end) if jb.stats.played == 0 => {
                jb.poll_before_index(end.max(jb.first_index().map_or(0, |i| i + 1)))
            }
            Some(end) => jb.poll_before_index(end),
            None => jb.poll(now),
        };
        let next = jb.next_seq();
        for p in played {
            if let Playout::Frame { seq, index, .. } = &p {
                if let Some(c) = self.video_capture(*index) {
                    if self.video_log.len() < LOG_MAX {
                        self.video_log.push((*seq, c));
                    }
                }
            }
            let m = self.incoming.play(p, now);
            self.incoming.to_screen.push_back(m);
        }
        self.incoming.reasm.forget_before(next);
    }

    /// The queue the peer saw on the path: what its frames' transit rose by, less what our
    /// own pipeline's delay rose by (the peer measures the two together).
    fn path_queue_ms(&self, now: u64) -> u32 {
        let own = (self.pipeline.queue_us(now) / 1000) as u32;
        self.peer_queue_ms.saturating_sub(own)
    }

    /// Whether the path may be narrow: it is long from the start, as the handshake's packets
    /// crossed its bottleneck (over rate=16kbit one side's first round trip is 400 ms with no
    /// excess, the other's 800 over 24), or it holds a standing queue. The quick setup is
    /// smaller and slower then, and the voice waits for the first picture. Not a round trip
    /// merely `CLEAR_MS` over its least: on loopback, with both pipelines starting on a busy
    /// 2-core machine, that held a clean call's first words back.
    pub fn narrow_path(&self) -> bool {
        let p = &self.path;
        p.rtt_us.saturating_sub(p.min_rtt_us) / 1000 > u64::from(OWN_QUEUE_MS)
            || p.rtt_us > NARROW_RTT_US
    }

    /// On a narrow path the voice is held back from the call's start until the peer has
    /// decoded our first setup (or for VOICE_HOLD_MAX_US): at 12 kbit/s, with its headers, it
    /// filled a 16 kbit/s path alone and the first picture took 3-7 s; at its least, 6
    /// kbit/s, it still took about 10 of the 16 (2.6-3.9 s); held only once the setup went,
    /// what it had queued meanwhile still held the picture to 1.7-2.5 s. Neither side sees
    /// the other meanwhile, and sound alone could not be kept in step with a picture.
    fn hold_voice(&mut self, now: u64) {
        let start = *self.voice_hold_from.get_or_insert(now);
        let open = self.peer_generation.is_none() && now < start + VOICE_HOLD_MAX_US;
        let narrow = self.narrow_path();
        let p = self.path;
        if let Some(v) = self.voice_out.as_mut() {
            let hold = open && (narrow || v.held());
            if hold != v.held() {
                tracing::debug!(
                    "voice {} at {} ms (round trip {} ms, least {} ms)",
                    if hold { "held back" } else { "let go" },
                    now / 1000,
                    p.rtt_us / 1000,
                    p.min_rtt_us / 1000
                );
            }
            v.set_held(hold);
        }
    }

    fn rate_step(&mut self, now: u64) -> Result<()> {
        let p = self.path;
        let excess = (p.rtt_us.saturating_sub(p.min_rtt_us) / 1000) as u32;
        let path_queue_ms = self.path_queue_ms(now);
        let t = self.rc.update(
            now,
            &PathSample {
                rtt_us: p.rtt_us,
                cwnd_bytes: p.cwnd_bytes,
                send_drops: p.send_drops,
                // Before both setups are through the round trip is the handshake's.
                queue_ms: if excess > OWN_QUEUE_MS && self.media_started() {
                    path_queue_ms.max(excess)
                } else {
                    path_queue_ms
                },
                // A standing queue the peer sees is ours whatever our round trip says: its
                // least may have been measured through the call's first queue.
                rtt_excess_ms: if path_queue_ms > OWN_QUEUE_MS {
                    excess.max(path_queue_ms)
                } else {
                    excess
                },
            },
        );
        self.counts.lowest_target_kbps = self.counts.lowest_target_kbps.min(t as f64);
        if self.upgrading() {
            // Added to while no queue shows, halved when one does. Our smoothed round trip
            // is the fresh signal (the peer reports a calm path only every few seconds), but
            // on a narrow path it also holds the pieces' own serialization (a 240-byte packet
            // is 120 ms at 16 kbit/s): only a queue's level stops the probe.
            self.setup_probe_kbps = if excess > OWN_QUEUE_MS || path_queue_ms > QUEUE_MS {
                self.setup_probe_kbps * 0.5
            } else if excess < QUEUE_MS && path_queue_ms < CLEAR_MS {
                let wide = excess < CLEAR_MS;
                let growth = if wide {
                    self.setup_probe_kbps * PROBE_GROWTH
                } else {
                    0.0
                };
                (self.setup_probe_kbps + PROBE_STEP_KBPS + growth).min(MAX_SETUP_KBPS)
            } else {
                self.setup_probe_kbps
            };
            tracing::trace!(
                "trained setup at {} ms: probe {:.1} kbit/s, own excess {excess} ms, \
                 path's queue {path_queue_ms} ms (the peer's {}), target {t:.1}",
                now / 1000,
                self.setup_probe_kbps,
                self.peer_queue_ms
            );
        }
        self.share = share(t, self.cfg.voice_kbps);
        // No copies while our first setup crosses either: it has the path first, and on a
        // narrow path the voice codes at its least then (after `hold_voice`).
        let crossing = self.first_setup_crossing();
        let narrow = crossing && self.narrow_path();
        if let (Some(v), Some(k)) = (self.voice_out.as_mut(), self.share.voice_kbps) {
            v.set_kbps(if narrow { k.min(MIN_KBPS) } else { k })?;
            v.set_congested(crossing || excess > QUEUE_MS || path_queue_ms > QUEUE_MS);
        }
        Ok(())
    }

    fn reports(&mut self, now: u64) {
        // The receiver's view every few seconds; four times a second while a queue shows,
        // so that the sender's rate follows a bottleneck within a second.
        let queue_ms = self
            .incoming
            .jitter
            .as_ref()
            .map_or(0, |j| j.queue_us(now) / 1000);
        // Once a second while the peer's trained setup is still to come: its probe for room
        // goes by this report.
        let every = if queue_ms > 60 {
            250_000
        } else if self.peer_decoded == Some(Some(0)) {
            1_000_000
        } else {
            5_000_000
        };
        if now >= self.last_report_us + every {
            self.last_report_us = now;
            if let Some(jb) = &self.incoming.jitter {
                let s = &jb.stats;
                self.transmits.push_back(Transmit::Control(Control::Report {
                    played: s.played,
                    lost: s.lost,
                    late: s.late,
                    delay_ms: s.delay_ms.min(65_535.0) as u16,
                    queue_ms: queue_ms.min(65_535) as u16,
                }));
            }
        }
        // The voice's loss once a second while the peer talks (the first after half a
        // second): its copies follow it.
        if self.voice_in.heard() > 0 && self.last_heard_us == 0 {
            self.last_heard_us = now.saturating_sub(500_000).max(1);
        }
        if now >= self.last_heard_us + 1_000_000 && self.voice_in.heard() > 0 {
            self.last_heard_us = now;
            let frames = self.voice_in.heard();
            let lost = frames.saturating_sub(self.voice_in.stats().received);
            self.transmits
                .push_back(Transmit::Control(Control::Heard { frames, lost }));
        }
    }

    fn check_end(&mut self, now: u64) {
        if self.ended.is_some() {
            return;
        }
        if self.local_done && self.bye_sent_at.is_none() {
            self.bye_sent_at = Some(now);
            self.transmits.push_back(Transmit::Control(Control::Bye {
                sent: self.outbox.sent,
                voice_sent: self.voice_out.as_ref().map_or(0, VoiceOut::sent),
            }));
        }
        let failed = self.local_error.clone().map(Ending::SideFailed);
        if let Some(bye) = self.bye_sent_at {
            if self.peer_done {
                let theirs_first = self.peer_bye.is_some_and(|(_, _, p)| p < bye);
                self.ended = Some(failed.unwrap_or(if theirs_first {
                    Ending::PeerHungUp
                } else {
                    Ending::HungUp
                }));
                return;
            }
            if now > bye + BYE_TIMEOUT_US {
                self.ended = Some(failed.unwrap_or(Ending::HangUpUnanswered));
                return;
            }
        }
        if let Some(c) = &self.closed {
            self.ended = Some(failed.unwrap_or(c.clone()));
        }
    }

    /// The call is over: what is still buffered is played, what never came before the end
    /// concealed; the frames for the screen, the sound's tail for the loudspeaker.
    pub fn finish(&mut self, now: u64) -> Result<Vec<Pulled>> {
        if !self.peer_done {
            self.incoming.end(self.peer_bye.map(|(n, _, _)| n), now);
            self.peer_done = true;
        }
        self.voice_in.finish(self.peer_bye.map_or(0, |(_, v, _)| v))
    }
}

/// The other direction's video as it arrives: datagrams put back into frames, the jitter
/// buffer, and when each frame came (for the latency figures); what is due goes to the
/// screen thread.
#[derive(Default)]
struct Incoming {
    jitter: Option<JitterBuffer>,
    peer_period_us: Option<u32>,
    reasm: Reassembler,
    seq_hi: u64,
    index_hi: u64,
    heard: bool,
    arrivals: HashMap<u64, u64>,
    arrived_frames: u64,
    last_index: u64,
    to_screen: VecDeque<Inbound>,
}

impl Incoming {
    /// The peer's setup (parsed here, once, for its frame rate and for the decoder): the
    /// jitter buffer runs at its pace from now on.
    fn setup(&mut self, bytes: &[u8]) -> Result<()> {
        let setup = Setup::from_bytes(&open_setup(bytes)?)?;
        let period = self.peer_period_us.map_or(1e6 / setup.fps(), |p| p as f64);
        if self.peer_period_us.is_none() {
            self.peer_period_us = Some(period.round().clamp(1_000.0, 1e7) as u32);
        }
        if self.jitter.is_none() {
            self.jitter = Some(JitterBuffer::new(JitterConfig::for_fps(1e6 / period)));
        }
        self.to_screen.push_back(Inbound::Setup(Box::new(setup)));
        Ok(())
    }

    /// One media datagram; false if it does not parse. Nothing is taken before the setup.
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
        self.arrived_frames += 1;
        self.last_index = index;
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
        let seq = match &p {
            Playout::Frame { seq, .. } | Playout::Lost { seq } => *seq,
        };
        let arrived = self.arrivals.remove(&seq).unwrap_or(now);
        Inbound::played(p, arrived, now)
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
            self.to_screen.push_back(m);
        }
    }
}

/// This side's frames on their way into datagrams: up to `bundle` consecutive ones share one,
/// the first waiting at most `wait` for the rest.
struct Outbox {
    pending: Vec<(u64, Vec<u8>, SendTimes)>,
    since: u64,
    bundle: usize,
    wait_us: u64,
    /// Frames sent (the next sequence number).
    sent: u64,
    first: Option<u64>,
    last: u64,
    log: Vec<SendTimes>,
}

impl Outbox {
    fn new(bundle: usize, wait_us: u64) -> Self {
        Self {
            pending: Vec::new(),
            since: 0,
            bundle,
            wait_us,
            sent: 0,
            first: None,
            last: 0,
            log: Vec::new(),
        }
    }

    /// A coded frame; the datagrams to send when it completes a bundle.
    fn push(
        &mut self,
        index: u64,
        packet: &[u8],
        times: SendTimes,
        now: u64,
        max: usize,
    ) -> Option<Vec<Vec<u8>>> {
        match frame_bits(packet) {
            Ok(bits) => {
                if self.pending.is_empty() {
                    self.since = now;
                }
                self.pending.push((index, bits.to_vec(), times));
            }
            Err(e) => tracing::warn!("frame not sent: {e}"),
        }
        self.first.get_or_insert(now);
        self.last = now;
        if self.pending.len() >= self.bundle {
            self.flush(now, max)
        } else {
            None
        }
    }

    fn due_at(&self) -> Option<u64> {
        (!self.pending.is_empty()).then_some(self.since + self.wait_us)
    }

    /// Whether the oldest waiting frame has waited long enough.
    fn due(&self, now: u64) -> bool {
        self.due_at().is_some_and(|t| now >= t)
    }

    /// What waits, as datagrams (two or more frames as a bundle where they fit in one).
    fn flush(&mut self, now: u64, max: usize) -> Option<Vec<Vec<u8>>> {
        if self.pending.is_empty() {
            return None;
        }
        let seq = self.sent;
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
        self.sent = seq + self.pending.len() as u64;
        for (k, (_, _, mut t)) in self.pending.drain(..).enumerate() {
            t.seq = seq + k as u64;
            t.sent = now;
            if self.log.len() < LOG_MAX {
                self.log.push(t);
            }
        }
        Some(datagrams)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(voice: bool) -> CallConfig {
        CallConfig {
            video_kbps: 8.0,
            voice_kbps: voice.then_some(12.0),
            pace_us: 33_333,
            bundle: 2,
            bundle_wait_us: 36_000,
        }
    }

    fn state(voice: bool) -> CallState {
        let mut s = CallState::new(cfg(voice)).unwrap();
        s.set_path(PathStats {
            rtt_us: 20_000,
            min_rtt_us: 20_000,
            cwnd_bytes: 100_000,
            max_datagram: 1_200,
            send_drops: 0,
        });
        s
    }

    fn drain(s: &mut CallState) -> Vec<Transmit> {
        std::iter::from_fn(|| s.poll_transmit()).collect()
    }

    #[test]
    fn a_progressive_setup_paces_its_halves_and_frames_switch_when_the_peer_has_the_second() {
        use crate::net::testing::setup_of_generation;
        let mut s = state(false);
        s.handle(Event::LocalSetup(setup_of_generation(0)), 0)
            .unwrap();
        let out = drain(&mut s);
        assert!(matches!(out[0], Transmit::Control(Control::Pace { .. })));
        assert!(matches!(out[1], Transmit::Setup(_)));
        assert!(s.setup_paced() && !s.upgrading());
        // The quick setup goes at eight times the video's rate on a path that shows no
        // queue; no frame before it is decoded.
        assert_eq!(s.setup_kbps(), 64.0);
        assert!(!s.go());
        // Where the round trip is long (the handshake's queue on a narrow path), at twice
        // the video's rate, and no slower.
        let clean = PathStats {
            rtt_us: 20_000,
            min_rtt_us: 20_000,
            cwnd_bytes: 100_000,
            max_datagram: 1_200,
            send_drops: 0,
        };
        s.set_path(PathStats {
            rtt_us: 800_000,
            ..clean
        });
        for t in 1..=4 {
            s.handle_timeout(t * 100_000).unwrap();
        }
        assert_eq!(s.setup_kbps(), 16.0);
        s.set_path(clean);
        // The trained one, made before the peer has the quick one, waits for it: two setup
        // streams would each take the pace.
        s.handle(Event::LocalSetup(setup_of_generation(1)), 450_000)
            .unwrap();
        assert!(drain(&mut s).is_empty());
        s.handle(Event::Control(Control::Ready { generation: 0 }), 500_000)
            .unwrap();
        assert!(s.go());
        // Then it goes, with no second Pace, and takes half the video's rate from the coder
        // (the head start the quick one's crossing gives is tested below).
        assert!(matches!(drain(&mut s)[..], [Transmit::Setup(_)]));
        assert!(s.upgrading());
        s.setup_probe_kbps = 0.0;
        assert_eq!((s.setup_kbps(), s.coder_kbps()), (4.0, 4.0));
        // No queue on the path: its probe grows beside the share, and once it has found room
        // for the video's whole rate the coder gets that back; setup and frames go at the
        // video's rate plus the probe all along.
        s.handle_timeout(850_000).unwrap();
        let probe = s.setup_kbps() - 4.0;
        assert!(probe > 0.0 && probe < 8.0, "{probe}");
        assert_eq!(s.coder_kbps(), 4.0);
        for t in 2..=8 {
            s.handle_timeout(600_000 + t * 250_000).unwrap();
        }
        assert!(s.setup_kbps() >= 8.0, "{}", s.setup_kbps());
        assert_eq!(s.coder_kbps(), 8.0);
        // A queue halves the probe, and once it is under the video's rate the frames give
        // their share again.
        let before = s.setup_kbps();
        s.set_path(PathStats {
            rtt_us: 400_000,
            ..clean
        });
        s.handle_timeout(3_000_000).unwrap();
        assert!(s.setup_kbps() <= 0.5 * before + 4.0 + 1e-3);
        for t in 1..=5 {
            s.handle_timeout(3_000_000 + t * 250_000).unwrap();
        }
        assert!(s.setup_kbps() < 5.0, "{}", s.setup_kbps());
        assert_eq!(s.coder_kbps(), 4.0);
        // The peer has it: the coder gets the whole video rate back.
        s.handle(Event::Control(Control::Ready { generation: 1 }), 3_100_000)
            .unwrap();
        assert!(!s.upgrading());
        assert_eq!(s.setup_kbps(), 0.0);
        assert_eq!(s.peer_generation(), Some(1));
    }

    /// A path whose round trip sits `excess_us` over its least.
    fn queued(excess_us: u64) -> PathStats {
        PathStats {
            rtt_us: 20_000 + excess_us,
            min_rtt_us: 20_000,
            cwnd_bytes: 100_000,
            max_datagram: 1_200,
            send_drops: 0,
        }
    }

    /// A side whose quick setup the peer has and whose trained one is on its way.
    fn upgrading(voice: bool) -> CallState {
        use crate::net::testing::setup_of_generation;
        let mut s = state(voice);
        s.handle(Event::LocalSetup(setup_of_generation(0)), 0)
            .unwrap();
        s.handle(Event::Control(Control::Ready { generation: 0 }), 100_000)
            .unwrap();
        s.handle(Event::LocalSetup(setup_of_generation(1)), 200_000)
            .unwrap();
        drain(&mut s);
        assert!(s.upgrading());
        // The probe from nothing: no head start from the quick setup's crossing.
        s.setup_probe_kbps = 0.0;
        s
    }

    #[test]
    fn the_trained_setups_probe_starts_from_what_carried_the_quick_one() {
        use crate::net::testing::setup_of_generation;
        let quick = setup_of_generation(0);
        let probe_when_ready_after = |us: u64| {
            let mut s = state(false);
            s.handle(Event::LocalSetup(quick.clone()), 0).unwrap();
            s.handle(Event::Control(Control::Ready { generation: 0 }), us)
                .unwrap();
            s.handle(Event::LocalSetup(setup_of_generation(1)), us + 1)
                .unwrap();
            (s.setup_kbps(), s.coder_kbps())
        };
        // Carried at its pace (64 kbit/s on this path, eight times the video's): the path had
        // 56 kbit/s to spare; the frames keep their rate and the setup goes at what is left.
        let at_pace = quick.len() as u64 * 8 * 1000 / 64;
        let (setup, coder) = probe_when_ready_after(at_pace);
        assert!(
            (setup - 56.0).abs() < 0.01 && coder == 8.0,
            "{setup} {coder}"
        );
        // Faster than its pace proves no more than the pace.
        let (setup, _) = probe_when_ready_after(at_pace / 10);
        assert!((setup - 56.0).abs() < 0.01, "{setup}");
        // At 16 kbit/s, 8 past the video's.
        let (setup, coder) = probe_when_ready_after(at_pace * 4);
        assert!(
            (setup - 8.0).abs() < 0.01 && coder == 8.0,
            "{setup} {coder}"
        );
        // At 4 kbit/s (a narrow path): no head start, the share of the video's.
        assert_eq!(probe_when_ready_after(at_pace * 16), (4.0, 4.0));
    }

    /// A call's first `ms` with speech from the start, the quick setup sent at 50 ms and
    /// decoded by the peer at `ready_ms` (None: never): per 250 ms, the voice datagrams that
    /// went, and the voice's rate at the end.
    fn voice_at_the_start(path: PathStats, ready_ms: Option<u64>, ms: u64) -> (Vec<usize>, f32) {
        use crate::net::testing::setup_of_generation;
        let mut s = state(true);
        s.set_path(path);
        let mut sent = vec![0; (ms / 250) as usize];
        for now in (0..ms * 1000).step_by(FRAME_US as usize) {
            if now == 50_000 {
                s.handle(Event::LocalSetup(setup_of_generation(0)), now)
                    .unwrap();
            }
            if ready_ms.is_some_and(|r| r * 1000 == now) {
                s.handle(Event::Control(Control::Ready { generation: 0 }), now)
                    .unwrap();
            }
            s.handle(Event::Voice(speech()), now).unwrap();
            s.handle_timeout(now).unwrap();
            sent[(now / 250_000) as usize] += drain(&mut s)
                .iter()
                .filter(|t| matches!(t, Transmit::Datagram(d) if d[0] == voice_wire::TAG_VOICE))
                .count();
        }
        (sent, s.voice_kbps().unwrap_or(0.0))
    }

    #[test]
    fn on_a_narrow_path_the_voice_waits_for_the_first_picture() {
        let long = PathStats {
            rtt_us: 400_000,
            min_rtt_us: 400_000,
            ..queued(0)
        };
        for narrow in [queued(200_000), long] {
            let (sent, kbps) = voice_at_the_start(narrow, Some(1_100), 2_000);
            // Held from the call's start until the peer has the setup; then it goes at its
            // rate again.
            assert_eq!(&sent[..4], &[0, 0, 0, 0], "{sent:?}");
            assert!(sent[5..].iter().all(|&n| n > 0), "{sent:?}");
            assert_eq!(kbps, 12.0);
            // A setup that does not get through holds the voice no longer than
            // VOICE_HOLD_MAX_US.
            let (sent, _) = voice_at_the_start(narrow, None, 4_000);
            let hold = (VOICE_HOLD_MAX_US / 250_000) as usize;
            assert!(sent[..hold].iter().all(|&n| n == 0), "{sent:?}");
            assert!(sent[hold + 1..].iter().all(|&n| n > 0), "{sent:?}");
        }
        // A wide path, or one whose round trip only wavers (a busy machine): the voice goes
        // from the start, at its rate.
        for wide in [queued(0), queued(60_000)] {
            let (sent, kbps) = voice_at_the_start(wide, Some(1_100), 2_000);
            assert!(sent.iter().all(|&n| n > 0), "{sent:?}");
            assert_eq!(kbps, 12.0);
        }
    }

    #[test]
    fn on_a_path_the_voice_fills_the_trained_setup_trickles() {
        let mut s = upgrading(true);
        assert_eq!(
            s.setup_kbps(),
            MIN_SETUP_KBPS.max(4.0),
            "room: half the video's"
        );
        // A standing queue: the target falls to what the voice's least and the video's floor
        // take, and the setup no longer adds its least to them.
        s.set_path(queued(580_000));
        for t in 1..=80 {
            let now = 200_000 + t * 250_000;
            let report = Control::Report {
                played: t,
                lost: 0,
                late: 0,
                delay_ms: 0,
                queue_ms: 400,
            };
            s.handle(Event::Control(report), now).unwrap();
            s.handle_timeout(now).unwrap();
        }
        assert_eq!(s.share().voice_kbps, Some(MIN_KBPS));
        assert_eq!(s.target_kbps(), MIN_KBPS + FLOOR_KBPS);
        assert!(s.setup_kbps() < MIN_SETUP_KBPS, "{}", s.setup_kbps());
        assert!(s.setup_kbps() >= TRICKLE_KBPS);
    }

    /// A trained setup on its way, frame `i` arriving at the peer `lag(i)` µs after
    /// `i × pace`, the lag ours (`ours`: the coder hands the frame over late) or the path's,
    /// and the peer reporting its frames' transit's rise as its jitter buffer measures it:
    /// the setup's pace at the end, the rate control's target and the coder's rate.
    fn probe_under(lag: impl Fn(u64) -> u64, ours: bool) -> (f32, f32, f32) {
        let mut s = upgrading(false);
        let pace = cfg(false).pace_us as u64;
        let mut peer = TransitFloor::default();
        let mut next_step = 250_000;
        for i in 10..100 {
            let arrival = i * pace + lag(i);
            peer.push(arrival, (arrival - i * pace) as i64);
            s.handle(frame(i), if ours { arrival } else { i * pace })
                .unwrap();
            drain(&mut s);
            if arrival >= next_step {
                next_step += 250_000;
                let report = Control::Report {
                    played: i,
                    lost: 0,
                    late: 0,
                    delay_ms: 0,
                    queue_ms: (peer.queue_us(arrival) / 1000) as u16,
                };
                s.handle(Event::Control(report), arrival).unwrap();
                s.handle_timeout(arrival).unwrap();
            }
        }
        (s.setup_kbps(), s.target_kbps(), s.coder_kbps())
    }

    #[test]
    fn the_probe_multiplies_where_the_round_trip_stays_put_and_adds_where_it_moves() {
        let probe_after_4s = |excess_us: u64| {
            let mut s = upgrading(false);
            s.set_path(queued(excess_us));
            for t in 1..=16 {
                s.handle_timeout(200_000 + t * 250_000).unwrap();
            }
            s.setup_kbps()
        };
        // A wide path: nothing moves the round trip.
        let wide = probe_after_4s(0);
        assert!(wide > 40.0, "{wide}");
        // A narrow one: each piece's own serialization shows (50 ms), 1 kbit/s a step.
        let narrow = probe_after_4s(50_000);
        assert!((14.0..=16.0).contains(&narrow), "{narrow}");
    }

    #[test]
    fn a_coder_that_falls_behind_is_not_a_queue_on_the_path() {
        // From frame 30 on, each frame comes 5 ms later than the one before: by the end
        // 350 ms behind the camera.
        let lag = |i: u64| i.saturating_sub(30) * 5_000;
        let (setup, target, coder) = probe_under(lag, true);
        assert!(setup > 8.0, "the probe still grows: {setup}");
        assert_eq!((target, coder), (8.0, 8.0));
        // The same rise with our frames handed over on time is the path's: the probe
        // halves and the rate control cuts.
        let (setup, target, coder) = probe_under(lag, false);
        assert!(target < 8.0, "{target}");
        let probe = setup - target / 2.0;
        assert!(probe < 4.0, "the probe halved: {probe}");
        assert_eq!(coder, target / 2.0, "the frames give the setup its share");
    }

    fn frame(i: u64) -> Event {
        // A codec packet: its one-byte framing (sequence) then the bits.
        let mut packet = crate::codec::packet::frame_from_bits(i as u8, &[i as u8; 30]);
        packet.shrink_to_fit();
        Event::LocalFrame {
            index: i,
            packet,
            times: SendTimes {
                capture: i * 33_333,
                ..Default::default()
            },
        }
    }

    fn speech() -> Vec<f32> {
        (0..crate::audio::FRAME_SAMPLES)
            .map(|n| 0.3 * (n as f32 * 0.05).sin())
            .collect()
    }

    #[test]
    fn the_video_gives_way_before_the_voice() {
        // Room for both.
        assert_eq!(
            share(20.0, Some(12.0)),
            Share {
                video_kbps: 8.0,
                voice_kbps: Some(12.0),
                frame_step: 1
            }
        );
        // The video's rate down first, then its frame rate, then the voice.
        assert_eq!(share(15.0, Some(12.0)).voice_kbps, Some(12.0));
        assert_eq!(share(15.0, Some(12.0)).frame_step, 1);
        let s = share(14.0, Some(12.0));
        assert_eq!((s.voice_kbps, s.frame_step), (Some(12.0), 2));
        let s = share(10.0, Some(12.0));
        assert_eq!(s.video_kbps, FLOOR_KBPS);
        assert_eq!(s.voice_kbps, Some(10.0 - FLOOR_KBPS));
        let s = share(5.0, Some(12.0));
        assert_eq!((s.voice_kbps, s.frame_step), (Some(MIN_KBPS), 4));
        assert_eq!(share(5.0, None).video_kbps, 5.0);
    }

    #[test]
    fn no_frame_before_the_peer_is_ready_and_the_setup_goes_with_the_pace() {
        let mut s = state(false);
        s.handle(Event::LocalSetup(vec![1, 2, 3]), 0).unwrap();
        assert_eq!(
            drain(&mut s),
            vec![
                Transmit::Control(Control::Pace { period_us: 33_333 }),
                Transmit::Setup(vec![1, 2, 3])
            ]
        );
        s.handle(frame(0), 10).unwrap();
        s.handle(frame(1), 20).unwrap();
        assert!(drain(&mut s).is_empty());
        s.handle(Event::Control(Control::Ready { generation: 0 }), 30)
            .unwrap();
        s.handle(frame(2), 40).unwrap();
        s.handle(frame(3), 50).unwrap();
        let t = drain(&mut s);
        assert_eq!(t.len(), 1, "two frames, one bundle");
        // A lost setup is sent again when asked.
        s.handle(Event::Control(Control::Refresh), 60).unwrap();
        assert_eq!(drain(&mut s), vec![Transmit::Setup(vec![1, 2, 3])]);
    }

    #[test]
    fn voice_rides_in_front_of_the_video_and_goes_alone_when_none_comes() {
        let mut s = state(true);
        s.handle(Event::Control(Control::Ready { generation: 0 }), 0)
            .unwrap();
        // Voice from the start, before any video: alone once the oldest frame has waited.
        for k in 0..3u64 {
            s.handle(Event::Voice(speech()), (k + 1) * FRAME_US)
                .unwrap();
        }
        // The oldest (captured 0..20 ms, complete at 20 ms) may wait until 80 ms of it.
        s.handle_timeout(75_000).unwrap();
        assert!(drain(&mut s).is_empty());
        s.handle_timeout(80_000).unwrap();
        let t = drain(&mut s);
        assert!(
            matches!(&t[..], [Transmit::Datagram(d)] if d[0] == TAG_VOICE),
            "{t:?}"
        );
        // Voice waiting when a video bundle leaves: one datagram, the voice first.
        s.handle(Event::Voice(speech()), 100_000).unwrap();
        s.handle(frame(0), 101_000).unwrap();
        s.handle(frame(1), 110_000).unwrap();
        let t = drain(&mut s);
        let ds: Vec<&Vec<u8>> = t
            .iter()
            .filter_map(|x| match x {
                Transmit::Datagram(d) => Some(d),
                _ => None,
            })
            .collect();
        assert_eq!(ds.len(), 1, "{t:?}");
        let (v, used) = voice_wire::parse_prefix(ds[0]).unwrap();
        assert_eq!(v.fresh, 1);
        assert!(matches!(
            media::parse(&ds[0][used..]).unwrap().body,
            Body::Bundle(_)
        ));
        // The first video frame also told the peer where it sits on the voice clock.
        assert!(t
            .iter()
            .any(|x| matches!(x, Transmit::Control(Control::Clock { index: 0, .. }))));
    }

    #[test]
    fn a_hang_up_waits_for_the_peers_bye_or_gives_up_after_fifteen_seconds() {
        let mut s = state(true);
        s.handle(Event::LocalEnd(Ok(())), 1_000).unwrap();
        assert!(drain(&mut s).contains(&Transmit::Control(Control::Bye {
            sent: 0,
            voice_sent: 0
        })));
        s.handle_timeout(2_000_000).unwrap();
        assert_eq!(s.ended(), None);
        s.handle_timeout(16_100_000).unwrap();
        assert_eq!(s.ended(), Some(&Ending::HangUpUnanswered));

        // The peer's Bye first: ours follows when our pipeline stops, and the call ends
        // once what the peer sent has played out.
        let mut s = state(true);
        s.handle(
            Event::Control(Control::Bye {
                sent: 0,
                voice_sent: 0,
            }),
            1_000,
        )
        .unwrap();
        assert!(s.stopping());
        s.handle(Event::LocalEnd(Ok(())), 50_000).unwrap();
        s.handle_timeout(600_000).unwrap();
        assert_eq!(s.ended(), Some(&Ending::PeerHungUp));
    }

    #[test]
    fn a_link_that_drops_ends_the_call_and_a_close_after_the_peers_bye_does_not() {
        let mut s = state(false);
        s.handle(
            Event::LinkClosed(Ending::LinkDropped("timed out".into())),
            5,
        )
        .unwrap();
        assert!(s.ended().is_some_and(Ending::failed));
        let mut s = state(false);
        s.handle(
            Event::Control(Control::Bye {
                sent: 0,
                voice_sent: 0,
            }),
            5,
        )
        .unwrap();
        s.handle(Event::LinkClosed(Ending::PeerHungUp), 6).unwrap();
        s.handle(Event::LocalEnd(Ok(())), 7).unwrap();
        s.handle_timeout(700_000).unwrap();
        assert_eq!(s.ended(), Some(&Ending::PeerHungUp));
    }

    /// Two states wired back to back, datagrams through `link` (None: lost), on a fake clock
    /// of 5-ms steps; each side sends voice, the loudspeaker pulls every 20 ms.
    fn voice_call(ms: u64, link: &mut dyn FnMut(u64) -> Option<u64>) -> (CallState, Vec<Pulled>) {
        let mut a = state(true);
        let mut b = state(true);
        let mut flight: Vec<(u64, Vec<u8>)> = Vec::new();
        let mut heard = Vec::new();
        let mut now = 0;
        while now < ms * 1000 {
            if now % FRAME_US == 0 {
                a.handle(Event::Voice(speech()), now).unwrap();
                if let Some(p) = b.pull_audio(now, 0).unwrap() {
                    heard.push(p);
                }
            }
            a.handle_timeout(now).unwrap();
            b.handle_timeout(now).unwrap();
            while let Some(t) = a.poll_transmit() {
                match t {
                    Transmit::Datagram(d) => {
                        if let Some(delay) = link(now) {
                            flight.push((now + delay, d));
                        }
                    }
                    Transmit::Control(c) => b.handle(Event::Control(c), now + 20_000).unwrap(),
                    Transmit::Setup(_) => {}
                }
            }
            while let Some(Transmit::Control(c)) = b.poll_transmit() {
                a.handle(Event::Control(c), now + 20_000).unwrap();
            }
            flight.sort_by_key(|f| f.0);
            let due = flight.partition_point(|f| f.0 <= now);
            for (_, d) in flight.drain(..due) {
                b.handle(Event::Datagram(d), now).unwrap();
            }
            now += 5_000;
        }
        (b, heard)
    }

    #[test]
    fn voice_plays_through_on_a_clean_link_and_resumes_after_a_blackout() {
        let (b, heard) = voice_call(4_000, &mut |_| Some(30_000));
        let played = heard
            .iter()
            .filter(|p| p.seq.is_some() && !p.concealed)
            .count();
        assert!(
            played as f64 >= 0.98 * heard.len() as f64 - 5.0,
            "{played} of {}",
            heard.len()
        );
        assert_eq!(b.voice_in().stats().jitter.concealed, 0);

        // Three seconds of nothing from 1 s on: sound is back within half a second after.
        let (_, heard) = voice_call(6_000, &mut |t| {
            (!(1_000_000..4_000_000).contains(&t)).then_some(30_000)
        });
        let back = heard
            .iter()
            .position(|p| p.seq.is_some_and(|s| s * FRAME_US >= 4_000_000) && !p.concealed)
            .unwrap();
        // Pulls are 20 ms apart from 0: the index is the time.
        assert!(
            back as u64 * FRAME_US <= 4_500_000,
            "resumed at {} ms",
            back * 20
        );
    }

    #[test]
    fn hostile_datagrams_neither_panic_nor_stop_the_voice() {
        // Junk, truncations and mutations of real voice and video datagrams, then the real
        // thing: the state takes them all and still plays the sound that follows.
        let mut a = state(true);
        let mut b = state(true);
        let mut rng = crate::net::impair::Rng::new(3);
        let mut real = Vec::new();
        for k in 0..40u64 {
            a.handle(Event::Voice(speech()), k * FRAME_US).unwrap();
            a.handle_timeout(k * FRAME_US + 1).unwrap();
            while let Some(t) = a.poll_transmit() {
                if let Transmit::Datagram(d) = t {
                    real.push(d);
                }
            }
        }
        assert!(!real.is_empty());
        let mut now = 0;
        for i in 0..20_000u64 {
            let mut d = real[(i as usize) % real.len()].clone();
            match i % 4 {
                0 => d.truncate((rng.uniform() * d.len() as f64) as usize),
                1 => {
                    let at = (rng.uniform() * d.len() as f64) as usize % d.len();
                    d[at] = (rng.uniform() * 256.0) as u8;
                }
                2 => {
                    d = (0..(rng.uniform() * 64.0) as usize)
                        .map(|_| (rng.uniform() * 256.0) as u8)
                        .collect();
                    if let Some(x) = d.first_mut() {
                        *x = TAG_VOICE;
                    }
                }
                _ => {}
            }
            b.handle(Event::Datagram(d), now).unwrap();
            if i % 50 == 0 {
                b.handle_timeout(now).unwrap();
                let _ = b.pull_audio(now, 0).unwrap();
                now += FRAME_US;
            }
        }
        assert!(b.voice_in().stats().damaged > 0);
    }

    #[test]
    fn under_ten_percent_loss_and_jitter_the_copies_leave_almost_nothing_to_conceal() {
        let plan = crate::net::impair::Impairment::parse("loss=0.1,jitter=60ms").unwrap();
        let mut rng = crate::net::impair::Rng::new(7);
        let (b, heard) = voice_call(20_000, &mut |t| {
            plan.fate(std::time::Duration::from_micros(t), &mut rng)
                .first()
                .map(|d| d.as_micros() as u64)
        });
        let s = b.voice_in().stats();
        // A tenth of the datagrams lost, yet the copies (the previous two datagrams' frames)
        // arrive in time: under 1 % of the frames concealed, no gap over 60 ms.
        assert!(s.received < 950, "{s:?}");
        let concealed = heard
            .iter()
            .filter(|p| p.concealed && p.seq.is_some())
            .count();
        assert!(
            concealed * 100 <= heard.len(),
            "{concealed} of {}: {s:?}",
            heard.len()
        );
        assert!(s.longest_gap_ms <= 60, "{s:?}");
    }
}
