//! Frame packets as QUIC datagrams. Each datagram carries a 5-byte header: a tag (media, and
//! whether the frame is split), the frame's send sequence number and the capture index, both
//! as 16-bit counters the receiver extends against what it has seen. The capture index puts
//! the frame on the sender's clock (index / fps) and tells frames the sender skipped (a late
//! pipeline) from frames the network lost (a gap in the sequence numbers).
//!
//! Header bytes count at these rates: at 25 frames a second, every byte is 0.2 kbit/s, so the
//! header is kept to what the receiver needs and a split frame pays one more byte.

use std::collections::BTreeMap;

use thiserror::Error;

/// A whole frame packet in one datagram.
pub const TAG_WHOLE: u8 = 0xF1;
/// One fragment of a frame packet; the byte after the header says which (index << 4 | count).
pub const TAG_PART: u8 = 0xF2;
pub const HEADER: usize = 5;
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
}

/// One received media datagram, its counters as sent (16 bits).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Datagram<'a> {
    pub seq: u16,
    pub index: u16,
    /// (part, parts) for a fragment.
    pub part: Option<(u8, u8)>,
    pub payload: &'a [u8],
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
    match d[0] {
        TAG_WHOLE => Ok(Datagram {
            seq,
            index,
            part: None,
            payload: &d[HEADER..],
        }),
        TAG_PART => {
            let Some(&b) = d.get(HEADER) else {
                return Err(MediaError::Short(d.len()));
            };
            let (index_p, count) = (b >> 4, b & 15);
            if count < 2 || index_p >= count {
                return Err(MediaError::Fragment {
                    index: index_p,
                    count,
                });
            }
            Ok(Datagram {
                seq,
                index,
                part: Some((index_p, count)),
                payload: &d[HEADER + 1..],
            })
        }
        t => Err(MediaError::Tag(t)),
    }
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
        assert_eq!(p.payload, &small[..]);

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
            let (part, count) = p.part.unwrap();
            if let Some(f) = r.add(p.seq as u64, p.index as u64, part, count, p.payload) {
                out = Some(f);
            }
        }
        assert_eq!(out.unwrap(), big);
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
