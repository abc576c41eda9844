//! What a call reports: the contract's stats line and the per-frame timings the latency
//! figures are joined from.

use std::time::Instant;

/// Per sent frame, µs from the epoch.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct SendTimes {
    pub seq: u64,
    pub capture: u64,
    pub picked: u64,
    pub analysed: u64,
    pub encoded: u64,
    pub sent: u64,
}

/// Per frame shown, µs from the epoch.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct RecvTimes {
    pub seq: u64,
    pub arrived: u64,
    pub played: u64,
    pub decoded: u64,
    pub shown: u64,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct QuicFrames {
    pub datagram: u64,
    pub ack: u64,
    pub stream: u64,
    pub ping: u64,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct CallReport {
    pub sent_frames: u64,
    pub received_frames: u64,
    pub concealed_frames: u64,
    /// Frame packets sent, kbit/s over the media phase.
    pub kbps_media: f64,
    /// UDP bytes quinn sent over the media phase (after the setup was through), kbit/s.
    pub kbps_wire: f64,
    pub rtt_ms: f64,
    /// Share of the peer's frames lost or damaged on the way.
    pub loss: f64,
    /// The same rates per second of the clip's own time (differ when replayed slower; the
    /// wire's is then an upper bound: acknowledgements a slow pace cannot piggyback).
    pub kbps_media_clip: f64,
    pub kbps_wire_clip: f64,
    /// Frames captured but not coded: the training frames, and those the pipeline was too
    /// slow for (dropped by the capture queue or by a full network queue).
    pub training_frames: u64,
    /// Frames captured after the setup went out, before the peer could decode them.
    pub waiting_frames: u64,
    /// The peer's capture index of the first frame shown (a recording's first frame).
    pub first_index: u64,
    pub skipped_capture: u64,
    pub skipped_network_queue: u64,
    /// Datagrams quinn's send buffer dropped (oldest first).
    pub send_drops: u64,
    /// Held frames in the recording for frames the peer skipped.
    pub peer_skipped: u64,
    pub late_frames: u64,
    pub damaged_frames: u64,
    /// Both setups of a progressive sender (the quick one and the trained one).
    pub setup_bytes_sent: u64,
    pub setup_bytes_received: u64,
    /// From the connection's start (paired) to the first picture of the peer on the screen, ms.
    pub first_picture_ms: Option<f64>,
    pub wire_bytes_total: u64,
    /// UDP datagrams quinn sent over the media phase, and frames of the whole call by kind:
    /// where QUIC's overhead goes.
    pub wire_datagrams: u64,
    pub quic_frames: QuicFrames,
    pub target_kbps: f64,
    /// The lowest target rate adaptation set, and the largest queue the peer reported.
    pub lowest_target_kbps: f64,
    pub peak_queue_ms: u32,
    pub jitter_delay_ms: f64,
    /// Captured frames left uncoded to lower the frame rate on a narrow path.
    pub skipped_for_rate: u64,
    /// The voice: Opus payload sent (copies included) per second of sound, the frames sent,
    /// the peer's frames that arrived first-hand, how much of the peer's sound was concealed,
    /// the longest concealed stretch, and the voice play-out delay at the end.
    pub kbps_audio: f64,
    pub audio_sent_frames: u64,
    pub audio_received_frames: u64,
    pub audio_concealed_ms: u64,
    pub audio_longest_gap_ms: u32,
    pub audio_delay_ms: f64,
    pub audio_redundant_frames: u64,
    /// Voice datagrams that rode in front of a video datagram, and those sent alone.
    pub audio_with_video: u64,
    pub audio_alone: u64,
    /// Frames held back (never sent) while the first picture crossed a narrow path.
    pub audio_held_frames: u64,
    /// The voice play-out buffer's counts (played, rebuilt, concealed, late, skipped and
    /// added silent frames, jumps).
    pub audio_jitter: crate::audio::jitter::JitterStats,
    /// Lip sync: the shown picture's capture time minus the sound's heard with it, ms.
    pub av_offset_ms: AvOffset,
    /// What the peer reported of our frames: (played, lost, late).
    pub peer_view: (u64, u64, u64),
    pub seconds: f64,
    /// How the call ended (in words in the JSON line, beside `failed`).
    pub ended: Ending,
    #[serde(skip)]
    pub send_times: Vec<SendTimes>,
    #[serde(skip)]
    pub recv_times: Vec<RecvTimes>,
}

/// The lip-sync offsets of a call's shown frames (ms): median and the 95th percentile of
/// their size, over `frames` frames shown while sound played.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct AvOffset {
    pub median: f64,
    pub p95_abs: f64,
    pub frames: u64,
}

