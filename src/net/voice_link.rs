//! The call's voice, both directions, as state machines on the caller's clock (µs):
//! - [`VoiceOut`]: captured 20-ms frames coded and held until a datagram takes them (a video
//!   datagram about to go, or the oldest waiting [`PACK_US`]); each datagram also carries the
//!   frames of the one or two before it again when the peer reports loss.
//! - [`VoiceIn`]: voice datagrams into the play-out buffer, pulled by the sound device's clock,
//!   decoded (or concealed); the capture time of what is audible now is the call's clock the
//!   picture is shown against ([`LipSync`]).
//!
//! Voice frame `seq` is captured at `seq × 20 ms` on the sender's voice clock, which starts
//! with its first frame: the sequence number is the timestamp.

use std::collections::VecDeque;

use anyhow::Result;

use super::media;
use super::voice_wire::{self, VoiceDatagram, MAX_FRESH};
use crate::audio::jitter::{AudioJitter, JitterStats, Play};
use crate::audio::voice::{redundancy_for, VoiceDecoder, VoiceEncoder, DTX_MAX_BYTES};
use crate::audio::{FRAME_MS, FRAME_SAMPLES};

pub const FRAME_US: u64 = FRAME_MS as u64 * 1000;
/// The longest a coded frame waits for a datagram: above a video datagram's interval (two
/// frames at 30 fps, 67 ms), so that voice rides with video, and short enough for a call.
pub const PACK_US: u64 = 80_000;

#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct VoiceOutStats {
    pub frames: u64,
    pub dtx_frames: u64,
    /// Opus bytes sent, copies included, and the copies.
    pub payload_bytes: u64,
    pub redundant_frames: u64,
    /// Datagrams of voice alone, and voice parts that rode with a video datagram.
    pub alone: u64,
    pub with_video: u64,
    /// Frames coded but never sent: held back while the call's first picture crossed a
    /// narrow path (`VoiceOut::set_held`).
    pub held_frames: u64,
}

pub struct VoiceOut {
    enc: VoiceEncoder,
    next_seq: u64,
    /// Coded frames not yet sent, oldest first, and when the oldest was captured.
    pending: Vec<Vec<u8>>,
    since_us: u64,
    /// The last datagrams' new frames (newest seq, frames oldest first), for the copies.
    groups: VecDeque<(u64, Vec<Vec<u8>>)>,
    copies: usize,
    /// The path holds a queue: its loss is ours, and copies would only add to it.
    congested: bool,
    /// Frames are coded (the sequence numbers, the voice clock and the coder's state go on)
    /// but not sent.
    held: bool,
    pub stats: VoiceOutStats,
}

impl VoiceOut {
    pub fn new(kbps: f32) -> Result<Self> {
        Ok(Self {
            enc: VoiceEncoder::new(kbps, 0)?,
            next_seq: 0,
            pending: Vec::new(),
            since_us: 0,
            groups: VecDeque::new(),
            // Until the peer's first report the loss is unknown: protect the call's first
            // words (a second of doubled voice on a clean path).
            copies: 1,
            congested: false,
            held: false,
            stats: VoiceOutStats::default(),
        })
    }

    /// Frames captured so far (the next frame's sequence number).
    pub fn sent(&self) -> u64 {
        self.next_seq
    }

    pub fn kbps(&self) -> f32 {
        self.enc.kbps()
    }

    pub fn set_kbps(&mut self, kbps: f32) -> Result<()> {
        if (kbps - self.enc.kbps()).abs() > 0.05 {
            self.enc.set_kbps(kbps)?;
        }
        Ok(())
    }

    /// The loss the peer reports: how many earlier datagrams' frames go again (none below
    /// 2 %, the last datagram's from 2 %, the last two's from 5 %: at 10 % loss one copy still
    /// leaves 1 % of datagrams, three or four frames each, to concealment, which speech
    /// quality measures hear), and what Opus is told of the loss that is left after them.
    pub fn set_loss(&mut self, loss: f32) -> Result<()> {
        let k = redundancy_for(loss);
        self.copies = k;
        self.enc
            .set_loss((loss.powi(k as i32 + 1) * 100.0).round().clamp(0.0, 100.0) as u8)
    }

    /// Whether the path holds a standing queue (the rate control's signal): then no copies
    /// go, whatever the loss, since a full queue's loss grows with what is sent.
    pub fn set_congested(&mut self, congested: bool) {
        self.congested = congested;
    }

