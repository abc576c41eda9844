//! A simulated bad network under the QUIC socket (`--impair`): what happens to each outgoing
//! UDP datagram, decided by a seeded generator so a run can be repeated.
//!
//! `loss=0.2,reorder=0.05,delay=80ms,jitter=100ms,dup=0.01,blackout=10s+3s`
//! - loss: probability a datagram vanishes; dup: probability it is sent twice;
//! - delay: fixed one-way delay; jitter: a uniform extra delay in [0, jitter);
//! - reorder: probability a datagram is held back by a further 2 × (delay + jitter) + 20 ms,
//!   so later ones overtake it;
//! - blackout=START+LENGTH: nothing gets through for LENGTH from START after the socket opens
//!   (repeatable: `blackout=10s+3s,blackout=30s+1s`);
//! - rate=BITS[@START]: a bottleneck of BITS a second (`rate=6kbit`, `rate=6000`), from START
//!   after the socket opens (`rate=3kbit@20s`: the setup crosses first), with a drop-tail
//!   queue of `queue=` (default 300ms): what it cannot carry waits, then is lost.
//! - way=up|down|both (rooms only): which way of the path to the relay is impaired (default
//!   both, each way with its own draws and bottleneck); `way=down,rate=20kbit` is a slow
//!   subscriber. A direct call impairs what each side sends.

use std::time::Duration;

use anyhow::{bail, Context, Result};

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Impairment {
    pub loss: f64,
    pub reorder: f64,
    pub dup: f64,
    pub delay: Duration,
    pub jitter: Duration,
    pub blackouts: Vec<(Duration, Duration)>,
    /// Bottleneck rate, bits a second (0: none), and its queue.
    pub rate_bps: u64,
    pub rate_from: Duration,
    pub queue: Option<Duration>,
    pub way: Way,
}

/// Which way of a room's path to the relay an impairment acts on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Way {
    #[default]
    Both,
    /// Towards the relay: what this participant publishes.
    Up,
    /// From the relay: what this participant receives.
    Down,
}

impl Way {
    pub fn up(self) -> bool {
        self != Way::Down
    }
    pub fn down(self) -> bool {
        self != Way::Up
    }
}

fn duration(s: &str) -> Result<Duration> {
    let s = s.trim();
    let (num, scale) = if let Some(v) = s.strip_suffix("ms") {
        (v, 1e-3)
    } else if let Some(v) = s.strip_suffix('s') {
        (v, 1.0)
    } else {
        (s, 1e-3)
    };
    let v: f64 = num
        .parse()
        .with_context(|| format!("'{s}' is not a duration (e.g. 80ms, 3s)"))?;
    if !(0.0..=3600.0).contains(&(v * scale)) {
        bail!("'{s}': a duration must be between 0 and an hour");
    }
    Ok(Duration::from_secs_f64(v * scale))
}

fn probability(k: &str, v: &str) -> Result<f64> {
    let p: f64 = v
        .parse()
        .with_context(|| format!("{k}={v}: not a number"))?;
    if !(0.0..=1.0).contains(&p) {
        bail!("{k}={v}: a probability must be in 0..1");
    }
    Ok(p)
}

impl Impairment {
    pub fn parse(spec: &str) -> Result<Self> {
        let mut m = Impairment::default();
        for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let (k, v) = item
                .split_once('=')
                .with_context(|| format!("--impair: '{item}' is not KEY=VALUE"))?;
            match k {
                "loss" => m.loss = probability(k, v)?,
                "reorder" => m.reorder = probability(k, v)?,
                "dup" => m.dup = probability(k, v)?,
                "delay" => m.delay = duration(v)?,
                "jitter" => m.jitter = duration(v)?,
                "rate" => {
                    let (v, from) = match v.split_once('@') {
                        Some((r, t)) => (r, duration(t)?),
                        None => (v, Duration::ZERO),
                    };
                    m.rate_from = from;
                    let (num, scale) = match v.strip_suffix("kbit") {
                        Some(n) => (n, 1000.0),
                        None => (v.strip_suffix("bit").unwrap_or(v), 1.0),
                    };
                    let r: f64 = num
                        .parse()
                        .with_context(|| format!("rate={v}: expected e.g. 6kbit"))?;
                    if !(100.0..=1e10).contains(&(r * scale)) {
                        bail!("rate={v}: between 100 bit/s and 10 Gbit/s");
                    }
                    m.rate_bps = (r * scale) as u64;
                }
                "queue" => m.queue = Some(duration(v)?),
                "way" => {
                    m.way = match v {
                        "up" => Way::Up,
                        "down" => Way::Down,
                        "both" => Way::Both,
                        _ => bail!("way={v}: up, down or both"),
                    }
                }
                "blackout" => {
                    let (a, b) = v.split_once('+').with_context(|| {
                        format!("blackout={v}: expected START+LENGTH, e.g. 10s+3s")
                    })?;
                    m.blackouts.push((duration(a)?, duration(b)?));
                }
                _ => bail!(
                    "--impair: unknown key '{k}' (loss, reorder, delay, jitter, dup, blackout, rate, queue, way)"
                ),
            }
        }
        Ok(m)
    }

    pub fn is_clean(&self) -> bool {
        *self == Impairment::default()
    }

    /// The delays after which copies of a datagram sent at `since_start` leave (none: lost).
    pub fn fate(&self, since_start: Duration, rng: &mut Rng) -> Vec<Duration> {
        if self
            .blackouts
            .iter()
            .any(|&(a, l)| since_start >= a && since_start < a + l)
        {
            return Vec::new();
        }
        if rng.uniform() < self.loss {
            return Vec::new();
        }
        let copies = if rng.uniform() < self.dup { 2 } else { 1 };
        (0..copies)
            .map(|_| {
                let mut d = self.delay + self.jitter.mul_f64(rng.uniform());
                if rng.uniform() < self.reorder {
                    d += (self.delay + self.jitter) * 2 + Duration::from_millis(20);
                }
                d
            })
            .collect()
    }
}

