//! Rekeying when someone leaves. Everyone starts on epoch 0, whose keys come from the room
//! code; a participant who left still knows the code. So when someone leaves, each remaining
//! sender draws a fresh random key for its next epoch and gives it to each remaining
//! participant wrapped for that one alone: AES-256-GCM under a key from X25519 between the
//! two (each participant's key pair is made for the call, its public half in its control
//! messages). Whoever left gets no wrap and cannot open what follows.

use anyhow::{anyhow, Result};
use ring::{aead, hkdf};
use x25519_dalek::{PublicKey, StaticSecret};

pub struct KeyAgent {
    me: u32,
    secret: StaticSecret,
    pub public: [u8; 32],
}

pub fn random32() -> Result<[u8; 32]> {
    let mut b = [0u8; 32];
    ring::rand::SecureRandom::fill(&ring::rand::SystemRandom::new(), &mut b)
        .map_err(|_| anyhow!("no randomness for a key"))?;
    Ok(b)
}

struct Len32;

impl hkdf::KeyType for Len32 {
    fn len(&self) -> usize {
        32
    }
}

impl KeyAgent {
    pub fn new(me: u32) -> Result<Self> {
        let secret = StaticSecret::from(random32()?);
        let public = PublicKey::from(&secret).to_bytes();
        Ok(Self { me, secret, public })
    }

    /// The wrapping key between `from` and `to` for `epoch` (both ends compute it).
    fn kek(&self, other: &[u8; 32], from: u32, to: u32, epoch: u16) -> Result<aead::LessSafeKey> {
        let shared = self.secret.diffie_hellman(&PublicKey::from(*other));
        if !shared.was_contributory() {
            return Err(anyhow!("a degenerate public key"));
        }
        let mut info = Vec::with_capacity(10);
        info.extend_from_slice(&from.to_le_bytes());
        info.extend_from_slice(&to.to_le_bytes());
        info.extend_from_slice(&epoch.to_le_bytes());
        let prk =
            hkdf::Salt::new(hkdf::HKDF_SHA256, b"facecall wrap v1").extract(shared.as_bytes());
        let mut k = [0u8; 32];
        prk.expand(&[&info], Len32)
            .and_then(|okm| okm.fill(&mut k))
            .map_err(|_| anyhow!("key derivation"))?;
        let key = aead::UnboundKey::new(&aead::AES_256_GCM, &k).map_err(|_| anyhow!("wrap key"))?;
        Ok(aead::LessSafeKey::new(key))
    }

    /// `key` (our media key for `epoch`) for participant `to` alone.
    pub fn wrap(
        &self,
        to: u32,
        their_public: &[u8; 32],
        epoch: u16,
        key: &[u8; 32],
    ) -> Result<Vec<u8>> {
        let kek = self.kek(their_public, self.me, to, epoch)?;
        let mut out = key.to_vec();
        // Each wrapping key seals one message (its epoch is in it): a zero nonce is unique.
        kek.seal_in_place_append_tag(
            aead::Nonce::assume_unique_for_key([0; 12]),
            aead::Aad::empty(),
            &mut out,
        )
        .map_err(|_| anyhow!("wrapping"))?;
        Ok(out)
    }

    /// The media key `from` wrapped for us for `epoch`.
    pub fn unwrap(
        &self,
        from: u32,
        their_public: &[u8; 32],
        epoch: u16,
        wrapped: &[u8],
    ) -> Result<[u8; 32]> {
        let kek = self.kek(their_public, from, self.me, epoch)?;
        let mut buf = wrapped.to_vec();
        let plain = kek
            .open_in_place(
                aead::Nonce::assume_unique_for_key([0; 12]),
                aead::Aad::empty(),
                &mut buf,
            )
            .map_err(|_| anyhow!("a wrapped key that does not open"))?;
        plain
            .try_into()
            .map_err(|_| anyhow!("a wrapped key of the wrong size"))
    }
}

/// Hex for the control messages' JSON.
pub fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

pub fn unhex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) || s.len() > 512 {
        return None;
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wrapped_key_opens_for_its_one_recipient() {
        let (a, b, c) = (
            KeyAgent::new(1).unwrap(),
            KeyAgent::new(2).unwrap(),
            KeyAgent::new(3).unwrap(),
        );
        let k = random32().unwrap();
        let w = a.wrap(2, &b.public, 5, &k).unwrap();
        assert_eq!(b.unwrap(1, &a.public, 5, &w).unwrap(), k);
        // Not for anyone else, not for another epoch, not with a flipped bit.
        assert!(c.unwrap(1, &a.public, 5, &w).is_err());
        assert!(b.unwrap(1, &a.public, 6, &w).is_err());
        let mut bad = w.clone();
        bad[3] ^= 1;
        assert!(b.unwrap(1, &a.public, 5, &bad).is_err());
        assert!(b.unwrap(1, &[0u8; 32], 5, &w).is_err());
        assert_eq!(unhex(&hex(&w)).unwrap(), w);
        assert!(unhex("zz").is_none());
    }
}