    /// Hold the voice back (what waits is dropped) or let it go again. Held frames are lost
    /// to the peer, not delayed: sent late they would add their delay to the whole call.
    pub fn set_held(&mut self, held: bool) {
        if held && !self.held {
            self.stats.held_frames += self.pending.len() as u64;
            self.pending.clear();
        }
        self.held = held;
    }

    pub fn held(&self) -> bool {
        self.held
    }

    /// One captured frame ([`FRAME_SAMPLES`] samples) at `now`.
    pub fn push(&mut self, pcm: &[f32], now_us: u64) -> Result<()> {
        let p = self.enc.encode(pcm)?;
        self.stats.frames += 1;
        self.stats.dtx_frames += u64::from(p.len() <= DTX_MAX_BYTES);
        if self.held {
            self.stats.held_frames += 1;
            self.next_seq += 1;
            return Ok(());
        }
        if self.pending.is_empty() {
            self.since_us = now_us;
        }
        self.pending.push(if p.len() <= DTX_MAX_BYTES {
            Vec::new()
        } else {
            p
        });
        self.next_seq += 1;
        Ok(())
    }

    /// Whether the waiting frames must go now, with no video datagram to ride with.
    pub fn due(&self, now_us: u64) -> bool {
        !self.pending.is_empty()
            && (now_us.saturating_sub(self.since_us) + FRAME_US >= PACK_US
                || self.pending.len() >= MAX_FRESH)
    }

    /// When [`due`](Self::due) turns true (None: nothing waits).
    pub fn due_at(&self) -> Option<u64> {
        (!self.pending.is_empty()).then(|| self.since_us + PACK_US.saturating_sub(FRAME_US))
    }

    pub fn has_pending(&self) -> bool {
        !self.pending.is_empty()
    }

    /// The voice part of the next datagram, in at most `room` bytes (None: nothing waits,
    /// or the new frames do not fit); `with_video`: a media datagram follows it.
    pub fn take(&mut self, with_video: bool, room: usize) -> Option<Vec<u8>> {
        let need = voice_wire::HEADER + self.pending.iter().map(|f| 1 + f.len()).sum::<usize>();
        if self.pending.is_empty() || (with_video && need > room) {
            return None;
        }
        let fresh = std::mem::take(&mut self.pending);
        let mut size = need;
        let newest = self.next_seq - 1;
        // Newest first: the new frames, then the copies, each group's frames consecutive.
        let mut frames: Vec<&[u8]> = fresh.iter().rev().map(Vec::as_slice).collect();
        let mut copies = 0;
        let mut expect = newest + 1 - fresh.len() as u64;
        let copies_now = if self.congested { 0 } else { self.copies };
        for (last, g) in self.groups.iter().rev().take(copies_now) {
            let more = g.iter().map(|f| 1 + f.len()).sum::<usize>();
            if *last + 1 != expect
                || frames.len() + g.len() > voice_wire::MAX_FRAMES
                || size + more > room
            {
                break;
            }
            size += more;
            frames.extend(g.iter().rev().map(Vec::as_slice));
            copies += g.len();
            expect -= g.len() as u64;
        }
        let d = voice_wire::write(newest, fresh.len(), &frames).ok()?;
        self.stats.payload_bytes += frames.iter().map(|f| f.len() as u64).sum::<u64>();
        self.stats.redundant_frames += copies as u64;
        if with_video {
            self.stats.with_video += 1;
        } else {
            self.stats.alone += 1;
        }
        self.groups.push_back((newest, fresh));
        while self.groups.len() > crate::audio::voice::MAX_REDUNDANCY {
            self.groups.pop_front();
        }
        Some(d)
    }
}

/// The voice loss the receiver sees, from its cumulative counts (frames heard of, frames that
/// did not arrive first-hand), over its last [`LOSS_REPORTS`] reports: one second holds a
/// dozen datagrams, too few to tell 10 % loss from none.
#[derive(Default)]
pub struct LossWindow {
    prev: (u64, u64),
    window: VecDeque<(u64, u64)>,
}

pub const LOSS_REPORTS: usize = 8;

impl LossWindow {
    /// The loss over the window, once a report brings frames.
    pub fn update(&mut self, frames: u64, lost: u64) -> Option<f32> {
        let (f0, l0) = std::mem::replace(&mut self.prev, (frames, lost));
        let n = frames.saturating_sub(f0);
        if n == 0 {
            return None;
        }
        self.window.push_back((n, lost.saturating_sub(l0).min(n)));
        if self.window.len() > LOSS_REPORTS {
            self.window.pop_front();
        }
        let (n, l) = self
            .window
            .iter()
            .fold((0, 0), |(n, l), &(a, b)| (n + a, l + b));
        Some(l as f32 / n.max(1) as f32)
    }
}