/// A bottleneck link: one datagram at a time at `rate_bps`, a drop-tail queue of `queue`.
#[derive(Clone, Debug)]
pub struct Bottleneck {
    rate_bps: u64,
    from: Duration,
    queue: Duration,
    /// When the link is free again, from the socket's start.
    free_at: Duration,
}

impl Bottleneck {
    pub fn new(plan: &Impairment) -> Option<Self> {
        (plan.rate_bps > 0).then(|| Self {
            rate_bps: plan.rate_bps,
            from: plan.rate_from,
            queue: plan.queue.unwrap_or(Duration::from_millis(300)),
            free_at: Duration::ZERO,
        })
    }

    /// A datagram of `bytes` reaching the link at `at`: when it leaves it, or None when the
    /// queue is full.
    pub fn admit(&mut self, at: Duration, bytes: usize) -> Option<Duration> {
        if at < self.from {
            return Some(at);
        }
        let start = self.free_at.max(at);
        if start - at > self.queue {
            return None;
        }
        let done = start + Duration::from_secs_f64(bytes as f64 * 8.0 / self.rate_bps as f64);
        self.free_at = done;
        Some(done)
    }
}

/// splitmix64: small, seedable, good enough to decide packet fates.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_issue_examples() {
        let m =
            Impairment::parse("loss=0.2,reorder=0.05,delay=80ms,jitter=100ms,dup=0.01").unwrap();
        assert_eq!(m.loss, 0.2);
        assert_eq!(m.delay, Duration::from_millis(80));
        assert_eq!(m.jitter, Duration::from_millis(100));
        let b = Impairment::parse("blackout=10s+3s").unwrap();
        assert_eq!(
            b.blackouts,
            vec![(Duration::from_secs(10), Duration::from_secs(3))]
        );
        assert!(Impairment::parse("").unwrap().is_clean());
        for bad in ["loss=2", "loss", "speed=3", "delay=fast", "blackout=10s"] {
            assert!(Impairment::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn fates_follow_the_probabilities() {
        let m = Impairment::parse("loss=0.2,dup=0.1,jitter=100ms,reorder=0.05").unwrap();
        let mut rng = Rng::new(5);
        let n = 20_000;
        let (mut lost, mut copies, mut held) = (0, 0, 0);
        for _ in 0..n {
            let f = m.fate(Duration::from_secs(1), &mut rng);
            if f.is_empty() {
                lost += 1;
            }
            copies += f.len();
            held += f
                .iter()
                .filter(|d| **d >= Duration::from_millis(220))
                .count();
            assert!(f.iter().all(|d| *d < Duration::from_millis(320)));
        }
        let r = |x: usize| x as f64 / n as f64;
        assert!((r(lost) - 0.2).abs() < 0.015, "{}", r(lost));
        assert!((r(copies) - 0.8 * 1.1).abs() < 0.02, "{}", r(copies));
        assert!((r(held) - 0.88 * 0.05).abs() < 0.01, "{}", r(held));
        let b = Impairment::parse("blackout=10s+3s").unwrap();
        assert!(b.fate(Duration::from_secs(11), &mut rng).is_empty());
        assert_eq!(b.fate(Duration::from_secs(13), &mut rng).len(), 1);
    }

    #[test]
    fn a_bottleneck_queues_then_drops() {
        let m = Impairment::parse("rate=8kbit,queue=100ms").unwrap();
        assert_eq!(m.rate_bps, 8000);
        let mut b = Bottleneck::new(&m).unwrap();
        // 100-byte datagrams take 100 ms each at 8 kbit/s.
        let ms = Duration::from_millis;
        assert_eq!(b.admit(ms(0), 100), Some(ms(100)));
        assert_eq!(b.admit(ms(0), 100), Some(ms(200)), "waits its turn");
        assert_eq!(b.admit(ms(50), 100), None, "150 ms of queue ahead: dropped");
        assert_eq!(b.admit(ms(150), 100), Some(ms(300)), "50 ms ahead: queued");
        assert_eq!(b.admit(ms(1000), 100), Some(ms(1100)), "drained");
        assert!(Impairment::parse("rate=fast").is_err());
        let late = Impairment::parse("rate=8kbit@2s").unwrap();
        let mut b = Bottleneck::new(&late).unwrap();
        assert_eq!(b.admit(ms(0), 1000), Some(ms(0)), "no bottleneck yet");
        assert_eq!(b.admit(ms(2000), 100), Some(ms(2100)));
        assert!(Bottleneck::new(&Impairment::default()).is_none());
    }
}
