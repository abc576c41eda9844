//! Speech through the whole voice path on one clock: the coder, a link that delays or loses
//! each packet (the caller's `fate`), the play-out buffer pulled every 20 ms, the decoder.
//! What `facecall voice` measures, and the local reference a call's received speech is scored
//! against.

use std::time::Duration;

use anyhow::Result;

use super::jitter::{AudioJitter, JitterStats, Play};
use super::voice::{VoiceDecoder, VoiceEncoder};
use super::{FRAME_MS, FRAME_SAMPLES, SAMPLE_RATE};

/// Frames between sending one and hearing whether it arrived (a receiver report's delay),
/// and the frames the loss is measured over.
const REPORT_LAG: usize = 5;
const REPORT_WINDOW: usize = 100;
/// Marks a redundant copy among the frames in flight.
const REDUNDANT: u64 = 1 << 63;

#[derive(Debug, serde::Serialize)]
pub struct VoiceReport {
    pub frames: usize,
    /// Opus payload rate.
    pub kbps: f64,
    pub dtx_frames: usize,
    /// Copies of earlier frames sent beside later ones.
    pub redundant_frames: usize,
    pub jitter: JitterStats,
    /// The play-out delay the buffer settled on, ms.
    pub target_ms: f32,
    /// The longest run of concealed frames, ms.
    pub longest_gap_ms: u32,
}

/// `x` (mono, [`SAMPLE_RATE`]) sent as 20-ms packets; `fate(t)` gives the delays after which
/// the copies of a packet sent at `t` arrive (none: lost). Returns what the listener hears,
/// one sample per sample sent from the first played frame on, and the counts.
pub fn run(
    x: &[f32],
    kbps: f32,
    fate: &mut dyn FnMut(Duration) -> Vec<Duration>,
) -> Result<(Vec<f32>, VoiceReport)> {
    let frame = Duration::from_millis(FRAME_MS as u64);
    // The path's loss as the receiver would report it (a frame's fate known `REPORT_LAG`
    // frames later), which sets Opus's FEC and how many earlier frames go again beside each.
    let mut enc = VoiceEncoder::new(kbps, 0)?;
    let mut fates: std::collections::VecDeque<bool> = Default::default();
    // The last packets sent (seq, capture µs, bytes), for the redundant copies.
    let mut history: std::collections::VecDeque<(u64, u64, Vec<u8>)> = Default::default();
    let mut redundant_frames = 0usize;
    let mut dec = VoiceDecoder::new()?;
    let mut jb = AudioJitter::new();
    // (arrival µs, seq, capture µs, payload), in flight.
    let mut flight: Vec<(u64, u64, u64, Vec<u8>)> = Vec::new();
    let (mut bytes, mut dtx) = (0usize, 0usize);
    let frames = x.len().div_ceil(FRAME_SAMPLES);
    let mut out = Vec::with_capacity(x.len() + SAMPLE_RATE as usize);
    let (mut started, mut run_len, mut longest) = (false, 0u32, 0u32);
    // Past the last packet, long enough for the largest delay to drain.
    let ticks = frames + (1_000 / FRAME_MS) as usize;
    for tick in 0..ticks {
        if out.len() >= x.len() {
            break;
        }
        let now = frame * tick as u32;
        let now_us = now.as_micros() as u64;
        if tick < frames {
            let mut f = x[tick * FRAME_SAMPLES..((tick + 1) * FRAME_SAMPLES).min(x.len())].to_vec();
            f.resize(FRAME_SAMPLES, 0.0);
            let reported = fates.len().saturating_sub(REPORT_LAG);
            let loss =
                fates.iter().take(reported).filter(|&&l| l).count() as f32 / reported.max(1) as f32;
            // With k redundant copies a frame is lost only with all k + 1 datagrams: tell Opus
            // the loss that is left, or it trades quality for robustness twice.
            let k = super::voice::redundancy_for(loss);
            enc.set_loss((loss.powi(k as i32 + 1) * 100.0).round() as u8)?;
            let p = enc.encode(&f)?;
            let spares: Vec<(u64, u64, Vec<u8>)> = history.iter().rev().take(k).cloned().collect();
            bytes += p.len() + spares.iter().map(|s| s.2.len()).sum::<usize>();
            redundant_frames += spares.len();
            dtx += usize::from(p.len() <= super::voice::DTX_MAX_BYTES);
            let copies = fate(now);
            fates.push_back(copies.is_empty());
            if fates.len() > REPORT_WINDOW + REPORT_LAG {
                fates.pop_front();
            }
            for d in copies {
                let at = now_us + d.as_micros() as u64;
                flight.push((at, tick as u64, now_us, p.clone()));
                for (seq, cap, r) in &spares {
                    flight.push((at, REDUNDANT | seq, *cap, r.clone()));
                }
            }
            history.push_back((tick as u64, now_us, p));
            if history.len() > super::voice::MAX_REDUNDANCY {
                history.pop_front();
            }
        }
        flight.sort_by_key(|f| f.0);
        let due = flight.partition_point(|f| f.0 <= now_us);
        for (at, seq, cap, p) in flight.drain(..due) {
            if seq & REDUNDANT != 0 {
                jb.push_redundant(seq & !REDUNDANT, cap, p, at);
            } else {
                jb.push(seq, cap, p, at);
            }
        }
        let samples = match jb.pull(now_us) {
            None => {
                if started {
                    vec![0.0; FRAME_SAMPLES]
                } else {
                    continue;
                }
            }
            Some(Play::Packet { payload, .. }) => {
                run_len = 0;
                dec.decode(&payload)?
            }
            Some(Play::Fec { next, .. }) => {
                run_len = 0;
                dec.recover(&next)?
            }
            Some(Play::Conceal { .. }) => {
                run_len += 1;
                longest = longest.max(run_len);
                dec.conceal()?
            }
            Some(Play::Stretch) => vec![0.0; FRAME_SAMPLES],
        };
        started = true;
        out.extend(samples);
    }
    out.truncate(x.len());
    let seconds = x.len() as f64 / SAMPLE_RATE as f64;
    Ok((
        out,
        VoiceReport {
            frames,
            kbps: bytes as f64 * 8.0 / seconds.max(1e-9) / 1000.0,
            dtx_frames: dtx,
            redundant_frames,
            jitter: jb.stats,
            target_ms: jb.target_ms(),
            longest_gap_ms: longest * FRAME_MS,
        },
    ))
}
