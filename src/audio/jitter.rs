//! The receiver's voice play-out buffer, a state machine on the caller's clock (µs): packets
//! go in as they arrive, the sound device's clock pulls one 20-ms frame at a time. The
//! play-out delay follows the measured spread of the packets' transit times (the 95th
//! percentile over the last two seconds, above the fastest), and changes only where it cannot
//! be heard: the buffer shrinks by skipping a silent (DTX) frame and grows by repeating one.
//! A missing frame is rebuilt from the next packet's FEC where that has arrived, concealed
//! otherwise; after a long gap (a blackout) play jumps to what has arrived instead of
//! concealing its way through the backlog.

use std::collections::{BTreeMap, VecDeque};

use super::voice::DTX_MAX_BYTES;
use super::FRAME_MS;

const FRAME_US: u64 = FRAME_MS as u64 * 1000;
/// Transit samples the spread is measured over (two seconds of frames).
const WINDOW: usize = 100;
/// The delay never goes below two frames (so a lost frame's FEC copy, in the packet after it,
/// has arrived by its turn), nor above this.
const MIN_DELAY_US: u64 = 2 * FRAME_US;
const MAX_DELAY_US: u64 = 400_000;
/// Frames concealed in a row before play jumps to the next frame that arrived.
const JUMP_AFTER: u32 = 3;

/// What the device plays for the next 20 ms.
#[derive(Debug, PartialEq)]
pub enum Play {
    /// Frame `seq`, captured at `capture_us` on the sender's clock.
    Packet {
        seq: u64,
        capture_us: u64,
        payload: Vec<u8>,
    },
    /// Frame `seq` was lost: rebuild it from the FEC in `next` (the following packet).
    Fec { seq: u64, next: Vec<u8> },
    /// Nothing to rebuild frame `seq` from: the decoder conceals it.
    Conceal { seq: u64 },
    /// A frame of silence added to grow the buffer (the previous frame was silent).
    Stretch,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct JitterStats {
    pub played: u64,
    pub recovered: u64,
    pub concealed: u64,
    /// Arrived after their turn (dropped).
    pub late: u64,
    /// Silent frames skipped to shrink the delay, and silent frames added to grow it.
    pub skipped: u64,
    pub stretched: u64,
    /// Jumps over a gap.
    pub jumps: u64,
}

struct Held {
    capture_us: u64,
    payload: Vec<u8>,
}

pub struct AudioJitter {
    held: BTreeMap<u64, Held>,
    /// The next frame to play (None: not started).
    next: Option<u64>,
    /// Arrival minus capture of the recent packets (µs, the two clocks' offset included: only
    /// differences matter).
    transits: VecDeque<i64>,
    target_us: u64,
    concealed_run: u32,
    last_silent: bool,
    /// When the last packet arrived: a missing frame with nothing behind it is lost while
    /// packets keep coming, and the stream has stalled when they stop.
    last_arrival_us: Option<u64>,
    /// A packet came after its turn with the buffer below its target: play out one frame
    /// later from now on.
    grow: bool,
    /// The newest frame pushed, and how far back the redundant copies reach (with the last
    /// frame that had one): a copy k frames back arrives k frames late, so the delay must
    /// cover it.
    newest: Option<u64>,
    redundancy: u64,
    last_redundant: u64,
    /// Arrival minus capture of the recent redundant copies: under loss the delay covers
    /// them too, jitter included, or they come after their turn and fill nothing.
    copy_transits: VecDeque<i64>,
    /// A delay the caller asks for on top (lip sync: the picture comes later than the sound).
    floor_us: u64,
    pub stats: JitterStats,
}

impl Default for AudioJitter {
    fn default() -> Self {
        Self::new()
    }
}

impl AudioJitter {
    pub fn new() -> Self {
        Self {
            held: BTreeMap::new(),
            next: None,
            transits: VecDeque::with_capacity(WINDOW),
            target_us: MIN_DELAY_US,
            concealed_run: 0,
            last_silent: true,
            last_arrival_us: None,
            grow: false,
            newest: None,
            redundancy: 0,
            last_redundant: 0,
            copy_transits: VecDeque::with_capacity(WINDOW),
            floor_us: 0,
            stats: JitterStats::default(),
        }
    }

    /// The play-out delay the buffer aims at now (above the fastest packet's transit).
    pub fn target_ms(&self) -> f32 {
        self.target_us as f32 / 1000.0
    }

