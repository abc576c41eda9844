//! The room code: 120 random bits and a 4-bit check, as 25 Crockford base-32 characters in
//! groups of five (`7KQ2M-9XD4T-FA0C3-JR8WE-5N6PB`). It is the room's only secret: the
//! relay never sees it, only the room's name derived from it (so the relay can put
//! the participants together) — and every key that seals the media is derived from it too,
//! so a relay operator, or anyone who guesses the name without the code, reads nothing.

use std::fmt;

use anyhow::Result;
use ring::hkdf;

use crate::net::pairing::{from_code, to_code, CodeError};

const SECRET_BYTES: usize = 15;

#[derive(Clone, PartialEq, Eq)]
pub struct RoomCode {
    secret: [u8; SECRET_BYTES],
}

impl fmt::Debug for RoomCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // The secret stays out of logs: the room's public name is enough to tell rooms apart.
        write!(f, "RoomCode({})", self.room())
    }
}

impl fmt::Display for RoomCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&to_code(&self.secret, 5))
    }
}

struct Len(usize);

impl hkdf::KeyType for Len {
    fn len(&self) -> usize {
        self.0
    }
}

impl RoomCode {
    pub fn generate() -> Result<Self> {
        let mut secret = [0u8; SECRET_BYTES];
        ring::rand::SecureRandom::fill(&ring::rand::SystemRandom::new(), &mut secret)
            .map_err(|_| anyhow::anyhow!("no randomness for the room code"))?;
        Ok(Self { secret })
    }

    pub fn parse(s: &str) -> Result<Self, CodeError> {
        let b = from_code(s, SECRET_BYTES)?;
        let mut secret = [0u8; SECRET_BYTES];
        secret.copy_from_slice(&b);
        Ok(Self { secret })
    }

    fn derive(&self, info: &[u8], out: &mut [u8]) {
        let prk = hkdf::Salt::new(hkdf::HKDF_SHA256, b"facecall room v1").extract(&self.secret);
        // Lengths are ours and small: HKDF-SHA256 expands up to 8160 bytes.
        if let Ok(okm) = prk.expand(&[info], Len(out.len())) {
            let _ = okm.fill(out);
        }
    }

    /// The room's name on the relay: 80 bits of HKDF of the secret, in hex. Knowing it
    /// reveals nothing of the secret.
    pub fn room(&self) -> String {
        let mut id = [0u8; 10];
        self.derive(b"room name", &mut id);
        id.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// The key material every participant's media keys come from (one key per sender and
    /// track, derived by SFrame from this and the key id).
    pub fn media_secret(&self) -> [u8; 32] {
        let mut k = [0u8; 32];
        self.derive(b"media keys", &mut k);
        k
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_code_reads_back_and_typos_are_caught() {
        let c = RoomCode::generate().unwrap();
        let s = c.to_string();
        assert_eq!(s.len(), 25 + 4, "{s}");
        assert_eq!(RoomCode::parse(&s).unwrap(), c);
        assert_eq!(RoomCode::parse(&s.to_lowercase()).unwrap(), c);
        let mut caught = 0;
        for i in [0usize, 3, 7, 12, 20, 27] {
            let mut t: Vec<char> = s.chars().collect();
            if t[i] == '-' {
                continue;
            }
            t[i] = if t[i] == 'Z' { 'Y' } else { 'Z' };
            let t: String = t.into_iter().collect();
            match RoomCode::parse(&t) {
                Err(CodeError::Check) => caught += 1,
                Ok(other) => assert_ne!(other, c),
                Err(e) => panic!("{e}"),
            }
        }
        assert!(caught >= 3, "{caught} typos caught");
        assert!(RoomCode::parse("7KQ2M-9XD4T").is_err());
    }

    #[test]
    fn the_room_name_and_keys_differ_per_code_and_hide_it() {
        let a = RoomCode::generate().unwrap();
        let b = RoomCode::generate().unwrap();
        assert_eq!(a.room(), RoomCode::parse(&a.to_string()).unwrap().room());
        assert_ne!(a.room(), b.room());
        assert_ne!(a.media_secret(), b.media_secret());
        assert_eq!(a.room().len(), 20);
        assert!(!a.room().contains(&a.to_string()));
        assert!(!format!("{a:?}").contains(&a.to_string()));
    }
}
