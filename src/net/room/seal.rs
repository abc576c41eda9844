//! End-to-end sealing of everything a participant publishes, in the SFrame manner (RFC 9605,
//! by the `sframe` crate): one key per sender, track and key epoch, derived from the room's
//! media secret and the key id; a counter per key as the nonce; a short tag (AES-CTR with a
//! 64-bit HMAC-SHA256 tag, SFrame's suite for small media frames) on the media, AES-GCM on
//! the setup. The key id names the sender and the track: a relay that moves an object to
//! another participant's broadcast or to another track makes it fail to open, and a replayed
//! object is refused by a per-key window of counters seen.

use std::collections::HashMap;

use anyhow::{anyhow, bail, Result};
use sframe::frame::validation::{ReplayAttackProtection, Tolerance};
use sframe::frame::{EncryptedFrame, MediaFrame, MonotonicCounter};
use sframe::key::{DecryptionKey, EncryptionKey};
use sframe::CipherSuite;

/// What a participant publishes, one MoQ track each.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Track {
    /// The coder's setup (the model, the bases): one group, the relay keeps the latest for
    /// a late joiner.
    Setup = 0,
    /// One group per coded frame, so a late or lost frame is dropped, never waited for.
    Video = 1,
    /// One group per voice datagram (Opus frames with their redundancy).
    Audio = 2,
    /// Who this is (name, frame pace) and the goodbye with the counts sent.
    Control = 3,
}

impl Track {
    pub const ALL: [Track; 4] = [Track::Setup, Track::Video, Track::Audio, Track::Control];

    pub fn name(self) -> &'static str {
        match self {
            Track::Setup => "setup",
            Track::Video => "video",
            Track::Audio => "audio",
            Track::Control => "control",
        }
    }

    fn suite(self) -> CipherSuite {
        match self {
            // Tens of kilobytes once: the full tag costs nothing.
            Track::Setup => CipherSuite::AesGcm128Sha256,
            // Tens of bytes a frame at a few kbit/s: 8 bytes of tag, not 16.
            _ => CipherSuite::AesCtr128HmacSha256_64,
        }
    }
}

/// The key id: the sender's participant id, the key epoch, the track.
pub fn key_id(sender: u32, epoch: u16, track: Track) -> u64 {
    ((sender as u64) << 20) | ((epoch as u64) << 4) | track as u64
}

fn parts(kid: u64) -> (u32, u16, u64) {
    ((kid >> 20) as u32, ((kid >> 4) & 0xFFFF) as u16, kid & 15)
}

/// Replayed or reordered counters within this many of the newest are still taken (frames
/// come on separate streams and may cross).
const REPLAY_WINDOW: usize = 512;

/// A sender's sealing keys for one epoch.
pub struct Sealer {
    keys: Vec<(EncryptionKey, MonotonicCounter)>,
}

impl Sealer {
    pub fn new(secret: &[u8], sender: u32, epoch: u16) -> Result<Self> {
        let keys = Track::ALL
            .iter()
            .map(|&t| {
                let k = EncryptionKey::derive_from(t.suite(), key_id(sender, epoch, t), secret)
                    .map_err(|e| anyhow!("deriving a media key: {e}"))?;
                Ok((k, MonotonicCounter::default()))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { keys })
    }

    pub fn seal(&mut self, track: Track, payload: &[u8]) -> Result<Vec<u8>> {
        let (key, counter) = &mut self.keys[track as usize];
        let frame = MediaFrame::try_new(counter, payload)
            .map_err(|e| anyhow!("sealing on {}: {e}", track.name()))?;
        let sealed = frame
            .encrypt(key)
            .map_err(|e| anyhow!("sealing on {}: {e}", track.name()))?;
        Ok(sealed.sframe_cipher_text().to_vec())
    }
}

/// Opens one sender's objects: epoch 0 with the keys from the room's secret, later epochs
/// with the keys the sender gave us (`add_epoch`).
pub struct Opener {
    sender: u32,
    secrets: HashMap<u16, Vec<u8>>,
    keys: HashMap<u64, DecryptionKey>,
    replay: HashMap<u64, ReplayAttackProtection>,
}

impl Opener {
    pub fn new(secret: &[u8], sender: u32) -> Self {
        Self {
            sender,
            secrets: HashMap::from([(0, secret.to_vec())]),
            keys: HashMap::new(),
            replay: HashMap::new(),
        }
    }

