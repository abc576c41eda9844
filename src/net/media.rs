//! Frame packets as QUIC datagrams. Each datagram carries a 5-byte header: a tag (media, and
//! whether the frame is split), the frame's send sequence number and the capture index, both
//! as 16-bit counters the receiver extends against what it has seen. The capture index puts
//! the frame on the sender's clock (index / fps) and tells frames the sender skipped (a late
//! pipeline) from frames the network lost (a gap in the sequence numbers).
//!
//! Header bytes count at these rates: at 25 frames a second, every byte is 0.2 kbit/s, so the
//! header is kept to what the receiver needs and a split frame pays one more byte. For the same
//! reason consecutive small frames may share a datagram (a bundle: QUIC's ~25 bytes of packet
//! header, tag and acknowledgement are paid once for both, at the price of the first frame
//! waiting for the second).

use std::collections::BTreeMap;

use thiserror::Error;

/// A whole frame packet in one datagram.
pub const TAG_WHOLE: u8 = 0xF1;
/// One fragment of a frame packet; the byte after the header says which (index << 4 | count).
pub const TAG_PART: u8 = 0xF2;
/// Consecutive frames in one datagram: after the header a count, then per frame its capture
/// index step from the previous one (not for the first), its length (LEB128) and its bytes.
pub const TAG_BUNDLE: u8 = 0xF3;
/// The header's bytes (the frame coder charges each frame for them).
pub const HEADER: usize = crate::codec::encoder::CALL_HEADER;
/// Frames a bundle holds at most.
pub const MAX_BUNDLE: usize = 8;
/// A frame packet is split into 15 datagrams at most (4 bits of count).
pub const MAX_PARTS: usize = 15;

#[derive(Debug, Error, PartialEq, Eq)]
pub enum MediaError {
    #[error("datagram too short ({0} bytes)")]
    Short(usize),
    #[error("not a media datagram (tag {0:#04x})")]
    Tag(u8),
    #[error("bad fragment {index}/{count}")]
    Fragment { index: u8, count: u8 },
    #[error("a {len}-byte frame packet needs more than {MAX_PARTS} datagrams of {max} bytes")]
    TooLarge { len: usize, max: usize },
    #[error("datagrams of {0} bytes cannot carry a frame")]
    TinyDatagram(usize),
    #[error("malformed bundle")]
    Bundle,
}

