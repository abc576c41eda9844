//! Messages on the call's control stream (one reliable bidirectional QUIC stream): a tag byte,
//! a 16-bit length, the body. Small and binary, as they share the ~10 kbit/s with the media.

use anyhow::{bail, Result};

pub const VERSION: u8 = 1;
/// No control message is longer; a peer announcing more is cut off.
pub const MAX_BODY: usize = 256;

#[derive(Debug, Clone, PartialEq)]
pub enum Control {
    /// Caller → listener, first thing on the connection: the pairing proof.
    Hello { version: u8, proof: [u8; 32] },
    /// Listener → caller: the proof checked out.
    Welcome,
    /// "Your setup of this generation is decoded: start sending frames (or code them with
    /// it)." Generation 0 is also a setup with none (a file's, a room's).
    Ready { generation: u8 },
    /// "My decoder lost your setup: send it again."
    Refresh,
    /// The receiver's view of the other direction, every five seconds.
    Report {
        played: u64,
        lost: u64,
        late: u64,
        delay_ms: u16,
        /// The queue building up on the path, as the receiver's transit times show it.
        queue_ms: u16,
    },
    /// Hang-up: the sender's video and voice frame counts, so the tail that never came is
    /// concealed.
    Bye { sent: u64, voice_sent: u64 },
    /// The sender's frame period on the wall clock, µs (the clip's own, or slower when a
    /// replayed clip is paced down).
    Pace { period_us: u32 },
    /// Video frame `index` was captured `at_us` after voice frame 0 (on the sender's clock):
    /// what the receiver shows the picture against the sound by.
    Clock { index: u64, at_us: i64 },
    /// The receiver's view of the voice: frames heard of (the newest + 1) and those that did
    /// not arrive first-hand, cumulative; sets how much goes again.
    Heard { frames: u64, lost: u64 },
}

impl Control {
    pub fn encode(&self) -> Vec<u8> {
        let (tag, body): (u8, Vec<u8>) = match self {
            Control::Hello { version, proof } => {
                let mut b = vec![*version];
                b.extend_from_slice(proof);
                (1, b)
            }
            Control::Welcome => (2, vec![]),
            Control::Ready { generation: 0 } => (3, vec![]),
            Control::Ready { generation } => (3, vec![*generation]),
            Control::Refresh => (4, vec![]),
            Control::Report {
                played,
                lost,
                late,
                delay_ms,
                queue_ms,
            } => {
                let mut b = Vec::with_capacity(28);
                b.extend_from_slice(&played.to_le_bytes());
                b.extend_from_slice(&lost.to_le_bytes());
                b.extend_from_slice(&late.to_le_bytes());
                b.extend_from_slice(&delay_ms.to_le_bytes());
                b.extend_from_slice(&queue_ms.to_le_bytes());
                (5, b)
            }
            Control::Bye { sent, voice_sent } => {
                let mut b = sent.to_le_bytes().to_vec();
                b.extend_from_slice(&voice_sent.to_le_bytes());
                (6, b)
            }
            Control::Pace { period_us } => (7, period_us.to_le_bytes().to_vec()),
            Control::Clock { index, at_us } => {
                let mut b = index.to_le_bytes().to_vec();
                b.extend_from_slice(&at_us.to_le_bytes());
                (8, b)
            }
            Control::Heard { frames, lost } => {
                let mut b = frames.to_le_bytes().to_vec();
                b.extend_from_slice(&lost.to_le_bytes());
                (9, b)
            }
        };
        let mut out = vec![tag];
        out.extend_from_slice(&(body.len() as u16).to_le_bytes());
        out.extend_from_slice(&body);
        out
    }

    /// Length of the body announced by a 3-byte message head.
    pub fn body_len(head: [u8; 3]) -> Result<usize> {
        let n = u16::from_le_bytes([head[1], head[2]]) as usize;
        if n > MAX_BODY {
            bail!("control message of {n} bytes (at most {MAX_BODY})");
        }
        Ok(n)
    }

    pub fn decode(tag: u8, body: &[u8]) -> Result<Control> {
        let u64_at = |i: usize| -> Result<u64> {
            let b: [u8; 8] = body
                .get(i..i + 8)
                .and_then(|s| s.try_into().ok())
                .ok_or_else(|| anyhow::anyhow!("control message {tag}: {} bytes", body.len()))?;
            Ok(u64::from_le_bytes(b))
        };
        let exact = |n: usize| -> Result<()> {
            if body.len() != n {
                bail!("control message {tag}: {} bytes, expected {n}", body.len());
            }
            Ok(())
        };
        Ok(match tag {
            1 => {
                exact(33)?;
                let mut proof = [0u8; 32];
                proof.copy_from_slice(&body[1..]);
                Control::Hello {
                    version: body[0],
                    proof,
                }
            }
            2 => {
                exact(0)?;
                Control::Welcome
            }
            3 => match body {
                [] => Control::Ready { generation: 0 },
                [g] => Control::Ready { generation: *g },
                _ => bail!("control message 3: {} bytes", body.len()),
            },
            4 => {
                exact(0)?;
                Control::Refresh
            }
            5 => {
                exact(28)?;
                Control::Report {
                    played: u64_at(0)?,
                    lost: u64_at(8)?,
                    late: u64_at(16)?,
                    delay_ms: u16::from_le_bytes([body[24], body[25]]),
                    queue_ms: u16::from_le_bytes([body[26], body[27]]),
                }
            }
            6 => {
                exact(16)?;
                Control::Bye {
                    sent: u64_at(0)?,
                    voice_sent: u64_at(8)?,
                }
            }
            7 => {
                exact(4)?;
                Control::Pace {
                    period_us: u32::from_le_bytes([body[0], body[1], body[2], body[3]]),
                }
            }
            8 => {
                exact(16)?;
                Control::Clock {
                    index: u64_at(0)?,
                    at_us: u64_at(8)? as i64,
                }
            }
            9 => {
                exact(16)?;
                Control::Heard {
                    frames: u64_at(0)?,
                    lost: u64_at(8)?,
                }
            }
            t => bail!("unknown control message {t}"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_round_trip_and_junk_is_refused() {
        let all = [
            Control::Hello {
                version: VERSION,
                proof: [9; 32],
            },
            Control::Welcome,
            Control::Ready { generation: 0 },
            Control::Ready { generation: 1 },
            Control::Refresh,
            Control::Report {
                played: 1,
                lost: 2,
                late: 3,
                delay_ms: 40,
                queue_ms: 5,
            },
            Control::Bye {
                sent: 77,
                voice_sent: 1_000,
            },
            Control::Pace { period_us: 40_000 },
            Control::Clock {
                index: 3,
                at_us: -20_000,
            },
            Control::Heard {
                frames: 500,
                lost: 12,
            },
        ];
        for m in all {
            let b = m.encode();
            let n = Control::body_len([b[0], b[1], b[2]]).unwrap();
            assert_eq!(n, b.len() - 3);
            assert_eq!(Control::decode(b[0], &b[3..]).unwrap(), m);
        }
        assert!(Control::body_len([1, 0xff, 0xff]).is_err());
        assert!(Control::decode(1, &[1, 2]).is_err());
        assert!(Control::decode(99, &[]).is_err());
        assert!(Control::decode(6, &[0; 8]).is_err());
    }
}
