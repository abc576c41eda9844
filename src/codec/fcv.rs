//! `.fcv` files: the magic `FCV1`, then the packets, each behind its length as a LEB128
//! varint (the setup first). Lengths are bounded before anything is read into memory.

use std::io::{Read, Write};

use anyhow::{bail, Context, Result};

use super::packet::{MAX_FRAME_PACKET, MAX_SETUP_BODY};

pub const MAGIC: &[u8; 4] = b"FCV1";

pub fn varint(mut v: usize, out: &mut Vec<u8>) {
    loop {
        let b = (v & 0x7f) as u8;
        v >>= 7;
        if v == 0 {
            out.push(b);
            return;
        }
        out.push(b | 0x80);
    }
}

/// The bytes a packet takes in the file (length prefix included).
pub fn record_len(packet: &[u8]) -> usize {
    let mut v = Vec::new();
    varint(packet.len(), &mut v);
    v.len() + packet.len()
}

pub fn write(out: &mut dyn Write, setup: &[u8], frames: &[Vec<u8>]) -> Result<()> {
    let mut buf = MAGIC.to_vec();
    for p in std::iter::once(setup).chain(frames.iter().map(|f| f.as_slice())) {
        varint(p.len(), &mut buf);
        buf.extend_from_slice(p);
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

fn read_varint(bytes: &[u8], pos: &mut usize) -> Option<usize> {
    let mut v = 0usize;
    for shift in (0..35).step_by(7) {
        let b = *bytes.get(*pos)?;
        *pos += 1;
        v |= ((b & 0x7f) as usize) << shift;
        if b & 0x80 == 0 {
            return Some(v);
        }
    }
    None
}

pub fn parse(bytes: &[u8]) -> Result<Stream> {
    if bytes.len() < 4 || &bytes[..4] != MAGIC {
        bail!("not a facecall stream (no FCV1 magic)");
    }
    let mut pos = 4;
    let len = read_varint(bytes, &mut pos).context("stream ends before its setup")?;
    if len > MAX_SETUP_BODY || pos + len > bytes.len() {
        bail!("setup record of {len} bytes does not fit the stream");
    }
    let setup = bytes[pos..pos + len].to_vec();
    pos += len;
    let mut frames = Vec::new();
    let mut trailing = 0;
    while pos < bytes.len() {
        let at = pos;
        match read_varint(bytes, &mut pos) {
            Some(n) if n <= MAX_FRAME_PACKET && pos + n <= bytes.len() => {
                frames.push(bytes[pos..pos + n].to_vec());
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
        let frames = vec![vec![1u8, 2, 3], vec![], vec![9u8; 200]];
        let mut out = Vec::new();
        write(&mut out, &setup, &frames).unwrap();
        let s = parse(&out).unwrap();
        assert_eq!((s.setup, s.frames, s.trailing), (setup, frames.clone(), 0));
        let cut = parse(&out[..out.len() - 5]).unwrap();
        assert_eq!(cut.frames, frames[..2].to_vec());
        assert_eq!(
            cut.trailing, 197,
            "the cut record: its length and what is left of it"
        );
        assert!(parse(b"FCV2").is_err());
        assert!(parse(&out[..10]).is_err());
    }
}
