//! Pairing by code. A listener makes a fresh self-signed certificate and a one-time secret;
//! its code carries the first 64 bits of the certificate's SHA-256 (the caller pins the
//! certificate to it: no certificate authority, and no verification switched off) and a 32-bit
//! secret. After the TLS handshake the caller proves it knows the secret with an HMAC over the
//! connection's TLS keying-material exporter, so the proof is worth nothing on any other
//! connection (a replayed handshake fails) and the secret never crosses the wire.
//!
//! Code: 96 bits and a 4-bit check, as 20 Crockford base-32 characters in groups of four
//! (`7KQ2-M9XD-4TFA-0C3J-R8WE`): read aloud or pasted, a typo is caught before dialling.
//! The listener gives up the code after `MAX_FAILURES` wrong proofs, so an online guesser
//! gets that many tries at 2^32, and a forged certificate needs a 64-bit prefix collision.

use std::fmt;
use std::time::Duration;

use ring::{digest, hmac};
use thiserror::Error;

const ALPHABET: &[u8; 32] = b"0123456789ABCDEFGHJKMNPQRSTVWXYZ";
pub const EXPORTER_LABEL: &[u8] = b"EXPORTER-facecall-pairing-v1";
pub const MAX_FAILURES: u32 = 32;

#[derive(Debug, Error, PartialEq, Eq)]
pub enum CodeError {
    #[error("the code has {want} letters and digits (in groups), this one has {got}")]
    Length { want: usize, got: usize },
    #[error("'{0}' cannot be part of a pairing code")]
    Character(char),
    #[error("the pairing code does not check out: a character is mistyped")]
    Check,
}

#[derive(Clone, Copy, PartialEq, Eq)]
pub struct PairingCode {
    pub fingerprint: [u8; 8],
    pub secret: [u8; 4],
}

impl fmt::Debug for PairingCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // The secret stays out of logs.
        write!(f, "PairingCode({:02x?}, ****)", self.fingerprint)
    }
}

/// The first 64 bits of SHA-256 over a certificate's DER.
pub fn fingerprint(cert_der: &[u8]) -> [u8; 8] {
    let d = digest::digest(&digest::SHA256, cert_der);
    let mut f = [0u8; 8];
    f.copy_from_slice(&d.as_ref()[..8]);
    f
}

fn check_nibble(bytes: &[u8]) -> u8 {
    digest::digest(&digest::SHA256, bytes).as_ref()[0] >> 4
}

impl PairingCode {
    pub fn new(cert_der: &[u8], secret: [u8; 4]) -> Self {
        Self {
            fingerprint: fingerprint(cert_der),
            secret,
        }
    }

    fn bytes(&self) -> [u8; 12] {
        let mut b = [0u8; 12];
        b[..8].copy_from_slice(&self.fingerprint);
        b[8..].copy_from_slice(&self.secret);
        b
    }

    pub fn parse(s: &str) -> Result<Self, CodeError> {
        let b = from_code(s, 12)?;
        let mut code = Self {
            fingerprint: [0; 8],
            secret: [0; 4],
        };
        code.fingerprint.copy_from_slice(&b[..8]);
        code.secret.copy_from_slice(&b[8..]);
        Ok(code)
    }

    /// The caller's proof on a connection whose exporter gave `exporter`.
    pub fn proof(&self, exporter: &[u8]) -> [u8; 32] {
        let key = hmac::Key::new(hmac::HMAC_SHA256, &self.secret);
        let tag = hmac::sign(&key, exporter);
        let mut p = [0u8; 32];
        p.copy_from_slice(tag.as_ref());
        p
    }

    /// Constant-time check of a caller's proof.
    pub fn verify(&self, exporter: &[u8], proof: &[u8]) -> bool {
        let key = hmac::Key::new(hmac::HMAC_SHA256, &self.secret);
        hmac::verify(&key, exporter, proof).is_ok()
    }
}

impl fmt::Display for PairingCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&to_code(&self.bytes(), 4))
    }
}

