//! Voice frames as QUIC datagrams: a tag, the newest frame's 16-bit voice sequence number
//! (20-ms frames on the sender's voice clock, extended by the receiver like the video's), a
//! count, and the frames newest first, each behind a one-byte length: the newest frame and
//! the earlier ones carried again for loss (`audio::voice::redundancy_for`). A frame of
//! length 0 is one the sender's DTX left out (silence). Four bytes of header: at 50 frames a
//! second every byte is 0.4 kbit/s.

use thiserror::Error;

use crate::audio::voice::{MAX_PACKET, MAX_REDUNDANCY};

pub const TAG_VOICE: u8 = 0xF4;
pub const HEADER: usize = 4;
/// Frames a datagram carries at most: the newest and its redundant predecessors.
pub const MAX_FRAMES: usize = 1 + MAX_REDUNDANCY;

#[derive(Debug, Error, PartialEq, Eq)]
pub enum VoiceWireError {
    #[error("voice datagram too short ({0} bytes)")]
    Short(usize),
    #[error("not a voice datagram (tag {0:#04x})")]
    Tag(u8),
    #[error("a voice datagram of {0} frames (1 to {MAX_FRAMES})")]
    Count(u8),
    #[error("a voice datagram cut off in frame {0}")]
    Cut(usize),
    #[error("{0} bytes after the last voice frame")]
    Trailing(usize),
    #[error("a {0}-byte voice frame (at most {MAX_PACKET})")]
    TooLong(usize),
}

/// A received voice datagram: frame `seq` first, then `seq - 1`, ... (16-bit counters as sent;
/// empty: left out by DTX).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VoiceDatagram<'a> {
    pub seq: u16,
    pub frames: Vec<&'a [u8]>,
}

/// The datagram for voice frame `seq` (`frames[0]`) and its predecessors (`frames[1..]`).
pub fn write(seq: u64, frames: &[&[u8]]) -> Result<Vec<u8>, VoiceWireError> {
    if frames.is_empty() || frames.len() > MAX_FRAMES {
        return Err(VoiceWireError::Count(frames.len().min(255) as u8));
    }
    let mut v = Vec::with_capacity(HEADER + frames.iter().map(|f| 1 + f.len()).sum::<usize>());
    v.push(TAG_VOICE);
    v.extend_from_slice(&(seq as u16).to_le_bytes());
    v.push(frames.len() as u8);
    for f in frames {
        if f.len() > MAX_PACKET {
            return Err(VoiceWireError::TooLong(f.len()));
        }
        v.push(f.len() as u8);
        v.extend_from_slice(f);
    }
    Ok(v)
}

pub fn parse(d: &[u8]) -> Result<VoiceDatagram<'_>, VoiceWireError> {
    if d.len() < HEADER {
        return Err(VoiceWireError::Short(d.len()));
    }
    if d[0] != TAG_VOICE {
        return Err(VoiceWireError::Tag(d[0]));
    }
    let seq = u16::from_le_bytes([d[1], d[2]]);
    let n = d[3];
    if n == 0 || n as usize > MAX_FRAMES {
        return Err(VoiceWireError::Count(n));
    }
    let mut rest = &d[HEADER..];
    let mut frames = Vec::with_capacity(n as usize);
    for i in 0..n as usize {
        let Some((&len, r)) = rest.split_first() else {
            return Err(VoiceWireError::Cut(i));
        };
        if r.len() < len as usize {
            return Err(VoiceWireError::Cut(i));
        }
        let (f, r) = r.split_at(len as usize);
        frames.push(f);
        rest = r;
    }
    if !rest.is_empty() {
        return Err(VoiceWireError::Trailing(rest.len()));
    }
    Ok(VoiceDatagram { seq, frames })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_come_back_as_sent_with_dtx_gaps() {
        let (a, b) = (vec![1u8; 30], vec![2u8; 28]);
        let d = write(70_000, &[&a, &[], &b]).unwrap();
        assert_eq!(d.len(), HEADER + 3 + 30 + 28);
        let p = parse(&d).unwrap();
        assert_eq!(p.seq, (70_000u64 & 0xffff) as u16);
        assert_eq!(p.frames, vec![&a[..], &[][..], &b[..]]);
        assert_eq!(crate::net::media::extend(69_990, p.seq), 70_000);
    }

    #[test]
    fn hostile_datagrams_are_refused_not_read_past() {
        let good = write(5, &[&[7u8; 10]]).unwrap();
        assert_eq!(parse(&good[..3]), Err(VoiceWireError::Short(3)));
        assert_eq!(parse(&good[..8]), Err(VoiceWireError::Cut(0)));
        let mut long = good.clone();
        long.push(0);
        assert_eq!(parse(&long), Err(VoiceWireError::Trailing(1)));
        let mut tag = good.clone();
        tag[0] = 0xF1;
        assert_eq!(parse(&tag), Err(VoiceWireError::Tag(0xF1)));
        let mut count = good;
        count[3] = 200;
        assert_eq!(parse(&count), Err(VoiceWireError::Count(200)));
        assert!(write(1, &[]).is_err());
        assert!(write(1, &[&[0u8; 300]]).is_err());
        let one: &[u8] = &[0u8; 1];
        assert!(write(1, &[one; MAX_FRAMES + 1]).is_err());
    }
}
