//! Decoding a whole stream in order: one output frame per frame of the stream, whatever was
//! lost. A packet that fails its checksum or does not parse is concealed (the last good output
//! is held); a gap in the sequence numbers is filled the same way; a stream cut short is padded
//! to the setup's frame count.

use std::sync::Arc;

use anyhow::Result;
use image::RgbaImage;

use super::decoder::Decoder;
use super::fcv::Stream;
use crate::gpu::kernels::Kernels;
use crate::render::MeshRenderer;

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct DecodeStats {
    pub frames: usize,
    /// Frames whose packet was missing or damaged (held).
    pub concealed: usize,
    /// Packets that failed to parse (damaged, not merely missing).
    pub damaged: usize,
    pub seconds: f64,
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
    let mut stats = DecodeStats::default();
    let mut out = |img: RgbaImage, stats: &mut DecodeStats| -> Result<()> {
        stats.frames += 1;
        sink(img)
    };
    for packet in &stream.frames {
        if total > 0 && stats.frames >= total {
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
                    if total > 0 && stats.frames >= total {
                        break;
                    }
                    stats.concealed += 1;
                    out(dec.hold_before(), &mut stats)?;
                }
                if total == 0 || stats.frames < total {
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
    while stats.frames < total {
        stats.concealed += 1;
        out(dec.hold(), &mut stats)?;
    }
    stats.seconds = start.elapsed().as_secs_f64();
    Ok(stats)
}
