//! What a running call shows and takes from the person in it, beside the report at its end:
//! the live figures the app plots, the bitrate ceiling its slider sets, and this side's own
//! analysed frames for the self view. Shared by reference; the call never waits on a reader.

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Mutex;

use crossbeam_channel as cb;

use crate::analysis::overlay::Seen;

/// Where a call stands, in the order a call goes through them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Phase {
    /// Learning this side's face (frames with a face so far, frames needed).
    #[default]
    Starting,
    Training {
        faces: u64,
        needed: u64,
    },
    /// Our setup is out; the other side's is not through yet.
    WaitingForPeer,
    Connected,
    Ended,
}

/// The call's figures over the last half second or so.
#[derive(Clone, Debug, Default)]
pub struct LiveStats {
    pub phase: Phase,
    pub rtt_ms: f64,
    /// Frames of the other side's concealed (lost or late) over the last interval.
    pub loss: f64,
    /// UDP payload rates, both ways, kbit/s.
    pub kbps_sent: f64,
    pub kbps_received: f64,
    /// What the rate control asks the coder for.
    pub target_kbps: f64,
    pub fps_sent: f64,
    pub fps_received: f64,
    pub concealed: u64,
    /// This side's frames dropped before the network (camera or queue too slow).
    pub dropped: u64,
    /// Milliseconds a frame spent in analysis and in coding (this side), in decoding and
    /// rendering (the other side's frames).
    pub analysis_ms: f64,
    pub encode_ms: f64,
    pub decode_ms: f64,
    /// This side's voice payload rate, what the rate control gives it, the play-out delay of
    /// the other side's voice and the share of it concealed (kbit/s, ms, 0..1).
    pub kbps_voice: f64,
    pub target_voice_kbps: f64,
    pub voice_delay_ms: f64,
    pub voice_concealed: f64,
}

/// Live figures and steering for one call (see the module note).
#[derive(Debug)]
pub struct Watch {
    /// The person's bitrate ceiling (f32 bits): the rate control never asks for more.
    kbps: AtomicU32,
    stats: Mutex<LiveStats>,
    /// This side's frames as analysed, for the self view (bounded: a slow viewer misses some).
    pub self_view: Option<cb::Sender<Seen>>,
}

impl Watch {
    pub fn new(kbps: f32, self_view: Option<cb::Sender<Seen>>) -> Self {
        Self {
            kbps: AtomicU32::new(kbps.to_bits()),
            stats: Mutex::new(LiveStats::default()),
            self_view,
        }
    }

    pub fn set_kbps(&self, kbps: f32) {
        self.kbps
            .store(kbps.clamp(1.0, 1000.0).to_bits(), Ordering::Relaxed);
    }

    pub fn kbps(&self) -> f32 {
        f32::from_bits(self.kbps.load(Ordering::Relaxed))
    }

    pub fn stats(&self) -> LiveStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    pub(super) fn update(&self, f: impl FnOnce(&mut LiveStats)) {
        if let Ok(mut s) = self.stats.lock() {
            f(&mut s);
        }
    }

    /// Offers a frame to the self view without waiting.
    pub(super) fn show_self(&self, seen: impl FnOnce() -> Seen) {
        if let Some(tx) = &self.self_view {
            if !tx.is_full() {
                let _ = tx.try_send(seen());
            }
        }
    }
}