/// One frame's turn at the loudspeaker: its samples, and which of the sender's frames they
/// stand for (None: silence added to grow the buffer).
pub struct Pulled {
    pub seq: Option<u64>,
    pub samples: Vec<f32>,
    pub concealed: bool,
}

#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct VoiceInStats {
    /// New frames that arrived (copies not counted), datagrams that did not parse.
    pub received: u64,
    pub damaged: u64,
    pub jitter: JitterStats,
    pub longest_gap_ms: u32,
}

pub struct VoiceIn {
    jitter: AudioJitter,
    dec: VoiceDecoder,
    seq_hi: u64,
    heard: bool,
    run: u32,
    /// The last frame pulled: when it started playing (µs, this side's clock) and its capture
    /// time on the peer's voice clock.
    clock: Option<(u64, u64)>,
    stats: VoiceInStats,
}

impl VoiceIn {
    pub fn new() -> Result<Self> {
        Ok(Self {
            jitter: AudioJitter::new(),
            dec: VoiceDecoder::new()?,
            seq_hi: 0,
            heard: false,
            run: 0,
            clock: None,
            stats: VoiceInStats::default(),
        })
    }

    pub fn stats(&self) -> VoiceInStats {
        VoiceInStats {
            jitter: self.jitter.stats,
            ..self.stats
        }
    }

    pub fn target_ms(&self) -> f32 {
        self.jitter.target_ms()
    }

    pub fn set_floor_us(&mut self, us: u64) {
        self.jitter.set_floor_us(us);
    }

    /// The frames sent so far as the receiver knows them (the newest heard + 1).
    pub fn heard(&self) -> u64 {
        if self.heard {
            self.seq_hi + 1
        } else {
            0
        }
    }

    /// A voice part as parsed from a datagram that arrived at `now`.
    pub fn datagram(&mut self, v: &VoiceDatagram<'_>, now_us: u64) {
        let newest = media::extend(self.seq_hi, v.seq);
        if !self.heard || newest > self.seq_hi {
            self.seq_hi = newest;
        }
        self.heard = true;
        for (k, f) in v.frames.iter().enumerate() {
            let Some(seq) = newest.checked_sub(k as u64) else {
                break;
            };
            let payload = f.to_vec();
            if k < v.fresh {
                self.stats.received += 1;
                self.jitter.push(seq, seq * FRAME_US, payload, now_us);
            } else {
                self.jitter
                    .push_redundant(seq, seq * FRAME_US, payload, now_us);
            }
        }
    }

    pub fn damaged(&mut self) {
        self.stats.damaged += 1;
    }

    /// The next 20 ms for the loudspeaker, asked for at `now`, heard `out_latency_us` later
    /// (what the device has queued): None while the buffer fills (play silence).
    pub fn pull(&mut self, now_us: u64, out_latency_us: u64) -> Result<Option<Pulled>> {
        let Some(p) = self.jitter.pull(now_us) else {
            return Ok(None);
        };
        let at = now_us + out_latency_us;
        // Concealment that did not move play on (the buffer growing, or waiting out a stall)
        // stands for no frame of the sender's: the frame comes after it.
        let inserted = matches!(p, Play::Conceal { seq } if self.jitter.next_seq() == Some(seq));
        let mut pulled = self.play(p)?;
        if inserted {
            pulled.seq = None;
        }
        match pulled.seq {
            Some(s) => self.clock = Some((at, s * FRAME_US)),
            // Added silence: the clock stands still for a frame.
            None => {
                if let Some((_, c)) = self.clock {
                    self.clock = Some((at + FRAME_US, c));
                }
            }
        }
        Ok(Some(pulled))
    }

    fn play(&mut self, p: Play) -> Result<Pulled> {
        let (seq, samples, concealed) = match p {
            // A frame DTX left out (empty) decodes as Opus's comfort noise.
            Play::Packet { seq, payload, .. } => (Some(seq), self.dec.decode(&payload)?, false),
            Play::Fec { seq, next } => (Some(seq), self.dec.recover(&next)?, false),
            Play::Conceal { seq } => (Some(seq), self.dec.conceal()?, true),
            Play::Stretch => (None, vec![0.0; FRAME_SAMPLES], false),
        };
        if concealed {
            self.run += 1;
            self.stats.longest_gap_ms = self.stats.longest_gap_ms.max(self.run * FRAME_MS);
        } else if seq.is_some() {
            self.run = 0;
        }
        Ok(Pulled {
            seq,
            samples,
            concealed,
        })
    }

