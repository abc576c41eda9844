//! Speech through the whole voice path on one clock: the coder, a link that delays or loses
//! each packet (the caller's `fate`), the play-out buffer pulled every 20 ms, the decoder.
//! What `facecall voice` measures, and the local reference a call's received speech is scored
//! against.

use std::time::Duration;

use anyhow::Result;

use super::jitter::{AudioJitter, JitterStats, Play};
use super::voice::{VoiceDecoder, VoiceEncoder};
use super::{FRAME_MS, FRAME_SAMPLES, SAMPLE_RATE};

#[derive(Debug, serde::Serialize)]
pub struct VoiceReport {
    pub frames: usize,
    /// Opus payload rate.
    pub kbps: f64,
    pub dtx_frames: usize,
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
    let mut enc = VoiceEncoder::new(kbps, 10)?;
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
            let p = enc.encode(&f)?;
            bytes += p.len();
            dtx += usize::from(p.len() <= super::voice::DTX_MAX_BYTES);
            for d in fate(now) {
                flight.push((
                    now_us + d.as_micros() as u64,
                    tick as u64,
                    now_us,
                    p.clone(),
                ));
            }
        }
        flight.sort_by_key(|f| f.0);
        let due = flight.partition_point(|f| f.0 <= now_us);
        for (at, seq, cap, p) in flight.drain(..due) {
            jb.push(seq, cap, p, at);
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
            jitter: jb.stats,
            target_ms: jb.target_ms(),
            longest_gap_ms: longest * FRAME_MS,
        },
    ))
}
