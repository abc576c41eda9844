//! `.fcv` files: the magic `FCV2`, the setup packet behind its length (a LEB128 varint),
//! then one record a frame: its length, the frame packet's bits and one check byte. Lengths
//! are bounded before anything is read into memory.
//!
//! A frame record leaves out what the file says by itself: the packet's version and kind
//! (the magic), its sequence number (the record's place) and its 16-bit checksum, for which a
//! check byte stands (the low 8 bits of the CRC-32 of the sequence number and the bits).
//! At 4 kbit/s and 25 frames a second a frame has 160 bits: the packet's 32 bits around its
//! fields were a fifth of them, the record's 16 are a tenth. A record that fails its check
//! reads as an empty packet, which the decoder counts damaged and conceals.

use std::io::{Read, Write};

use anyhow::{bail, Context, Result};

use super::packet::{
    frame_bits, frame_from_bits, FRAME_OVERHEAD, MAX_FRAME_PACKET, MAX_SETUP_BODY,
};
use super::varint;

pub const MAGIC: &[u8; 4] = b"FCV2";
/// The magic of the streams before frame records (whole frame packets, bitstream version 1).
const MAGIC_V1: &[u8; 4] = b"FCV1";

/// The bytes the setup packet takes in the file, its length and the magic included.
pub fn setup_record_len(setup: &[u8]) -> usize {
    MAGIC.len() + varint::len(setup.len() as u64) + setup.len()
}

/// The bytes a frame packet `packet_len` long takes in the file as its record.
pub fn frame_record_len(packet_len: usize) -> usize {
    let n = packet_len.saturating_sub(FRAME_OVERHEAD) + 1;
    varint::len(n as u64) + n
}

fn check_byte(seq: u8, bits: &[u8]) -> u8 {
    let mut h = crc32fast::Hasher::new();
    h.update(&[seq]);
    h.update(bits);
    h.finalize() as u8
}

/// Writes a stream: `frames` are frame packets, frame i's sequence number i mod 256 (a file
/// holds every frame, in order).
pub fn write(out: &mut dyn Write, setup: &[u8], frames: &[Vec<u8>]) -> Result<()> {
    let mut buf = MAGIC.to_vec();
    varint::put(setup.len() as u64, &mut buf);
    buf.extend_from_slice(setup);
    for (i, p) in frames.iter().enumerate() {
        let bits = frame_bits(p).with_context(|| format!("frame {i}"))?;
        let seq = p[1];
        if seq != i as u8 {
            bail!("frame {i} has sequence number {seq}: a file holds every frame in order");
        }
        varint::put((bits.len() + 1) as u64, &mut buf);
        buf.extend_from_slice(bits);
        buf.push(check_byte(seq, bits));
    }
    out.write_all(&buf)?;
    Ok(())
}

/// Reads an `.fcv` stream: the setup packet and the frame packets. A damaged tail (a length
/// past the end, an oversized record, bytes appended) ends the list, and `trailing` counts
/// its bytes; what came before is kept.
pub struct Stream {
    pub setup: Vec<u8>,
    pub frames: Vec<Vec<u8>>,
    /// Bytes after the last whole record (0: the file ends on a record).
    pub trailing: usize,
}

impl Stream {
    /// Whether the file ends in something that is no whole record: a record cut off, or bytes
    /// appended (which of the two the setup's frame count tells: `stream::describe_end`).
    pub fn truncated(&self) -> bool {
        self.trailing > 0
    }
}

/// A length: at most 2^35 - 1 (five bytes), which anything the bounds let through is.
fn read_len(bytes: &[u8], pos: &mut usize) -> Option<usize> {
    let mut at = *pos;
    let v = varint::get(bytes, &mut at).filter(|&v| v < 1 << 35)?;
    *pos = at;
    usize::try_from(v).ok()
}

