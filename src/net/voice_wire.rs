//! Voice frames as QUIC datagrams: a tag, the newest frame's 16-bit voice sequence number
//! (20-ms frames on the sender's voice clock, extended by the receiver like the video's), a
//! byte with the count of frames (low four bits) and how many of them are new (high four),
//! and the frames newest first, each behind a one-byte length: the new frames (those captured
//! since the last datagram, two or three where they wait for a video frame to ride with),
//! then earlier ones carried again for loss (`audio::voice::redundancy_for`). A frame of
//! length 0 is one the sender's DTX left out (silence). Four bytes of header: at 50 frames a
//! second every byte is 0.4 kbit/s, which is why frames share datagrams.
//!
//! The voice part is self-delimiting, so a media datagram can follow it in the same QUIC
//! datagram (`parse_prefix`): the sound first, then the picture it goes with.

use thiserror::Error;

use crate::audio::voice::{MAX_PACKET, MAX_REDUNDANCY};

pub const TAG_VOICE: u8 = 0xF4;
pub const HEADER: usize = 4;
/// Frames a datagram carries at most: up to [`MAX_FRESH`] new ones and their copies in the
/// next [`MAX_REDUNDANCY`] datagrams.
pub const MAX_FRAMES: usize = 15;
pub const MAX_FRESH: usize = MAX_FRAMES / (1 + MAX_REDUNDANCY);

#[derive(Debug, Error, PartialEq, Eq)]
pub enum VoiceWireError {
    #[error("voice datagram too short ({0} bytes)")]
    Short(usize),
    #[error("not a voice datagram (tag {0:#04x})")]
    Tag(u8),
    #[error("a voice datagram of {0} frames (1 to {MAX_FRAMES})")]
    Count(u8),
    #[error("a voice datagram with {0} new frames of {1}")]
    Fresh(u8, u8),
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
    /// How many of `frames` (the first) are new; the rest were sent before.
    pub fresh: usize,
    pub frames: Vec<&'a [u8]>,
}

/// The datagram for voice frame `seq` (`frames[0]`) and its predecessors (`frames[1..]`),
/// the first `fresh` of them new.
pub fn write(seq: u64, fresh: usize, frames: &[&[u8]]) -> Result<Vec<u8>, VoiceWireError> {
    if frames.is_empty() || frames.len() > MAX_FRAMES {
        return Err(VoiceWireError::Count(frames.len().min(255) as u8));
    }
    if fresh == 0 || fresh > frames.len() {
        return Err(VoiceWireError::Fresh(
            fresh.min(255) as u8,
            frames.len() as u8,
        ));
    }
    let mut v = Vec::with_capacity(HEADER + frames.iter().map(|f| 1 + f.len()).sum::<usize>());
    v.push(TAG_VOICE);
    v.extend_from_slice(&(seq as u16).to_le_bytes());
    v.push(((fresh as u8) << 4) | frames.len() as u8);
    for f in frames {
        if f.len() > MAX_PACKET {
            return Err(VoiceWireError::TooLong(f.len()));
        }
        v.push(f.len() as u8);
        v.extend_from_slice(f);
    }
    Ok(v)
}

/// A datagram that is voice alone.
pub fn parse(d: &[u8]) -> Result<VoiceDatagram<'_>, VoiceWireError> {
    let (v, used) = parse_prefix(d)?;
    if used < d.len() {
        return Err(VoiceWireError::Trailing(d.len() - used));
    }
    Ok(v)
}

/// The voice part at the start of `d`, and the bytes it took (what follows is media).
pub fn parse_prefix(d: &[u8]) -> Result<(VoiceDatagram<'_>, usize), VoiceWireError> {
    if d.len() < HEADER {
        return Err(VoiceWireError::Short(d.len()));
    }
    if d[0] != TAG_VOICE {
        return Err(VoiceWireError::Tag(d[0]));
    }
    let seq = u16::from_le_bytes([d[1], d[2]]);
    let (fresh, n) = (d[3] >> 4, d[3] & 0x0f);
    if n == 0 || n as usize > MAX_FRAMES {
        return Err(VoiceWireError::Count(n));
    }
    if fresh == 0 || fresh > n {
        return Err(VoiceWireError::Fresh(fresh, n));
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
    Ok((
        VoiceDatagram {
            seq,
            fresh: fresh as usize,
            frames,
        },
        d.len() - rest.len(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_come_back_as_sent_with_dtx_gaps() {
        let (a, b) = (vec![1u8; 30], vec![2u8; 28]);
        let d = write(70_000, 2, &[&a, &[], &b]).unwrap();
        assert_eq!(d.len(), HEADER + 3 + 30 + 28);
        let p = parse(&d).unwrap();
        assert_eq!(p.seq, (70_000u64 & 0xffff) as u16);
        assert_eq!(p.fresh, 2);
        assert_eq!(p.frames, vec![&a[..], &[][..], &b[..]]);
        assert_eq!(crate::net::media::extend(69_990, p.seq), 70_000);
    }

    #[test]
    fn a_media_datagram_can_follow_the_voice() {
        let v = write(9, 1, &[&[3u8; 20]]).unwrap();
        let mut d = v.clone();
        d.extend_from_slice(&[0xF1, 0, 0, 0, 0, 42]);
        let (p, used) = parse_prefix(&d).unwrap();
        assert_eq!(used, v.len());
        assert_eq!(p.frames, vec![&[3u8; 20][..]]);
        assert!(crate::net::media::parse(&d[used..]).is_ok());
        assert_eq!(parse(&d), Err(VoiceWireError::Trailing(6)));
    }

    #[test]
    fn hostile_datagrams_are_refused_not_read_past() {
        let good = write(5, 1, &[&[7u8; 10]]).unwrap();
        assert_eq!(parse(&good[..3]), Err(VoiceWireError::Short(3)));
        assert_eq!(parse(&good[..8]), Err(VoiceWireError::Cut(0)));
        let mut long = good.clone();
        long.push(0);
        assert_eq!(parse(&long), Err(VoiceWireError::Trailing(1)));
        let mut tag = good.clone();
        tag[0] = 0xF1;
        assert_eq!(parse(&tag), Err(VoiceWireError::Tag(0xF1)));
        let mut count = good.clone();
        count[3] = 0x10;
        assert_eq!(parse(&count), Err(VoiceWireError::Count(0)));
        let mut fresh = good;
        fresh[3] = 0x31;
        assert_eq!(parse(&fresh), Err(VoiceWireError::Fresh(3, 1)));
        assert!(write(1, 1, &[]).is_err());
        assert!(write(1, 0, &[&[1u8]]).is_err());
        assert!(write(1, 1, &[&[0u8; 300]]).is_err());
        let one: &[u8] = &[0u8; 1];
        assert!(write(1, 1, &[one; MAX_FRAMES + 1]).is_err());
    }
}