    /// The sender's key material for `epoch`; the epochs before the one before it are
    /// forgotten (what was sealed with them is long played).
    pub fn add_epoch(&mut self, epoch: u16, secret: &[u8]) {
        self.secrets.insert(epoch, secret.to_vec());
        self.secrets.retain(|&e, _| e == 0 || e + 1 >= epoch);
        self.keys.retain(|&k, _| {
            let e = parts(k).1;
            e == 0 || e + 1 >= epoch
        });
    }

    /// The plaintext of an object that came on `track` of this sender's broadcast; an error
    /// when it was not sealed by this sender for this track with a key we hold, or when it
    /// was seen before.
    pub fn open(&mut self, track: Track, object: &[u8]) -> Result<Vec<u8>> {
        let frame = EncryptedFrame::try_new(object).map_err(|e| anyhow!("not sealed: {e}"))?;
        let kid = frame.header().key_id();
        let (sender, epoch, t) = parts(kid);
        if sender != self.sender || t != track as u64 || kid >> 52 != 0 {
            bail!("sealed for another sender or track");
        }
        if !self.keys.contains_key(&kid) {
            let Some(secret) = self.secrets.get(&epoch) else {
                bail!("no key for epoch {epoch}");
            };
            let k = DecryptionKey::derive_from(track.suite(), kid, secret)
                .map_err(|e| anyhow!("deriving a media key: {e}"))?;
            self.keys.insert(kid, k);
        }
        let replay = self
            .replay
            .entry(kid)
            .or_insert_with(|| ReplayAttackProtection::new(kid, Tolerance::new(REPLAY_WINDOW)));
        let plain = frame
            .validated_decrypt(&self.keys, replay)
            .map_err(|e| anyhow!("does not open: {e}"))?;
        Ok(plain.payload().to_vec())
    }
}

/// The most SFrame adds to a payload: its header (a config byte, the key id's 7 bytes, a
/// counter of up to 8) and the tag.
pub fn overhead(track: Track) -> usize {
    let tag = match track.suite() {
        CipherSuite::AesGcm128Sha256 => 16,
        _ => 8,
    };
    1 + 7 + 8 + tag
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sealed_object_opens_only_for_its_sender_track_and_key_and_only_once() {
        let secret = [7u8; 32];
        let mut s = Sealer::new(&secret, 0xDEAD_BEEF, 0).unwrap();
        let mut o = Opener::new(&secret, 0xDEAD_BEEF);
        let a = s.seal(Track::Video, b"frame one").unwrap();
        let b = s.seal(Track::Video, b"frame two").unwrap();
        assert!(
            a.len() <= b"frame one".len() + overhead(Track::Video),
            "{}",
            a.len()
        );
        assert!(
            !a.windows(5).any(|w| w == b"frame"),
            "the payload is in the clear"
        );
        // Out of order is fine; the same object twice is not.
        assert_eq!(o.open(Track::Video, &b).unwrap(), b"frame two");
        assert_eq!(o.open(Track::Video, &a).unwrap(), b"frame one");
        assert!(o.open(Track::Video, &a).is_err(), "a replay opened");
        // Moved to another track or another sender's broadcast, or from another room.
        let c = s.seal(Track::Video, b"frame three").unwrap();
        assert!(o.open(Track::Audio, &c).is_err());
        assert!(Opener::new(&secret, 0xDEAD_BEEE)
            .open(Track::Video, &c)
            .is_err());
        assert!(Opener::new(&[8u8; 32], 0xDEAD_BEEF)
            .open(Track::Video, &c)
            .is_err());
        // Any flipped bit.
        for i in 0..c.len() {
            let mut d = c.clone();
            d[i] ^= 0x10;
            assert!(
                o.open(Track::Video, &d).is_err(),
                "byte {i} flipped still opens"
            );
        }
        assert_eq!(o.open(Track::Video, &c).unwrap(), b"frame three");
        let setup = s.seal(Track::Setup, &[1u8; 5000]).unwrap();
        assert_eq!(o.open(Track::Setup, &setup).unwrap(), vec![1u8; 5000]);
        // A new epoch opens only once its key is given.
        let mut s4 = Sealer::new(&[5u8; 32], 0xDEAD_BEEF, 4).unwrap();
        let e = s4.seal(Track::Video, b"after the rekey").unwrap();
        assert!(o.open(Track::Video, &e).is_err());
        o.add_epoch(4, &[5u8; 32]);
        assert_eq!(o.open(Track::Video, &e).unwrap(), b"after the rekey");
        // Junk never panics.
        for n in 0..40 {
            let _ = o.open(Track::Audio, &vec![n as u8; n]);
        }
    }
}