    /// The capture time (peer's voice clock, µs) of the sound audible at `now`, while sound
    /// plays (None before the first frame or after 200 ms without one).
    pub fn audio_clock(&self, now_us: u64) -> Option<u64> {
        let (at, c) = self.clock?;
        if now_us + FRAME_US < at || now_us > at + 200_000 {
            return None;
        }
        Some((c + now_us).saturating_sub(at))
    }

    /// The end of the peer's voice (`end` frames sent): what is held plays out, the rest to
    /// `end` concealed.
    pub fn finish(&mut self, end: u64) -> Result<Vec<Pulled>> {
        let end = end.max(self.heard());
        self.jitter
            .finish(end)
            .into_iter()
            .map(|p| self.play(p))
            .collect()
    }
}

/// The picture shown against the sound: a video frame whose capture time (on the peer's voice
/// clock) the audible sound has reached, less the time the frame takes to decode, is due.
/// Where video comes later than the sound would play, the sound waits: the play-out buffer's
/// floor rises until the picture arrives in time for it.
#[derive(Default)]
pub struct LipSync {
    /// Per video frame: its arrival minus its capture time (µs, the two clocks' offset in it).
    transits: VecDeque<i64>,
    floor_us: u64,
    last_us: u64,
}

/// Video transit samples the need is measured on (about two seconds of frames).
const SYNC_WINDOW: usize = 64;
/// Margin for the picture's decode beyond what was measured.
const SYNC_MARGIN_US: i64 = 5_000;

impl LipSync {
    /// A video frame captured at `capture_us` (peer's voice clock) arrived at `now`.
    pub fn video_arrived(&mut self, capture_us: u64, now_us: u64) {
        if self.transits.len() == SYNC_WINDOW {
            self.transits.pop_front();
        }
        self.transits.push_back(now_us as i64 - capture_us as i64);
    }