/// Base-32 characters that hold `n` bytes and the 4-bit check.
fn code_chars(n: usize) -> usize {
    (8 * n + 4).div_ceil(5)
}

/// `bytes` (15 at most) and a 4-bit check of them as Crockford base-32, in groups of `group`.
pub(crate) fn to_code(bytes: &[u8], group: usize) -> String {
    debug_assert!(bytes.len() <= 15);
    let chars = code_chars(bytes.len());
    let pad = 5 * chars - (8 * bytes.len() + 4);
    let n = bytes.iter().fold(0u128, |acc, &v| (acc << 8) | v as u128);
    let n = ((n << 4) | check_nibble(bytes) as u128) << pad;
    let mut out = String::with_capacity(chars + chars / group);
    for i in 0..chars {
        if i > 0 && i % group == 0 {
            out.push('-');
        }
        out.push(ALPHABET[((n >> (5 * (chars - 1 - i))) & 31) as usize] as char);
    }
    out
}

/// The `n` bytes a code from [`to_code`] holds; dashes and spaces are ignored, and the
/// letters a reader confuses with digits read as those digits.
pub(crate) fn from_code(s: &str, n: usize) -> Result<Vec<u8>, CodeError> {
    let chars = code_chars(n);
    let pad = 5 * chars - (8 * n + 4);
    let mut vals = Vec::with_capacity(chars);
    for c in s.trim().chars() {
        if c == '-' || c == ' ' {
            continue;
        }
        let u = match c.to_ascii_uppercase() {
            'O' => '0',
            'I' | 'L' => '1',
            u => u,
        };
        let v = ALPHABET
            .iter()
            .position(|&a| a as char == u)
            .ok_or(CodeError::Character(c))?;
        vals.push(v as u128);
    }
    if vals.len() != chars {
        return Err(CodeError::Length {
            want: chars,
            got: vals.len(),
        });
    }
    let n_all = vals.iter().fold(0u128, |acc, &v| (acc << 5) | v) >> pad;
    let b: Vec<u8> = (0..n)
        .map(|i| (n_all >> (4 + 8 * (n - 1 - i))) as u8)
        .collect();
    if (n_all & 15) as u8 != check_nibble(&b) {
        return Err(CodeError::Check);
    }
    Ok(b)
}

/// Round trips one side waits for the other's pairing message once QUIC is up. QUIC resends
/// what is lost after its probe timeout (a few round trips), doubling it each time, so a
/// message that is lost three times running (1 in 125 over a path losing 20 %) arrives after
/// some 30 round trips: the wait is counted in them, not in seconds.
pub const PROOF_RTTS: u32 = 64;
pub const PROOF_WAIT_MIN: Duration = Duration::from_secs(5);
pub const PROOF_WAIT_MAX: Duration = Duration::from_secs(60);

/// How long to wait for the pairing proof or its answer on a path of round trip `rtt`.
pub fn proof_wait(rtt: Duration) -> Duration {
    rtt.saturating_mul(PROOF_RTTS)
        .clamp(PROOF_WAIT_MIN, PROOF_WAIT_MAX)
}

/// The listener's door: one caller, who must prove the code; everyone else is turned away.
#[derive(Debug)]
pub struct Gate {
    code: PairingCode,
    paired: bool,
    pub failures: u32,
    pub refused_busy: u32,
}

#[derive(Debug, PartialEq, Eq)]
pub enum Verdict {
    Accept,
    WrongCode,
    /// Someone is already in the call.
    Busy,
    /// Too many wrong codes: the code is given up.
    Exhausted,
}

impl Gate {
    pub fn new(code: PairingCode) -> Self {
        Self {
            code,
            paired: false,
            failures: 0,
            refused_busy: 0,
        }
    }

    pub fn is_paired(&self) -> bool {
        self.paired
    }

    /// Whether to take a new connection's handshake at all.
    pub fn open(&self) -> bool {
        !self.paired && self.failures < MAX_FAILURES
    }

