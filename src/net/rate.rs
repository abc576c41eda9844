//! Rate adaptation: the coder's target is the user's rate, unless the path carries less.
//! - QUIC's congestion controller bounds it (congestion window over the round trip, half of
//!   it, as the media shares the path with acknowledgements and the other direction). At
//!   ~10 kbit/s that bound rarely bites: even a minimal window of two packets a round trip is
//!   far more, so
//! - the receiver's view of the queue decides (as in WebRTC's delay-based estimate): when the
//!   fastest frame of the last second took over 80 ms longer than the fastest of the last ten,
//!   and QUIC's smoothed round trip sits over 80 ms above its minimum, a bottleneck is filling
//!   and the target drops 15 % (at most twice a second); below 30 ms it grows by 0.5 kbit/s a
//!   second. Both, because each alone is fooled: the frames' transit counts from capture, so a
//!   sender whose analysis slows down looks queued; the round trip swings with plain jitter;
//! - datagrams the send buffer had to drop cut it by 30 %.
//!
//! Random loss alone does not lower the rate: at these rates the frames are tiny and sending
//! fewer bits would not make the network lose fewer of them.

/// Our own round trip this far (ms) over its least is a standing queue on our path, whatever
/// the other side reports: it shows before any frame has reached it to be measured (a call's
/// first seconds, voice alone, a room's watchers without our setup).
pub const OWN_QUEUE_MS: u32 = 150;
/// A queue this long (ms), seen by both measures, is a bottleneck filling; below
/// [`CLEAR_MS`] the path has room.
pub const QUEUE_MS: u32 = 80;
pub const CLEAR_MS: u32 = 30;

#[derive(Clone, Debug)]
pub struct RateControl {
    user_kbps: f32,
    /// The least the media can be brought to (the video's floor, the voice's least): a
    /// target below it would only wind up, the load staying where it is, and then take
    /// seconds to climb back before the voice got a bit more.
    least: f32,
    target: f32,
    drops_seen: u64,
    last_us: Option<u64>,
    last_cut_us: u64,
}

/// What the shell reads off the connection.
#[derive(Clone, Copy, Debug, Default)]
pub struct PathSample {
    pub rtt_us: u64,
    pub cwnd_bytes: u64,
    /// Datagrams dropped unsent so far (cumulative).
    pub send_drops: u64,
    /// The queue the peer last reported, ms.
    pub queue_ms: u32,
    /// QUIC's smoothed round trip over its minimum, ms.
    pub rtt_excess_ms: u32,
}

/// Below this the coder sends the head pose and little else.
pub const FLOOR_KBPS: f32 = 1.5;

impl RateControl {
    pub fn new(user_kbps: f32) -> Self {
        Self {
            user_kbps,
            least: FLOOR_KBPS,
            target: user_kbps,
            drops_seen: 0,
            last_us: None,
            last_cut_us: 0,
        }
    }

    /// The video's rate and the voice's (None: no voice) together; with voice the target
    /// goes no lower than the video's floor and the voice's least together.
    pub fn for_media(video_kbps: f32, voice_kbps: Option<f32>) -> Self {
        let mut r = Self::new(video_kbps + voice_kbps.unwrap_or(0.0));
        if let Some(v) = voice_kbps {
            r.least = FLOOR_KBPS + crate::audio::voice::MIN_KBPS.min(v);
        }
        r
    }

    pub fn set_user(&mut self, kbps: f32) {
        self.user_kbps = kbps;
        self.target = self.target.min(kbps);
    }

    pub fn user(&self) -> f32 {
        self.user_kbps
    }

    pub fn target(&self) -> f32 {
        self.target
    }

    /// The path's capacity estimate, kbit/s.
    pub fn path_kbps(s: &PathSample) -> f32 {
        let rtt = (s.rtt_us.max(1000)) as f32 / 1e6;
        0.5 * s.cwnd_bytes as f32 * 8.0 / rtt / 1000.0
    }