    /// Every half second: the play-out floor that lets the picture keep up with the sound.
    /// `audio_clock` is what is audible now, `target_us` the voice buffer's current aim.
    pub fn floor_us(
        &mut self,
        now_us: u64,
        audio_clock_us: Option<u64>,
        decode_us: u64,
        target_us: u64,
    ) -> Option<u64> {
        if now_us < self.last_us + 500_000 || self.transits.len() < 8 {
            return None;
        }
        self.last_us = now_us;
        let clock = audio_clock_us?;
        let mut t: Vec<i64> = self.transits.iter().copied().collect();
        t.sort_unstable();
        let p95 = t[(t.len() - 1) * 95 / 100];
        // The sound heard now was captured `lag` ago; a frame is in time if it arrives and
        // decodes within that.
        let lag = now_us as i64 - clock as i64;
        let need = p95 + decode_us as i64 + SYNC_MARGIN_US;
        let want = (target_us as i64 + need - lag).max(0) as u64;
        // Hysteresis: a change under 10 ms is not worth a stretch or a skip.
        if want.abs_diff(self.floor_us.max(target_us)) < 10_000 && want <= self.floor_us + 10_000 {
            return None;
        }
        self.floor_us = want;
        Some(want)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tone(i: u64) -> Vec<f32> {
        (0..FRAME_SAMPLES)
            .map(|n| {
                let t = (i as usize * FRAME_SAMPLES + n) as f32 / 48_000.0;
                0.3 * (2.0 * std::f32::consts::PI * 300.0 * t).sin()
            })
            .collect()
    }

    #[test]
    fn frames_wait_to_ride_with_video_and_go_alone_when_it_does_not_come() {
        let mut v = VoiceOut::new(12.0).unwrap();
        v.push(&tone(0), 0).unwrap();
        v.push(&tone(1), 20_000).unwrap();
        assert!(!v.due(40_000));
        // A video datagram goes at 45 ms: both frames with it.
        let d = v.take(true, 1200).unwrap();
        let p = voice_wire::parse(&d).unwrap();
        assert_eq!((p.seq, p.fresh, p.frames.len()), (1, 2, 2));
        for i in 2..6 {
            v.push(&tone(i), i * 20_000).unwrap();
        }
        // No video: the oldest of these (captured at 40 ms) may not wait past 40 + 80 ms.
        assert!(v.due(40_000 + PACK_US));
        assert_eq!(v.due_at(), Some(40_000 + PACK_US - FRAME_US));
        let p = v.take(false, 1200).unwrap();
        assert_eq!(voice_wire::parse(&p).unwrap().fresh, 4);
        assert_eq!((v.stats.alone, v.stats.with_video), (1, 1));
    }

    #[test]
    fn under_loss_the_previous_datagrams_frames_go_again_and_fill_a_lost_one() {
        let mut out = VoiceOut::new(12.0).unwrap();
        out.set_loss(0.1).unwrap();
        let mut inn = VoiceIn::new().unwrap();
        let mut heard = Vec::new();
        for i in 0..60u64 {
            out.push(&tone(i), i * FRAME_US).unwrap();
            if i % 3 == 2 {
                let d = out.take(false, 1200).unwrap();
                // Every third datagram lost: its frames come with the next.
                if i % 9 != 5 {
                    let p = voice_wire::parse(&d).unwrap();
                    inn.datagram(&p, i * FRAME_US + 10_000);
                }
            }
            if let Some(p) = inn.pull(i * FRAME_US + 15_000, 0).unwrap() {
                heard.push(p);
            }
        }
        assert!(out.stats.redundant_frames > 30);
        let concealed = heard.iter().filter(|p| p.concealed).count();
        assert_eq!(concealed, 0, "copies fill every lost datagram");
        assert!(heard.len() > 40);
    }

    #[test]
    fn the_clock_follows_the_frames_played_and_stops_without_them() {
        let mut out = VoiceOut::new(12.0).unwrap();
        let mut inn = VoiceIn::new().unwrap();
        for i in 0..20u64 {
            out.push(&tone(i), i * FRAME_US).unwrap();
            let d = out.take(false, 1200).unwrap();
            inn.datagram(&voice_wire::parse(&d).unwrap(), i * FRAME_US + 30_000);
        }
        let mut now = 100_000;
        let mut seqs = Vec::new();
        while let Some(p) = inn.pull(now, 10_000).unwrap() {
            seqs.push(p.seq);
            let c = inn.audio_clock(now + 10_000 + 5_000).unwrap();
            assert_eq!(c, p.seq.unwrap() * FRAME_US + 5_000);
            now += FRAME_US;
            if seqs.len() == 10 {
                break;
            }
        }
        assert_eq!(seqs.first(), Some(&Some(0)));
        assert_eq!(inn.audio_clock(now + 1_000_000), None);
    }

    #[test]
    fn the_sound_waits_for_a_picture_that_comes_later() {
        let mut s = LipSync::default();
        // Video arrives 150 ms after capture (analysis on the sender); the sound heard now was
        // captured 60 ms ago with the buffer aiming at 40 ms.
        for i in 0..30u64 {
            s.video_arrived(i * 33_000, i * 33_000 + 150_000);
        }
        let now = 2_000_000;
        let f = s.floor_us(now, Some(now - 60_000), 10_000, 40_000).unwrap();
        // Need 150 + 10 + 5 ms behind capture: 105 ms more than now.
        assert_eq!(f, 40_000 + 165_000 - 60_000);
        // Within half a second nothing changes, nor when already met.
        assert_eq!(s.floor_us(now + 100_000, Some(now), 10_000, 40_000), None);
        assert_eq!(
            s.floor_us(now + 600_000, Some(now + 600_000 - 165_000), 10_000, f),
            None
        );
    }

    #[test]
    fn held_voice_is_counted_and_its_clock_goes_on() {
        let mut v = VoiceOut::new(12.0).unwrap();
        v.push(&tone(0), 0).unwrap();
        v.set_held(true);
        v.push(&tone(0), 20_000).unwrap();
        assert!(!v.has_pending(), "what waited is dropped");
        v.set_held(false);
        v.push(&tone(0), 40_000).unwrap();
        let d = v.take(false, 1_200).unwrap();
        let got = voice_wire::parse(&d).unwrap();
        assert_eq!((got.seq, got.fresh), (2, 1), "the third frame, alone");
        assert_eq!((v.stats.frames, v.stats.held_frames), (3, 2));
    }

    #[test]
    fn the_end_plays_what_is_held_and_conceals_the_tail() {
        let mut out = VoiceOut::new(12.0).unwrap();
        let mut inn = VoiceIn::new().unwrap();
        for i in 0..5u64 {
            out.push(&tone(i), i * FRAME_US).unwrap();
        }
        let d = out.take(false, 1200).unwrap();
        inn.datagram(&voice_wire::parse(&d).unwrap(), 100_000);
        let tail = inn.finish(8).unwrap();
        let seqs: Vec<_> = tail.iter().map(|p| p.seq).collect();
        assert_eq!(seqs, (0..8).map(Some).collect::<Vec<_>>());
        assert_eq!(tail.iter().filter(|p| p.concealed).count(), 3);
        // A claimed end of millions plays no more than the buffer could hold.
        assert!(inn.finish(10_000_000).unwrap().len() <= 40);
    }
}