/// One received media datagram, its counters as sent (16 bits).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Datagram<'a> {
    pub seq: u16,
    pub index: u16,
    pub body: Body<'a>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Body<'a> {
    Whole(&'a [u8]),
    Part {
        part: u8,
        count: u8,
        bytes: &'a [u8],
    },
    /// Frames `seq`, `seq + 1`, ...: (capture index offset from `index`, bytes).
    Bundle(Vec<(u64, &'a [u8])>),
}

/// Frames (capture index, bytes) with consecutive sequence numbers from `seq` in one
/// datagram of at most `max` bytes; None when they do not fit or cannot be bundled.
pub fn bundle(seq: u64, frames: &[(u64, &[u8])], max: usize) -> Option<Vec<u8>> {
    if frames.len() < 2 || frames.len() > MAX_BUNDLE {
        return None;
    }
    let mut v = Vec::with_capacity(max);
    v.push(TAG_BUNDLE);
    v.extend_from_slice(&(seq as u16).to_le_bytes());
    v.extend_from_slice(&(frames[0].0 as u16).to_le_bytes());
    v.push(frames.len() as u8);
    let mut prev = frames[0].0;
    for (i, &(index, bytes)) in frames.iter().enumerate() {
        if i > 0 {
            let step = index
                .checked_sub(prev)
                .filter(|&d| (1..=255).contains(&d))?;
            v.push(step as u8);
            prev = index;
        }
        let mut n = bytes.len();
        loop {
            let b = (n & 0x7f) as u8;
            n >>= 7;
            v.push(if n > 0 { b | 0x80 } else { b });
            if n == 0 {
                break;
            }
        }
        v.extend_from_slice(bytes);
    }
    (v.len() <= max).then_some(v)
}

/// Splits frame packet `packet` (send sequence `seq`, capture index `index`) into datagrams of
/// at most `max` bytes.
pub fn packetize(
    seq: u64,
    index: u64,
    packet: &[u8],
    max: usize,
) -> Result<Vec<Vec<u8>>, MediaError> {
    if max <= HEADER + 1 {
        return Err(MediaError::TinyDatagram(max));
    }
    let head = |tag: u8| {
        let mut v = Vec::with_capacity(max.min(HEADER + 1 + packet.len()));
        v.push(tag);
        v.extend_from_slice(&(seq as u16).to_le_bytes());
        v.extend_from_slice(&(index as u16).to_le_bytes());
        v
    };
    if packet.len() + HEADER <= max {
        let mut v = head(TAG_WHOLE);
        v.extend_from_slice(packet);
        return Ok(vec![v]);
    }
    let room = max - HEADER - 1;
    let count = packet.len().div_ceil(room);
    if count > MAX_PARTS {
        return Err(MediaError::TooLarge {
            len: packet.len(),
            max,
        });
    }
    Ok(packet
        .chunks(room)
        .enumerate()
        .map(|(i, c)| {
            let mut v = head(TAG_PART);
            v.push(((i as u8) << 4) | count as u8);
            v.extend_from_slice(c);
            v
        })
        .collect())
}

pub fn parse(d: &[u8]) -> Result<Datagram<'_>, MediaError> {
    if d.len() < HEADER {
        return Err(MediaError::Short(d.len()));
    }
    let seq = u16::from_le_bytes([d[1], d[2]]);
    let index = u16::from_le_bytes([d[3], d[4]]);
    let body = match d[0] {
        TAG_WHOLE => Body::Whole(&d[HEADER..]),
        TAG_PART => {
            let Some(&b) = d.get(HEADER) else {
                return Err(MediaError::Short(d.len()));
            };
            let (part, count) = (b >> 4, b & 15);
            if count < 2 || part >= count {
                return Err(MediaError::Fragment { index: part, count });
            }
            Body::Part {
                part,
                count,
                bytes: &d[HEADER + 1..],
            }
        }
        TAG_BUNDLE => Body::Bundle(parse_bundle(&d[HEADER..]).ok_or(MediaError::Bundle)?),
        t => return Err(MediaError::Tag(t)),
    };
    Ok(Datagram { seq, index, body })
}

fn parse_bundle(b: &[u8]) -> Option<Vec<(u64, &[u8])>> {
    let (&n, mut rest) = b.split_first()?;
    if !(2..=MAX_BUNDLE as u8).contains(&n) {
        return None;
    }
    let mut out = Vec::with_capacity(n as usize);
    let mut offset = 0u64;
    for i in 0..n {
        if i > 0 {
            let (&step, r) = rest.split_first()?;
            if step == 0 {
                return None;
            }
            offset += step as u64;
            rest = r;
        }
        let mut len = 0usize;
        let mut shift = 0;
        loop {
            let (&byte, r) = rest.split_first()?;
            rest = r;
            len |= ((byte & 0x7f) as usize) << shift;
            if byte & 0x80 == 0 {
                break;
            }
            shift += 7;
            if shift > 14 {
                return None;
            }
        }
        if len > rest.len() {
            return None;
        }
        let (bytes, r) = rest.split_at(len);
        out.push((offset, bytes));
        rest = r;
    }
    rest.is_empty().then_some(out)
}

/// The 64-bit counter nearest to `last` whose low 16 bits are `low` (RTP-style extension).
pub fn extend(last: u64, low: u16) -> u64 {
    let base = last & !0xffff;
    let cands = [
        base.wrapping_sub(0x1_0000),
        base,
        base.wrapping_add(0x1_0000),
    ];
    cands
        .into_iter()
        .map(|c| c | low as u64)
        .filter(|&c| c < (1u64 << 63))
        .min_by_key(|&c| c.abs_diff(last))
        .unwrap_or(low as u64)
}

/// Frames put back together from their datagrams, bounded: at most `MAX_PENDING` frames wait
/// for their missing parts, the oldest given up first (a flood of fragments cannot grow it).
/// A split frame waiting for parts: its capture index and the parts received.
type Pending = (u64, Vec<Option<Vec<u8>>>);

#[derive(Default)]
pub struct Reassembler {
    pending: BTreeMap<u64, Pending>,
    pub given_up: u64,
}

const MAX_PENDING: usize = 16;

impl Reassembler {
    /// Adds one fragment (already extended counters); returns the frame once complete.
    pub fn add(
        &mut self,
        seq: u64,
        index: u64,
        part: u8,
        count: u8,
        payload: &[u8],
    ) -> Option<Vec<u8>> {
        let entry = self
            .pending
            .entry(seq)
            .or_insert_with(|| (index, vec![None; count as usize]));
        if entry.1.len() != count as usize || entry.0 != index {
            // Parts that disagree on the frame: keep what came first.
            return None;
        }
        entry.1[part as usize] = Some(payload.to_vec());
        if entry.1.iter().all(Option::is_some) {
            let (_, parts) = self.pending.remove(&seq)?;
            return Some(parts.into_iter().flatten().flatten().collect());
        }
        while self.pending.len() > MAX_PENDING {
            self.pending.pop_first();
            self.given_up += 1;
        }
        None
    }

    /// Forgets frames older than `seq` (they were played out or concealed).
    pub fn forget_before(&mut self, seq: u64) {
        while self
            .pending
            .first_key_value()
            .is_some_and(|(&s, _)| s < seq)
        {
            self.pending.pop_first();
            self.given_up += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn whole_and_split_round_trip() {
        let small = vec![7u8; 40];
        let d = packetize(70_000, 123_456, &small, 1200).unwrap();
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].len(), 45);
        let p = parse(&d[0]).unwrap();
        assert_eq!(extend(69_990, p.seq), 70_000);
        assert_eq!(extend(123_400, p.index), 123_456);
        assert_eq!(p.body, Body::Whole(&small[..]));

        let big: Vec<u8> = (0..3000u32).map(|i| (i * 7) as u8).collect();
        let d = packetize(5, 9, &big, 1200).unwrap();
        assert_eq!(d.len(), 3);
        assert!(d.iter().all(|x| x.len() <= 1200));
        let mut r = Reassembler::default();
        // Out of order, with a duplicate.
        let order = [2usize, 0, 0, 1];
        let mut out = None;
        for &i in &order {
            let p = parse(&d[i]).unwrap();
            let Body::Part { part, count, bytes } = p.body else {
                panic!("{:?}", p.body)
            };
            if let Some(f) = r.add(p.seq as u64, p.index as u64, part, count, bytes) {
                out = Some(f);
            }
        }
        assert_eq!(out.unwrap(), big);
    }

    #[test]
    fn bundles_round_trip_and_refuse_what_does_not_fit() {
        let (a, b, c) = (vec![1u8; 30], vec![2u8; 200], vec![]);
        let frames = [(10u64, &a[..]), (11, &b[..]), (13, &c[..])];
        let d = bundle(7, &frames, 1200).unwrap();
        // 5 header + count + (len) + 2 × (step + len) + 1 extra length byte for 200.
        assert_eq!(d.len(), 5 + 1 + 1 + 30 + 1 + 2 + 200 + 1 + 1);
        let p = parse(&d).unwrap();
        assert_eq!((p.seq, p.index), (7, 10));
        assert_eq!(
            p.body,
            Body::Bundle(vec![(0, &a[..]), (1, &b[..]), (3, &c[..])])
        );
        assert!(
            bundle(7, &frames, 100).is_none(),
            "too big for the datagram"
        );
        assert!(
            bundle(7, &frames[..1], 1200).is_none(),
            "one frame is not a bundle"
        );
        assert!(
            bundle(7, &[(5, &a[..]), (5, &a[..])], 1200).is_none(),
            "no index step"
        );
        for cut in 6..d.len() {
            assert!(parse(&d[..cut]).is_err(), "cut at {cut}");
        }
    }

    #[test]
    fn hostile_datagrams_are_refused_and_bounded() {
        assert_eq!(parse(&[TAG_WHOLE, 1]), Err(MediaError::Short(2)));
        assert_eq!(parse(&[0, 0, 0, 0, 0]), Err(MediaError::Tag(0)));
        assert!(parse(&[TAG_PART, 0, 0, 0, 0, 0x33]).is_err());
        assert!(packetize(0, 0, &[0; 100_000], 1200).is_err());
        let mut r = Reassembler::default();
        for s in 0..1000u64 {
            assert!(r.add(s, s, 0, 2, &[1, 2, 3]).is_none());
        }
        assert!(r.pending.len() <= MAX_PENDING);
        assert_eq!(r.given_up, 1000 - MAX_PENDING as u64);
    }

    #[test]
    fn counters_extend_across_the_wrap() {
        assert_eq!(extend(65_530, 3), 65_539);
        assert_eq!(extend(65_539, 65_534), 65_534);
        assert_eq!(extend(0, 65_535), 65_535);
        assert_eq!(extend(10, 5), 5);
    }
}