    pub fn update(&mut self, now_us: u64, s: &PathSample) -> f32 {
        let dt = self
            .last_us
            .map_or(0.0, |t| now_us.saturating_sub(t) as f32 / 1e6);
        self.last_us = Some(now_us);
        if s.send_drops > self.drops_seen {
            self.drops_seen = s.send_drops;
            self.target *= 0.7;
            self.last_cut_us = now_us;
        } else if s.queue_ms > QUEUE_MS && s.rtt_excess_ms > QUEUE_MS {
            if now_us >= self.last_cut_us + 500_000 {
                self.target *= 0.85;
                self.last_cut_us = now_us;
            }
        } else if s.queue_ms < CLEAR_MS {
            self.target += 0.5 * dt;
        }
        self.target = self
            .target
            .min(self.user_kbps)
            .min(Self::path_kbps(s))
            .max(self.least.min(self.user_kbps));
        self.target
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn follows_the_path_and_backs_off_on_drops() {
        let mut r = RateControl::new(8.0);
        let wide = PathSample {
            rtt_us: 50_000,
            cwnd_bytes: 12_000,
            send_drops: 0,
            queue_ms: 0,
            rtt_excess_ms: 0,
        };
        assert_eq!(r.update(0, &wide), 8.0);
        // A path of 2400 bytes a second: 9.6 kbit/s, half of it for the media.
        let narrow = PathSample {
            rtt_us: 1_000_000,
            cwnd_bytes: 1_200,
            send_drops: 0,
            queue_ms: 0,
            rtt_excess_ms: 0,
        };
        assert!((r.update(1_000_000, &narrow) - 4.8).abs() < 1e-3);
        let drops = PathSample {
            send_drops: 3,
            ..wide
        };
        let t = r.update(2_000_000, &drops);
        assert!((t - 4.8 * 0.7).abs() < 1e-3, "{t}");
        // Recovers 0.5 kbit/s a second, up to the user's rate.
        let t = r.update(4_000_000, &drops);
        assert!((t - (3.36 + 1.0)).abs() < 1e-3, "{t}");
        for s in 5..40 {
            r.update(s * 1_000_000, &drops);
        }
        assert_eq!(r.target(), 8.0);
        r.set_user(4.0);
        assert_eq!(r.update(41_000_000, &drops), 4.0);
    }

    #[test]
    fn with_voice_the_target_stops_at_what_the_media_can_be_cut_to() {
        let mut r = RateControl::for_media(8.0, Some(12.0));
        let queued = PathSample {
            rtt_us: 50_000,
            cwnd_bytes: 12_000,
            send_drops: 0,
            queue_ms: 300,
            rtt_excess_ms: 300,
        };
        for k in 0..40 {
            r.update(k * 500_000, &queued);
        }
        assert_eq!(r.target(), FLOOR_KBPS + 6.0);
        // So a drained queue gives the voice more at once, not after seconds of climbing.
        let clear = PathSample {
            queue_ms: 0,
            rtt_excess_ms: 0,
            ..queued
        };
        r.update(21_000_000, &clear);
        assert!(r.target() > FLOOR_KBPS + 6.0);
        // Without voice the video alone goes to its floor.
        let mut v = RateControl::new(8.0);
        for k in 0..40 {
            v.update(k * 500_000, &queued);
        }
        assert_eq!(v.target(), FLOOR_KBPS);
    }

    #[test]
    fn a_filling_queue_lowers_the_rate_until_it_drains() {
        let mut r = RateControl::new(8.0);
        let mut s = PathSample {
            rtt_us: 50_000,
            cwnd_bytes: 12_000,
            send_drops: 0,
            queue_ms: 200,
            rtt_excess_ms: 150,
        };
        r.update(0, &s);
        // Four updates a second for two seconds: at most two cuts a second.
        for k in 1..=8 {
            r.update(k * 250_000, &s);
        }
        let t = r.target();
        assert!((t - 8.0 * 0.85f32.powi(4)).abs() < 0.01, "{t}");
        // A slow sender (transit up, round trip not) or plain jitter (the reverse) is no queue.
        let (q, e) = (s.queue_ms, s.rtt_excess_ms);
        s.rtt_excess_ms = 5;
        assert_eq!(r.update(2_000_000, &s), t);
        (s.queue_ms, s.rtt_excess_ms) = (5, 150);
        assert_eq!(r.update(2_000_000, &s), t);
        (s.queue_ms, s.rtt_excess_ms) = (q, e);
        // A queue between the thresholds holds the rate; a drained one lets it grow.
        s.queue_ms = 50;
        assert_eq!(r.update(2_250_000, &s), t);
        s.queue_ms = 10;
        assert!((r.update(4_250_000, &s) - (t + 1.0)).abs() < 1e-3);
    }
}