    pub fn knock(&mut self, exporter: &[u8], proof: &[u8]) -> Verdict {
        if self.paired {
            self.refused_busy += 1;
            return Verdict::Busy;
        }
        if self.failures >= MAX_FAILURES {
            return Verdict::Exhausted;
        }
        if self.code.verify(exporter, proof) {
            self.paired = true;
            Verdict::Accept
        } else {
            self.failures += 1;
            if self.failures >= MAX_FAILURES {
                Verdict::Exhausted
            } else {
                Verdict::WrongCode
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn code() -> PairingCode {
        PairingCode::new(b"certificate bytes", [0xde, 0xad, 0xbe, 0xef])
    }

    #[test]
    fn code_round_trips_and_catches_typos() {
        let c = code();
        let s = c.to_string();
        assert_eq!(s.len(), 24);
        assert_eq!(s.matches('-').count(), 4);
        assert_eq!(PairingCode::parse(&s).unwrap(), c);
        assert_eq!(
            PairingCode::parse(&s.to_lowercase().replace('-', "")).unwrap(),
            c
        );
        // Every single-character substitution is caught or decodes to another code.
        let mut caught = 0;
        let chars: Vec<char> = s.chars().collect();
        for i in (0..chars.len()).filter(|&i| chars[i] != '-') {
            let mut t = chars.clone();
            t[i] = if t[i] == 'Z' { 'Y' } else { 'Z' };
            let t: String = t.into_iter().collect();
            match PairingCode::parse(&t) {
                Err(CodeError::Check) => caught += 1,
                Ok(other) => assert_ne!(other, c),
                Err(e) => panic!("{e}"),
            }
        }
        assert!(caught >= 15, "{caught} of 20 typos caught");
        assert_eq!(
            PairingCode::parse("7KQ2-M9XD"),
            Err(CodeError::Length { want: 20, got: 8 })
        );
        assert_eq!(
            PairingCode::parse("7KQ2-M9XD-4TFA-0C3J-R8WU"),
            Err(CodeError::Character('U'))
        );
    }

    #[test]
    fn proof_binds_the_secret_and_the_connection() {
        let c = code();
        let exporter = [7u8; 32];
        let p = c.proof(&exporter);
        assert!(c.verify(&exporter, &p));
        assert!(!c.verify(&[8u8; 32], &p), "a proof from another connection");
        let mut other = c;
        other.secret[0] ^= 1;
        assert!(
            !c.verify(&exporter, &other.proof(&exporter)),
            "a wrong secret"
        );
        assert!(!c.verify(&exporter, &p[..31]));
    }

    #[test]
    fn the_proof_wait_is_counted_in_round_trips_within_bounds() {
        let ms = Duration::from_millis;
        assert_eq!(proof_wait(ms(1)), PROOF_WAIT_MIN, "loopback: the floor");
        assert_eq!(proof_wait(ms(300)), ms(300) * PROOF_RTTS);
        assert_eq!(proof_wait(Duration::from_secs(5)), PROOF_WAIT_MAX);
        assert_eq!(proof_wait(Duration::MAX), PROOF_WAIT_MAX);
    }

    #[test]
    fn gate_takes_one_caller_and_gives_up_after_many_wrong_codes() {
        let c = code();
        let ex = [1u8; 32];
        let mut g = Gate::new(c);
        assert_eq!(g.knock(&ex, &[0; 32]), Verdict::WrongCode);
        assert_eq!(g.knock(&ex, &c.proof(&ex)), Verdict::Accept);
        assert_eq!(g.knock(&ex, &c.proof(&ex)), Verdict::Busy);
        assert!(!g.open());

        let mut g = Gate::new(c);
        for _ in 0..MAX_FAILURES - 1 {
            assert_eq!(g.knock(&ex, &[0; 32]), Verdict::WrongCode);
        }
        assert_eq!(g.knock(&ex, &[0; 32]), Verdict::Exhausted);
        assert_eq!(g.knock(&ex, &c.proof(&ex)), Verdict::Exhausted);
    }
}