    /// Holds at least `us` of audio ahead of play from now on (reached by stretching silence,
    /// left by skipping it, so never audibly).
    pub fn set_floor_us(&mut self, us: u64) {
        self.floor_us = us.min(MAX_DELAY_US);
        self.retarget();
    }

    /// The next frame to play (None before play starts).
    pub fn next_seq(&self) -> Option<u64> {
        self.next
    }

    /// The end of the stream, `end` frames sent in all: what is held plays in order, the
    /// holes to `end` concealed (a bounded number: a claim of millions is not played out).
    pub fn finish(&mut self, end: u64) -> Vec<Play> {
        let mut out = Vec::new();
        let mut next = match self.next {
            Some(n) => n,
            None => match self.held.keys().next() {
                Some(&k) => k,
                None => return out,
            },
        };
        let end = end.min(next + 2 * MAX_DELAY_US / FRAME_US);
        while next < end {
            match self.held.remove(&next) {
                Some(h) => {
                    self.stats.played += 1;
                    out.push(Play::Packet {
                        seq: next,
                        capture_us: h.capture_us,
                        payload: h.payload,
                    });
                }
                None => {
                    self.stats.concealed += 1;
                    out.push(Play::Conceal { seq: next });
                }
            }
            next += 1;
        }
        self.next = Some(next);
        self.held.clear();
        out
    }

    /// The audio the buffer covers ahead of play, in µs: from the next frame to the newest
    /// one held (a hole in between counts: its turn comes whether or not it arrives).
    pub fn depth_us(&self) -> u64 {
        let first = match self.next {
            Some(n) => n,
            None => match self.held.keys().next() {
                Some(&k) => k,
                None => return 0,
            },
        };
        match self.held.keys().next_back() {
            Some(&last) if last >= first => (last - first + 1) * FRAME_US,
            _ => 0,
        }
    }

    /// A packet arrived at `now_us` (the receiver's clock).
    pub fn push(&mut self, seq: u64, capture_us: u64, payload: Vec<u8>, now_us: u64) {
        self.last_arrival_us = Some(now_us);
        if self.next.is_some_and(|n| seq < n) {
            self.stats.late += 1;
            self.grow |= self.depth_us() < self.target_us;
            return;
        }
        if self.held.contains_key(&seq) {
            // A duplicate: its transit says nothing new.
            return;
        }
        self.newest = Some(self.newest.map_or(seq, |n| n.max(seq)));
        if seq.saturating_sub(self.last_redundant) > WINDOW as u64 {
            self.redundancy = 0;
            self.copy_transits.clear();
        }
        if self.transits.len() == WINDOW {
            self.transits.pop_front();
        }
        self.transits.push_back(now_us as i64 - capture_us as i64);
        self.retarget();
        self.held.insert(
            seq,
            Held {
                capture_us,
                payload,
            },
        );
        // Far more than the buffer could ever need: drop the oldest (a stalled player).
        while self.held.len() > (2 * MAX_DELAY_US / FRAME_US) as usize {
            self.held.pop_first();
        }
    }

    /// A redundant copy of an earlier frame (sent again beside a later one, for loss): fills
    /// its hole if it is still to be played, and is no news otherwise (neither late nor a
    /// transit sample: it was meant to come a frame later).
    pub fn push_redundant(&mut self, seq: u64, capture_us: u64, payload: Vec<u8>, now_us: u64) {
        if self.copy_transits.len() == WINDOW {
            self.copy_transits.pop_front();
        }
        self.copy_transits
            .push_back(now_us as i64 - capture_us as i64);
        if let Some(n) = self.newest {
            let back = n.saturating_sub(seq).min(MAX_DELAY_US / FRAME_US);
            if back > self.redundancy {
                self.redundancy = back;
                self.retarget();
            }
            self.last_redundant = n;
        }
        if self.next.is_some_and(|n| seq < n) {
            // Copies come late by design; one that comes late with the buffer below its target
            // says the target has not been reached yet.
            self.grow |= self.depth_us() < self.target_us;
            return;
        }
        if self.held.contains_key(&seq) {
            return;
        }
        self.held.insert(
            seq,
            Held {
                capture_us,
                payload,
            },
        );
    }