pub fn parse(bytes: &[u8]) -> Result<Stream> {
    if bytes.len() >= 4 && &bytes[..4] == MAGIC_V1 {
        bail!("a stream of an older facecall (FCV1): encode its clip again");
    }
    if bytes.len() < 4 || &bytes[..4] != MAGIC {
        bail!("not a facecall stream (no FCV2 magic)");
    }
    let mut pos = 4;
    let len = read_len(bytes, &mut pos).context("stream ends before its setup")?;
    if len > MAX_SETUP_BODY || pos + len > bytes.len() {
        bail!("setup record of {len} bytes does not fit the stream");
    }
    let setup = bytes[pos..pos + len].to_vec();
    pos += len;
    let mut frames = Vec::new();
    let mut trailing = 0;
    while pos < bytes.len() {
        let at = pos;
        match read_len(bytes, &mut pos) {
            Some(n)
                if (1..=MAX_FRAME_PACKET + 1 - FRAME_OVERHEAD).contains(&n)
                    && pos + n <= bytes.len() =>
            {
                let seq = frames.len() as u8;
                let (bits, check) = bytes[pos..pos + n].split_at(n - 1);
                frames.push(if check[0] == check_byte(seq, bits) {
                    frame_from_bits(seq, bits)
                } else {
                    Vec::new()
                });
                pos += n;
            }
            _ => {
                trailing = bytes.len() - at;
                break;
            }
        }
    }
    Ok(Stream {
        setup,
        frames,
        trailing,
    })
}

pub fn read_file(path: &std::path::Path) -> Result<Stream> {
    let mut f = std::fs::File::open(path).with_context(|| format!("{}", path.display()))?;
    let len = f.metadata().map(|m| m.len()).unwrap_or(0);
    if len > (MAX_SETUP_BODY as u64) * 4 + (1 << 30) {
        bail!("{}: {len} bytes is not a facecall stream", path.display());
    }
    let mut bytes = Vec::with_capacity(len as usize);
    f.read_to_end(&mut bytes)
        .with_context(|| format!("{}", path.display()))?;
    parse(&bytes).with_context(|| format!("{}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_round_trip_and_a_cut_tail_is_flagged() {
        let setup = vec![7u8; 300];
        let frames: Vec<Vec<u8>> = [vec![1u8, 2, 3], vec![0], vec![9u8; 200]]
            .iter()
            .enumerate()
            .map(|(i, b)| frame_from_bits(i as u8, b))
            .collect();
        let mut out = Vec::new();
        write(&mut out, &setup, &frames).unwrap();
        // Magic, setup's length and bytes; then length, bits and check byte a frame.
        let records = [3, 1, 200].map(|b| frame_record_len(b + FRAME_OVERHEAD));
        assert_eq!(records, [5, 3, 203]);
        assert_eq!(
            out.len(),
            setup_record_len(&setup) + records.iter().sum::<usize>()
        );
        let s = parse(&out).unwrap();
        assert_eq!(
            (s.setup, s.frames, s.trailing),
            (setup.clone(), frames.clone(), 0)
        );
        let cut = parse(&out[..out.len() - 5]).unwrap();
        assert_eq!(cut.frames, frames[..2].to_vec());
        assert_eq!(
            cut.trailing, 198,
            "the cut record: its length and what is left of it"
        );
        assert!(parse(b"FCV2").is_err());
        assert!(parse(&out[..10]).is_err());
        let mut old = out.clone();
        old[..4].copy_from_slice(b"FCV1");
        let why = parse(&old).err().map(|e| format!("{e:#}"));
        assert!(why.is_some_and(|w| w.contains("older")));
    }

    #[test]
    fn a_damaged_or_misplaced_record_reads_as_an_empty_packet() {
        let frames: Vec<Vec<u8>> = (0..3u8).map(|i| frame_from_bits(i, &[i; 9])).collect();
        let mut out = Vec::new();
        write(&mut out, &[1, 2], &frames).unwrap();
        let second = setup_record_len(&[1, 2]) + frame_record_len(frames[0].len()) + 4;
        out[second] ^= 0x10;
        let s = parse(&out).unwrap();
        assert_eq!(
            s.frames,
            vec![frames[0].clone(), Vec::new(), frames[2].clone()]
        );
        // A frame that is not the next one cannot be written; nor a packet of another kind.
        let mut v = Vec::new();
        assert!(write(&mut v, &[1], &frames[1..]).is_err());
        assert!(write(&mut v, &[1], &[vec![7u8; 9]]).is_err());
    }
}
