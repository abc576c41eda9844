//! The receiver's jitter buffer: frames wait until their play-out time, on the sender's clock
//! (capture index × frame period) shifted by the smallest transit seen lately plus an adaptive
//! delay, the 95th percentile of the recent transit spread. A frame still missing when a
//! later one is due is declared lost (the decoder then holds the last good picture); one that
//! arrives after that is late and dropped. Time is a plain microsecond count the caller
//! supplies, so tests run it on a fake clock.

use std::collections::{BTreeMap, VecDeque};

#[derive(Clone, Debug)]
pub struct JitterConfig {
    /// The sender's frame period, µs.
    pub period_us: u64,
    /// Bounds of the adaptive delay, µs.
    pub min_delay_us: u64,
    pub max_delay_us: u64,
    /// How far back the transit statistics look, µs.
    pub window_us: u64,
}

impl JitterConfig {
    pub fn for_fps(fps: f64) -> Self {
        Self {
            period_us: (1e6 / fps.max(1.0)).round() as u64,
            min_delay_us: 10_000,
            max_delay_us: 600_000,
            window_us: 3_000_000,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Playout {
    Frame {
        seq: u64,
        index: u64,
        packet: Vec<u8>,
    },
    /// Frame `seq` never came in time: show the last good picture.
    Lost { seq: u64 },
}

#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct JitterStats {
    pub played: u64,
    pub lost: u64,
    pub late: u64,
    pub duplicates: u64,
    /// Frames refused for being implausibly far ahead.
    pub refused: u64,
    pub delay_ms: f64,
}

pub struct JitterBuffer {
    cfg: JitterConfig,
    next: u64,
    frames: BTreeMap<u64, (u64, Vec<u8>)>,
    /// (arrival, transit) of recent frames, transit = arrival − index × period (µs, signed).
    samples: VecDeque<(u64, i64)>,
    /// The same over the last ten seconds, for the queueing estimate.
    history: TransitFloor,
    offset: Option<i64>,
    delay: f64,
    pub stats: JitterStats,
}

/// Frames' transits (µs, on any clock that offsets them alike) over the last ten seconds,
/// for how far the least of them has risen.
#[derive(Debug, Default, Clone)]
pub struct TransitFloor {
    history: VecDeque<(u64, i64)>,
}

impl TransitFloor {
    /// Frame `index` of a stream of period `period_us`, seen at `now`; its transit.
    pub fn push_frame(&mut self, now: u64, index: u64, period_us: u64) -> i64 {
        let transit = now as i64 - (index * period_us) as i64;
        self.push(now, transit);
        transit
    }

    pub fn push(&mut self, now: u64, transit: i64) {
        self.history.push_back((now, transit));
        while self.history.len() > 1024
            || self
                .history
                .front()
                .is_some_and(|&(t, _)| t + HISTORY_US < now)
        {
            self.history.pop_front();
        }
    }

    /// How far the smallest transit of the last second sits above the smallest of the last
    /// ten, µs: a queue building up. Jitter alone leaves it near zero (the fastest frame of a
    /// second still gets through fast); a bottleneck raises every frame's transit.
    pub fn queue_us(&self, now: u64) -> u64 {
        let recent = self
            .history
            .iter()
            .filter(|&&(t, _)| t + 1_000_000 >= now)
            .map(|s| s.1);
        let (n, min_recent) = recent.fold((0, i64::MAX), |(n, m), v| (n + 1, m.min(v)));
        if n < 3 {
            return 0;
        }
        let base = self.history.iter().map(|s| s.1).min().unwrap_or(min_recent);
        (min_recent - base).max(0) as u64
    }
}

/// A frame this far ahead of the play-out point is not plausible from an honest sender.
const MAX_AHEAD: u64 = 2048;
const MAX_BUFFERED: usize = 512;
const HISTORY_US: u64 = 10_000_000;

impl JitterBuffer {
    pub fn new(cfg: JitterConfig) -> Self {
        let delay = cfg.min_delay_us as f64;
        Self {
            cfg,
            next: 0,
            frames: BTreeMap::new(),
            samples: VecDeque::new(),
            history: TransitFloor::default(),
            offset: None,
            delay,
            stats: JitterStats::default(),
        }
    }

    /// The next sequence number to play (everything before it is played or given up).
    pub fn next_seq(&self) -> u64 {
        self.next
    }

    /// Plays from `seq` on, when nothing came before: a late joiner's first frame is a
    /// frame well into the sender's stream, not a loss of all the frames before it.
    pub fn start_at(&mut self, seq: u64) {
        if self.frames.is_empty() && self.stats.played + self.stats.lost == 0 {
            self.next = seq;
        }
    }

    /// The capture index of the first buffered frame.
    pub fn first_index(&self) -> Option<u64> {
        self.frames.first_key_value().map(|(_, &(i, _))| i)
    }

    pub fn delay_us(&self) -> u64 {
        self.delay as u64
    }

    pub fn push(&mut self, now: u64, seq: u64, index: u64, packet: Vec<u8>) {
        if seq < self.next {
            self.stats.late += 1;
            return;
        }
        if seq >= self.next + MAX_AHEAD || self.frames.len() >= MAX_BUFFERED {
            self.stats.refused += 1;
            return;
        }
        if self.frames.contains_key(&seq) {
            self.stats.duplicates += 1;
            return;
        }
        self.frames.insert(seq, (index, packet));
        let transit = self.history.push_frame(now, index, self.cfg.period_us);
        self.samples.push_back((now, transit));
        while self
            .samples
            .front()
            .is_some_and(|&(t, _)| t + self.cfg.window_us < now)
        {
            self.samples.pop_front();
        }
        let floor = self.samples.iter().map(|s| s.1).min().unwrap_or(transit);
        self.offset = Some(floor);
        let mut spread: Vec<i64> = self.samples.iter().map(|s| s.1 - floor).collect();
        spread.sort_unstable();
        let p95 = spread[(spread.len() * 95 / 100).min(spread.len() - 1)] as f64;
        let target = (p95 + self.cfg.min_delay_us as f64)
            .clamp(self.cfg.min_delay_us as f64, self.cfg.max_delay_us as f64);
        // Up at once (a late frame is a lost one), down slowly (do not chase one calm second).
        self.delay = if target > self.delay {
            target
        } else {
            self.delay + 0.02 * (target - self.delay)
        };
        self.stats.delay_ms = self.delay / 1000.0;
    }

    /// How far the frames' transit has risen lately (`TransitFloor::queue_us`): a queue on
    /// the path, or in the sender's pipeline (which the sender takes off).
    pub fn queue_us(&self, now: u64) -> u64 {
        self.history.queue_us(now)
    }

    fn due(&self, index: u64) -> u64 {
        let t = self.offset.unwrap_or(0) + (index * self.cfg.period_us) as i64 + self.delay as i64;
        t.max(0) as u64
    }

    /// Frames (and losses) whose play-out time has come, in order.
    pub fn poll(&mut self, now: u64) -> Vec<Playout> {
        self.poll_while(|b, index| now >= b.due(index))
    }

    /// Frames (and losses) of capture index below `end`, in order: play-out on another clock
    /// (the sound's, for lip sync).
    pub fn poll_before_index(&mut self, end: u64) -> Vec<Playout> {
        self.poll_while(|_, index| index < end)
    }

    fn poll_while(&mut self, due: impl Fn(&Self, u64) -> bool) -> Vec<Playout> {
        let mut out = Vec::new();
        while let Some((&seq, &(index, _))) = self.frames.first_key_value() {
            if !due(self, index) {
                break;
            }
            while self.next < seq {
                out.push(Playout::Lost { seq: self.next });
                self.stats.lost += 1;
                self.next += 1;
            }
            if let Some((index, packet)) = self.frames.remove(&seq) {
                out.push(Playout::Frame { seq, index, packet });
                self.stats.played += 1;
            }
            self.next = seq + 1;
        }
        out
    }

    /// The time the next buffered frame falls due (for the caller's timer).
    pub fn next_due(&self) -> Option<u64> {
        self.frames
            .first_key_value()
            .map(|(_, &(i, _))| self.due(i))
    }

    /// The end of the stream, `end` frames sent in all: what is buffered plays at once and
    /// what never came is lost.
    pub fn finish(&mut self, end: u64) -> Vec<Playout> {
        let mut out = Vec::new();
        while self.next < end.min(self.next + MAX_AHEAD) {
            let seq = self.next;
            match self.frames.remove(&seq) {
                Some((index, packet)) => {
                    out.push(Playout::Frame { seq, index, packet });
                    self.stats.played += 1;
                }
                None => {
                    out.push(Playout::Lost { seq });
                    self.stats.lost += 1;
                }
            }
            self.next += 1;
        }
        self.frames.clear();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::impair::Rng;

    /// Sends `n` frames at 25 fps through a link with `loss` and uniform `jitter_ms`; returns
    /// the play-out sequence and the buffer.
    fn simulate(n: u64, loss: f64, jitter_ms: f64, seed: u64) -> (Vec<Playout>, JitterBuffer) {
        let mut jb = JitterBuffer::new(JitterConfig::for_fps(25.0));
        let mut s = Rng::new(seed);
        let mut arrivals: Vec<(u64, u64)> = Vec::new();
        for i in 0..n {
            if s.uniform() < loss {
                continue;
            }
            let t = 5_000_000 + i * 40_000 + 30_000 + (s.uniform() * jitter_ms * 1000.0) as u64;
            arrivals.push((t, i));
        }
        arrivals.sort();
        let mut out = Vec::new();
        let mut a = 0;
        let end = 5_000_000 + n * 40_000 + 2_000_000;
        let mut now = 5_000_000;
        while now < end {
            while a < arrivals.len() && arrivals[a].0 <= now {
                let i = arrivals[a].1;
                jb.push(now, i, i, vec![i as u8]);
                a += 1;
            }
            out.extend(jb.poll(now));
            now += 1_000;
        }
        out.extend(jb.finish(n));
        (out, jb)
    }

    fn check_order(out: &[Playout], n: u64) {
        assert_eq!(out.len() as u64, n, "one output per frame sent");
        for (i, p) in out.iter().enumerate() {
            let seq = match p {
                Playout::Frame { seq, .. } | Playout::Lost { seq } => *seq,
            };
            assert_eq!(seq, i as u64);
        }
    }

    #[test]
    fn clean_link_plays_every_frame_at_a_small_delay() {
        let (out, jb) = simulate(500, 0.0, 0.0, 1);
        check_order(&out, 500);
        assert_eq!(jb.stats.lost, 0);
        assert!(jb.stats.delay_ms < 15.0, "{}", jb.stats.delay_ms);
    }

    #[test]
    fn jitter_raises_the_delay_so_reordered_frames_still_play() {
        let (out, jb) = simulate(1000, 0.0, 100.0, 2);
        check_order(&out, 1000);
        // 100 ms of uniform jitter: the delay settles near its 95th percentile.
        assert!(
            (85.0..130.0).contains(&jb.stats.delay_ms),
            "{}",
            jb.stats.delay_ms
        );
        assert!(jb.stats.lost <= 15, "{} lost to lateness", jb.stats.lost);
    }

    #[test]
    fn losses_are_concealed_one_for_one() {
        let (out, jb) = simulate(1000, 0.2, 50.0, 3);
        check_order(&out, 1000);
        let lost = out
            .iter()
            .filter(|p| matches!(p, Playout::Lost { .. }))
            .count();
        assert!((150..260).contains(&lost), "{lost}");
        assert_eq!(jb.stats.lost as usize, lost);
    }

    #[test]
    fn blackout_resumes_at_once() {
        let mut jb = JitterBuffer::new(JitterConfig::for_fps(25.0));
        let mut played_at = Vec::new();
        for step in 0..10_000u64 {
            let now = step * 1000;
            if now % 40_000 == 0 {
                let i = now / 40_000;
                // Nothing gets through between 2 s and 5 s.
                if !(2_000_000..5_000_000).contains(&now) {
                    jb.push(now + 20_000, i, i, vec![]);
                }
            }
            for p in jb.poll(now + 20_000) {
                if let Playout::Frame { seq, .. } = p {
                    played_at.push((seq, now));
                }
            }
        }
        let first_after = played_at.iter().find(|(s, _)| *s >= 125).unwrap();
        assert!(first_after.1 < 5_100_000, "resumed at {} µs", first_after.1);
        assert_eq!(jb.stats.lost, 75);
    }

    #[test]
    fn a_growing_queue_shows_and_jitter_does_not() {
        let mut jb = JitterBuffer::new(JitterConfig::for_fps(25.0));
        let mut rng = Rng::new(9);
        // 5 s of 100 ms uniform jitter: no queue.
        for i in 0..125u64 {
            let at = i * 40_000 + (rng.uniform() * 100_000.0) as u64;
            jb.push(at, i, i, vec![]);
            jb.poll(at);
        }
        // Far below the 80 ms the rate control reacts to.
        assert!(
            jb.queue_us(5_000_000) < 40_000,
            "{}",
            jb.queue_us(5_000_000)
        );
        // Then every frame 10 ms later than the one before: a queue filling up.
        for k in 0..50u64 {
            let i = 125 + k;
            let at = i * 40_000 + 10_000 * k;
            jb.push(at, i, i, vec![]);
            jb.poll(at);
        }
        let q = jb.queue_us(175 * 40_000 + 500_000);
        assert!(q > 250_000, "{q}");
    }

    #[test]
    fn late_duplicate_and_wild_frames_are_counted_not_played() {
        let mut jb = JitterBuffer::new(JitterConfig::for_fps(25.0));
        jb.push(0, 0, 0, vec![0]);
        jb.push(0, 0, 0, vec![0]);
        jb.push(0, 1_000_000, 1_000_000, vec![9]);
        let out = jb.poll(100_000);
        assert_eq!(out.len(), 1);
        jb.push(100_000, 0, 0, vec![0]);
        assert_eq!(jb.stats.duplicates, 1);
        assert_eq!(jb.stats.refused, 1);
        assert_eq!(jb.stats.late, 1);
    }
}