    fn retarget(&mut self) {
        let mut t: Vec<i64> = self.transits.iter().copied().collect();
        t.sort_unstable();
        let Some(&fastest) = t.first() else {
            return;
        };
        let p95 = t[((t.len() - 1) as f32 * 0.95).round() as usize];
        let spread = (p95 - fastest).max(0) as u64;
        // The first redundant copy arrives when the frame after a lost one does, which the
        // two-frame floor covers; each further one a frame later. The jitter's margin covers
        // them too where it is wider.
        let floor =
            (MIN_DELAY_US + self.redundancy.saturating_sub(1) * FRAME_US).max(self.floor_us);
        // A copy is in time if it arrives a frame before its turn.
        let copies = if self.copy_transits.is_empty() {
            0
        } else {
            let mut c: Vec<i64> = self.copy_transits.iter().copied().collect();
            c.sort_unstable();
            let p95 = c[((c.len() - 1) as f32 * 0.95).round() as usize];
            (p95 - fastest).max(0) as u64 + FRAME_US
        };
        self.target_us = (spread + MIN_DELAY_US)
            .max(copies)
            .max(floor)
            .clamp(MIN_DELAY_US, MAX_DELAY_US);
    }

    /// The next 20 ms, pulled by the device clock at `now_us`; None while buffering (play
    /// silence).
    pub fn pull(&mut self, now_us: u64) -> Option<Play> {
        let Some(next) = self.next else {
            // Start once the first frames cover the target delay.
            let first = *self.held.keys().next()?;
            if self.depth_us() < self.target_us {
                return None;
            }
            self.next = Some(first);
            return self.pull(now_us);
        };
        if std::mem::take(&mut self.grow) {
            self.stats.stretched += 1;
            self.stats.concealed += 1;
            return Some(Play::Conceal { seq: next });
        }
        let depth = self.depth_us();
        let silent = |h: &Held| h.payload.len() <= DTX_MAX_BYTES;
        if let Some(h) = self.held.get(&next) {
            // Shrink in silence: skip a silent frame when well above the target.
            if depth > self.target_us + 2 * FRAME_US && silent(h) {
                self.held.remove(&next);
                self.next = Some(next + 1);
                self.stats.skipped += 1;
                return self.pull(now_us);
            }
            // Grow in silence: more silence instead of playing on.
            if depth + FRAME_US < self.target_us && self.last_silent {
                self.stats.stretched += 1;
                return Some(Play::Stretch);
            }
            let h = self.held.remove(&next)?;
            self.next = Some(next + 1);
            self.concealed_run = 0;
            self.last_silent = silent(&h);
            self.stats.played += 1;
            return Some(Play::Packet {
                seq: next,
                capture_us: h.capture_us,
                payload: h.payload,
            });
        }
        self.last_silent = false;
        let later = self.held.range(next + 1..).next().map(|(&s, _)| s);
        if let Some(s) = later {
            if s == next + 1 {
                // The next packet is here and carries this one's FEC copy.
                self.next = Some(s);
                self.concealed_run = 0;
                self.stats.recovered += 1;
                let payload = self.held.get(&s).map(|h| h.payload.clone())?;
                return Some(Play::Fec {
                    seq: next,
                    next: payload,
                });
            }
            if self.concealed_run >= JUMP_AFTER {
                // After a run of concealment (a blackout), jump to what has arrived.
                self.stats.jumps += 1;
                self.concealed_run = 0;
                self.next = Some(s);
                return self.pull(now_us);
            }
        }
        self.concealed_run += 1;
        self.stats.concealed += 1;
        // Nothing has come for longer than the delay allows: the stream stalled, so wait for
        // it in place; while packets keep coming, this one is lost and play moves on.
        let stalled = self
            .last_arrival_us
            .is_none_or(|t| now_us.saturating_sub(t) > self.target_us + FRAME_US);
        if later.is_some() || !stalled {
            self.next = Some(next + 1);
        }
        Some(Play::Conceal { seq: next })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A link on a fake clock: frame i is captured at i·20 ms and arrives `delay(i)` µs later
    /// (None: lost); the device pulls every 20 ms from `start_us`.
    fn run(
        frames: u64,
        talk: &dyn Fn(u64) -> bool,
        delay: &dyn Fn(u64) -> Option<u64>,
    ) -> (Vec<Play>, AudioJitter, Vec<u64>) {
        let mut jb = AudioJitter::new();
        let mut arrivals: Vec<(u64, u64)> = (0..frames)
            .filter_map(|i| delay(i).map(|d| (i * FRAME_US + d, i)))
            .collect();
        arrivals.sort();
        let mut out = Vec::new();
        let mut latency = Vec::new();
        let mut a = 0;
        // Pull until the last arrival has had time to play, no longer: after the stream
        // ends the player would conceal.
        let end = arrivals.last().map_or(0, |l| l.0) + MAX_DELAY_US;
        let mut now = 0;
        while now < end {
            while a < arrivals.len() && arrivals[a].0 <= now {
                let (_, i) = arrivals[a];
                let payload = if talk(i) { vec![7u8; 40] } else { vec![1u8] };
                jb.push(i, i * FRAME_US, payload, now);
                a += 1;
            }
            if let Some(p) = jb.pull(now) {
                if let Play::Packet { capture_us, .. } = &p {
                    latency.push(now - capture_us);
                }
                out.push(p);
            }
            now += FRAME_US;
        }
        (out, jb, latency)
    }

    fn median(v: &mut [u64]) -> u64 {
        v.sort_unstable();
        v[v.len() / 2]
    }

    #[test]
    fn a_clean_link_plays_every_frame_in_order_at_a_small_delay() {
        let (out, jb, mut lat) = run(500, &|i| i % 50 < 35, &|_| Some(30_000));
        let seqs: Vec<u64> = out
            .iter()
            .filter_map(|p| match p {
                Play::Packet { seq, .. } => Some(*seq),
                _ => None,
            })
            .collect();
        let concealed = out
            .iter()
            .filter(|p| matches!(p, Play::Conceal { seq } if *seq < 500))
            .count();
        assert_eq!(concealed, 0, "{:?}", jb.stats);
        assert!(seqs.windows(2).all(|w| w[0] < w[1]));
        assert!(seqs.len() >= 495, "{} played", seqs.len());
        // The link's 30 ms plus at most two frames of buffer.
        assert!(
            median(&mut lat) <= 30_000 + 2 * FRAME_US,
            "{:?}",
            lat.get(..5)
        );
    }

    #[test]
    fn jitter_grows_the_delay_until_nearly_nothing_is_concealed() {
        // 20 ms base plus a pseudo-random 0..60 ms: frames arrive out of order.
        let jitter = |i: u64| Some(20_000 + (i.wrapping_mul(2_654_435_761) % 60_000));
        let (out, jb, _) = run(1500, &|i| i % 50 < 35, &jitter);
        let conceal = out
            .iter()
            .filter(|p| matches!(p, Play::Conceal { seq } if *seq < 1500))
            .count();
        assert!(
            conceal * 100 < 1500 * 2,
            "{conceal} concealed, {:?}",
            jb.stats
        );
        assert!(jb.target_ms() >= 50.0, "target {} ms", jb.target_ms());
        assert!(jb.target_ms() <= 100.0, "target {} ms", jb.target_ms());
    }

    #[test]
    fn a_single_loss_is_rebuilt_from_the_next_packet() {
        let (out, jb, _) = run(300, &|_| true, &|i| (i % 25 != 10).then_some(30_000));
        let concealed = out
            .iter()
            .filter(|p| matches!(p, Play::Conceal { seq } if *seq < 300))
            .count();
        assert_eq!(concealed, 0, "{:?}", jb.stats);
        assert!(jb.stats.recovered >= 11, "{:?}", jb.stats);
        assert!(out
            .iter()
            .any(|p| matches!(p, Play::Fec { seq: 10, next } if next.len() == 40)));
    }

    #[test]
    fn after_a_three_second_blackout_sound_resumes_within_half_a_second() {
        // Frames 200..350 (3 s) never arrive.
        let (out, jb, _) = run(700, &|_| true, &|i| {
            (!(200..350).contains(&i)).then_some(30_000)
        });
        // The first frame after the gap plays soon after it arrives: count pulls between the
        // arrival of frame 350 and its play.
        let played_350 = out
            .iter()
            .position(|p| matches!(p, Play::Packet { seq, .. } if *seq >= 350))
            .expect("speech resumed");
        let first_gap = out
            .iter()
            .position(|p| matches!(p, Play::Conceal { seq } if *seq >= 200))
            .expect("the gap was concealed");
        // Pulls from the gap's start to the resumed frame: the gap's 150 frames plus the
        // buffering, and no more than 25 extra (0.5 s).
        assert!(
            played_350 - first_gap <= 150 + 25,
            "{} pulls",
            played_350 - first_gap
        );
        assert!(jb.stats.played >= 540, "{:?}", jb.stats);
    }

    #[test]
    fn the_delay_shrinks_after_a_jitter_burst_only_in_silence() {
        // A burst of 200 ms delays early on, then a steady 20 ms.
        let delay = |i: u64| {
            Some(if (50..60).contains(&i) {
                200_000
            } else {
                20_000
            })
        };
        let talk = |i: u64| i % 50 < 30;
        let (out, jb, lat) = run(800, &talk, &delay);
        assert!(jb.stats.skipped > 0, "{:?}", jb.stats);
        // No talking frame was skipped: every talking frame is either played or counted.
        let talked: Vec<u64> = out
            .iter()
            .filter_map(|p| match p {
                Play::Packet { seq, payload, .. } if payload.len() > DTX_MAX_BYTES => Some(*seq),
                _ => None,
            })
            .collect();
        let expected = (0..800).filter(|&i| talk(i)).count();
        assert!(
            talked.len() + 12 >= expected,
            "{} of {expected}",
            talked.len()
        );
        // Once the burst has left the window, the delay is back near the link's.
        let tail = &lat[lat.len() - 50..];
        assert!(tail.iter().all(|&l| l <= 20_000 + 3 * FRAME_US), "{tail:?}");
    }

    #[test]
    fn late_and_duplicate_packets_are_dropped_not_played_twice() {
        let mut jb = AudioJitter::new();
        for i in 0..5 {
            jb.push(i, i * FRAME_US, vec![5; 30], i * FRAME_US + 10_000);
        }
        let mut seqs = Vec::new();
        for t in 0..5 {
            if let Some(Play::Packet { seq, .. }) = jb.pull(100_000 + t * FRAME_US) {
                seqs.push(seq);
            }
        }
        jb.push(0, 0, vec![5; 30], 200_000);
        jb.push(1, FRAME_US, vec![5; 30], 200_000);
        assert_eq!(jb.stats.late, 2);
        assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    }

    #[test]
    fn a_redundant_copy_fills_a_hole_and_is_no_news_otherwise() {
        let mut jb = AudioJitter::new();
        let mut played = Vec::new();
        for i in 0..40u64 {
            let now = i * FRAME_US + 10_000;
            // Datagram i carries frame i and again frame i - 1; every fifth datagram is lost.
            if i % 5 != 3 {
                jb.push(i, i * FRAME_US, vec![9; 30], now);
                if i > 0 {
                    jb.push_redundant(i - 1, (i - 1) * FRAME_US, vec![9; 30], now);
                }
            }
            if let Some(p) = jb.pull(now) {
                played.push(p);
            }
        }
        let concealed = played
            .iter()
            .filter(|p| matches!(p, Play::Conceal { .. }))
            .count();
        assert_eq!(concealed, 0, "{:?}", jb.stats);
        assert_eq!(jb.stats.late, 0, "{:?}", jb.stats);
        assert_eq!(jb.target_ms(), 40.0);
    }

    #[test]
    fn two_redundant_copies_cover_two_datagrams_lost_in_a_row() {
        let mut jb = AudioJitter::new();
        let mut concealed = 0;
        for i in 0..100u64 {
            let now = i * FRAME_US + 10_000;
            // Datagram i carries frames i, i - 1 and i - 2; datagrams 10k+3 and 10k+4 are lost.
            if !matches!(i % 10, 3 | 4) {
                jb.push(i, i * FRAME_US, vec![9; 30], now);
                for back in 1..=2 {
                    if i >= back {
                        jb.push_redundant(i - back, (i - back) * FRAME_US, vec![9; 30], now);
                    }
                }
            }
            if let Some(Play::Conceal { .. }) = jb.pull(now) {
                concealed += 1;
            }
        }
        // The first pair is lost before the buffer knows copies come two frames back.
        assert!(concealed <= 2, "{concealed} concealed, {:?}", jb.stats);
        assert_eq!(jb.target_ms(), 60.0);
    }

    #[test]
    fn losses_do_not_push_the_play_out_later_and_later() {
        // Two datagrams lost in a row every 50: each pair is concealed where it falls, and
        // the delay at the end is the delay at the start.
        let (_, _, lat) = run(1000, &|_| true, &|i| {
            (!matches!(i % 50, 20 | 21)).then_some(30_000)
        });
        let (first, last) = (lat[10], lat[lat.len() - 10]);
        assert_eq!(
            first, last,
            "latency {first} µs at the start, {last} µs at the end"
        );
    }
}