/// Joins the frames shown (`recv`, by sequence) with their capture times on the peer's voice
/// clock (`video`: seq, capture µs) and the sound heard at the time (`audio`: when heard,
/// its capture µs, in time order).
pub fn av_offsets(video: &[(u64, u64)], audio: &[(u64, u64)], recv: &[RecvTimes]) -> AvOffset {
    let captures: std::collections::HashMap<u64, u64> = video.iter().copied().collect();
    let mut d: Vec<f64> = recv
        .iter()
        .filter_map(|r| {
            let v = *captures.get(&r.seq)?;
            let k = audio.partition_point(|a| a.0 <= r.shown).checked_sub(1)?;
            let (at, c) = audio[k];
            // Sound plays in 20-ms frames: beyond its frame (and a margin) none was playing.
            let since = r.shown - at;
            (since <= 40_000).then(|| (v as f64 - (c + since) as f64) / 1e3)
        })
        .collect();
    if d.is_empty() {
        return AvOffset::default();
    }
    d.sort_by(f64::total_cmp);
    let median = d[d.len() / 2];
    let mut a: Vec<f64> = d.iter().map(|x| x.abs()).collect();
    a.sort_by(f64::total_cmp);
    let p95 = a[((a.len() - 1) as f64 * 0.95).round() as usize];
    AvOffset {
        median: (median * 10.0).round() / 10.0,
        p95_abs: (p95 * 10.0).round() / 10.0,
        frames: d.len() as u64,
    }
}

/// How a call ended. A hang-up, ours or theirs, is a call that worked; the rest are failures,
/// each with its own exit code for scripts (`facecall call`; 1 stays bad input, 2 bad usage).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum Ending {
    #[default]
    HungUp,
    PeerHungUp,
    /// We hung up and the other side did not confirm it in time: ours was still a hang-up.
    HangUpUnanswered,
    /// The call never started: no answer, refused, pairing failed, or nobody called.
    NoPeer(String),
    LinkDropped(String),
    /// This side's camera, analysis or coder failed.
    SideFailed(String),
}

impl Ending {
    pub fn failed(&self) -> bool {
        self.exit_code() != 0
    }

    pub fn exit_code(&self) -> i32 {
        match self {
            Ending::HungUp | Ending::PeerHungUp | Ending::HangUpUnanswered => 0,
            Ending::NoPeer(_) => 3,
            Ending::LinkDropped(_) => 4,
            Ending::SideFailed(_) => 5,
        }
    }
}

impl std::fmt::Display for Ending {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Ending::HungUp => write!(f, "hung up"),
            Ending::PeerHungUp => write!(f, "the other side hung up"),
            Ending::HangUpUnanswered => write!(f, "the other side did not answer the hang-up"),
            Ending::NoPeer(e) => write!(f, "the call did not go through: {e}"),
            Ending::LinkDropped(e) => write!(f, "the link dropped: {e}"),
            Ending::SideFailed(e) => write!(f, "this side failed: {e}"),
        }
    }
}

impl serde::Serialize for Ending {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl CallReport {
    /// The report of a call that never started.
    pub fn no_peer(e: &anyhow::Error, seconds: f64) -> Self {
        Self {
            ended: Ending::NoPeer(format!("{e:#}")),
            seconds,
            ..Default::default()
        }
    }

    /// The voice figures from the call's state at its end.
    pub(super) fn voice(&mut self, st: &super::call_state::CallState) {
        if let Some(v) = st.voice_out() {
            let s = v.stats;
            let secs = s.frames as f64 * super::voice_link::FRAME_US as f64 / 1e6;
            if secs > 0.0 {
                self.kbps_audio = s.payload_bytes as f64 * 8.0 / secs / 1e3;
            }
            self.audio_sent_frames = s.frames;
            self.audio_redundant_frames = s.redundant_frames;
            self.audio_with_video = s.with_video;
            self.audio_alone = s.alone;
            self.audio_held_frames = s.held_frames;
        }
        let i = st.voice_in().stats();
        self.audio_received_frames = i.received;
        self.audio_jitter = i.jitter;
        self.audio_concealed_ms = i.jitter.concealed * super::voice_link::FRAME_US / 1000;
        self.audio_longest_gap_ms = i.longest_gap_ms;
        self.audio_delay_ms = st.voice_in().target_ms() as f64;
    }

    /// The contract's JSON stats line.
    pub fn json_line(&self) -> String {
        let mut v = serde_json::to_value(self).unwrap_or_default();
        if let Some(o) = v.as_object_mut() {
            o.insert("failed".into(), serde_json::json!(self.ended.failed()));
            for k in [
                "kbps_media",
                "kbps_wire",
                "rtt_ms",
                "kbps_media_clip",
                "kbps_wire_clip",
                "target_kbps",
                "lowest_target_kbps",
                "jitter_delay_ms",
                "kbps_audio",
                "audio_delay_ms",
            ] {
                if let Some(x) = o.get(k).and_then(|x| x.as_f64()) {
                    o.insert(k.into(), serde_json::json!((x * 100.0).round() / 100.0));
                }
            }
            if let Some(x) = o.get("loss").and_then(|x| x.as_f64()) {
                o.insert(
                    "loss".into(),
                    serde_json::json!((x * 10000.0).round() / 10000.0),
                );
            }
        }
        v.to_string()
    }
}

/// µs since `epoch`, the clock every timing of a call counts on.
pub(super) fn us(epoch: Instant) -> u64 {
    epoch.elapsed().as_micros() as u64
}
