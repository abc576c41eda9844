//! Decoding a whole stream in order: one output frame per frame of the stream, whatever was
//! lost. A packet that fails its checksum or does not parse is concealed (the last good output
//! is held); a gap in the sequence numbers is filled the same way (at most 127 frames, the
//! 8-bit sequence number's reach). After the last packet, a stream that counts more frames
//! than it holds is padded towards the setup's count for at most `TAIL_SECONDS`: a stream
//! whose last packets were lost still ends on its count, and one cut off, or re-sealed to
//! claim frames it never held, costs a bounded tail, not a write without end.

use std::sync::Arc;

use anyhow::Result;
use image::RgbaImage;

use super::decoder::Decoder;
use super::fcv::Stream;
use crate::gpu::kernels::Kernels;
use crate::render::MeshRenderer;

/// The longest a decoder holds the last picture after a stream's last packet, seconds.
pub const TAIL_SECONDS: f64 = 2.0;

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct DecodeStats {
    pub frames: usize,
    /// Frames whose packet was missing or damaged (held).
    pub concealed: usize,
    /// Packets that failed to parse (damaged, not merely missing).
    pub damaged: usize,
    /// The frames the setup counts (0: open-ended).
    pub counted: usize,
    /// Of the concealed frames, those held after the last packet.
    pub tail: usize,
    pub seconds: f64,
}

impl DecodeStats {
    /// Frames the setup counts that were not written (past the tail).
    pub fn missing(&self) -> usize {
        self.counted.saturating_sub(self.frames)
    }
}

/// What a decode should tell its user about the stream's end, if anything: a stream that
/// holds fewer frames than it counts, or bytes after its last whole packet.
pub fn describe_end(stream: &Stream, stats: &DecodeStats) -> Option<String> {
    let short = stats.tail > 0 || stats.missing() > 0;
    let mut parts = Vec::new();
    if short {
        parts.push(format!(
            "the stream is cut short: its setup counts {} frames, its packets reach {}; {} held after the last{}",
            stats.counted,
            stats.frames - stats.tail,
            stats.tail,
            if stats.missing() > 0 {
                format!(
                    " (at most {TAIL_SECONDS} s), {} not written",
                    stats.missing()
                )
            } else {
                String::new()
            }
        ));
    }
    if stream.trailing > 0 {
        parts.push(if short {
            format!("{} bytes at its end are no whole packet", stream.trailing)
        } else {
            format!(
                "{} bytes after its last packet are not part of the stream (ignored); every frame is there",
                stream.trailing
            )
        });
    }
    (!parts.is_empty()).then(|| parts.join("; "))
}

/// Drops each frame packet with probability `p` (a fixed-seed generator: a run is repeatable).
pub fn drop_packets(frames: &[Vec<u8>], p: f64, seed: u64) -> Vec<Vec<u8>> {
    let mut s = seed ^ 0x9e37_79b9_7f4a_7c15;
    frames
        .iter()
        .filter(|_| {
            // splitmix64
            s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 53) as f64 >= p
        })
        .cloned()
        .collect()
}

pub fn decode_stream(
    k: &dyn Kernels,
    renderer: Option<Arc<MeshRenderer>>,
    stream: &Stream,
    sink: &mut dyn FnMut(RgbaImage) -> Result<()>,
) -> Result<DecodeStats> {
    let start = std::time::Instant::now();
    let mut dec = Decoder::new(&stream.setup, renderer)?;
    let total = dec.setup.frames as usize;
    let tail = (TAIL_SECONDS * dec.setup.fps()).ceil() as usize;
    let mut stats = DecodeStats {
        counted: total,
        ..Default::default()
    };
    let room = |stats: &DecodeStats| total == 0 || stats.frames < total;
    let mut out = |img: RgbaImage, stats: &mut DecodeStats| -> Result<()> {
        stats.frames += 1;
        sink(img)
    };
    for packet in &stream.frames {
        if !room(&stats) {
            break;
        }
        let expected = (stats.frames % 256) as u8;
        match dec.frame(k, packet) {
            Ok((seq, img)) => {
                let gap = seq.wrapping_sub(expected) as usize;
                if gap >= 128 {
                    // A duplicate or a late packet: already concealed.
                    continue;
                }
                for _ in 0..gap {
                    if !room(&stats) {
                        break;
                    }
                    stats.concealed += 1;
                    out(dec.hold_before(), &mut stats)?;
                }
                if room(&stats) {
                    out(img, &mut stats)?;
                }
            }
            Err(_) => {
                stats.damaged += 1;
                stats.concealed += 1;
                out(dec.hold(), &mut stats)?;
            }
        }
    }
    let end = total.min(stats.frames + tail);
    while stats.frames < end {
        stats.concealed += 1;
        stats.tail += 1;
        out(dec.hold(), &mut stats)?;
    }
    stats.seconds = start.elapsed().as_secs_f64();
    Ok(stats)
}
