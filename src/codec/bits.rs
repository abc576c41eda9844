//! Bit-level writing and reading for the frame packets (a few dozen bits a frame: byte-aligned
//! fields would cost a quarter of the budget), with Exp-Golomb codes for the motion values.
//! Reads past the end are errors, never panics.

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("packet ends inside a field (bit {0})")]
pub struct Truncated(pub usize);

#[derive(Default, Debug, Clone)]
pub struct BitWriter {
    bytes: Vec<u8>,
    bits: usize,
}

impl BitWriter {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn len_bits(&self) -> usize {
        self.bits
    }

    pub fn put(&mut self, value: u32, n: u32) {
        debug_assert!(n <= 32);
        for i in (0..n).rev() {
            let bit = (value >> i) & 1;
            if self.bits.is_multiple_of(8) {
                self.bytes.push(0);
            }
            if bit != 0 {
                let last = self.bytes.len() - 1;
                self.bytes[last] |= 0x80 >> (self.bits % 8);
            }
            self.bits += 1;
        }
    }

    pub fn put_bool(&mut self, b: bool) {
        self.put(b as u32, 1);
    }

    /// Unsigned Exp-Golomb of order k.
    pub fn put_ue(&mut self, value: u32, k: u32) {
        let v = value as u64 + (1u64 << k);
        let len = 64 - v.leading_zeros(); // bits of v
        let prefix = len - 1 - k;
        for _ in 0..prefix {
            self.put(0, 1);
        }
        for i in (0..len).rev() {
            self.put(((v >> i) & 1) as u32, 1);
        }
    }

    /// Signed Exp-Golomb of order k (0, 1, -1, 2, -2, ...).
    pub fn put_se(&mut self, value: i32, k: u32) {
        let m = if value > 0 {
            (value as u32) * 2 - 1
        } else {
            value.unsigned_abs() * 2
        };
        self.put_ue(m, k);
    }

    /// Bits an unsigned Exp-Golomb value of order k takes.
    pub fn ue_len(value: u64, k: u32) -> u32 {
        let v = value + (1u64 << k);
        let len = 64 - v.leading_zeros();
        2 * len - 1 - k
    }

    /// Bits a signed Exp-Golomb value of order k takes.
    pub fn se_len(value: i32, k: u32) -> u32 {
        let m = if value > 0 {
            (value as u64) * 2 - 1
        } else {
            value.unsigned_abs() as u64 * 2
        };
        Self::ue_len(m, k)
    }

    pub fn finish(self) -> Vec<u8> {
        self.bytes
    }
}

pub struct BitReader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> BitReader<'a> {
    pub fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, pos: 0 }
    }

    pub fn get(&mut self, n: u32) -> Result<u32, Truncated> {
        let mut v = 0u32;
        for _ in 0..n {
            let byte = *self.bytes.get(self.pos / 8).ok_or(Truncated(self.pos))?;
            v = (v << 1) | ((byte >> (7 - self.pos % 8)) & 1) as u32;
            self.pos += 1;
        }
        Ok(v)
    }

    pub fn get_bool(&mut self) -> Result<bool, Truncated> {
        Ok(self.get(1)? != 0)
    }

    pub fn get_ue(&mut self, k: u32) -> Result<u32, Truncated> {
        let mut zeros = 0u32;
        while self.get(1)? == 0 {
            zeros += 1;
            // A longer prefix cannot come from put_ue of a u32.
            if zeros + k > 32 {
                return Err(Truncated(self.pos));
            }
        }
        let rest = self.get(zeros + k)? as u64;
        let v = ((1u64 << (zeros + k)) | rest) - (1u64 << k);
        u32::try_from(v).map_err(|_| Truncated(self.pos))
    }

    pub fn get_se(&mut self, k: u32) -> Result<i32, Truncated> {
        let m = self.get_ue(k)? as i64;
        let v = if m % 2 == 1 { (m + 1) / 2 } else { -(m / 2) };
        i32::try_from(v).map_err(|_| Truncated(self.pos))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_round_trip_and_lengths_are_exact() {
        let mut w = BitWriter::new();
        let vals = [0i32, 1, -1, 2, -7, 100, -300, 65535, i32::MIN + 1, i32::MAX];
        let mut expect_bits = 0;
        for (i, &v) in vals.iter().enumerate() {
            let k = (i % 4) as u32;
            w.put_se(v, k);
            expect_bits += BitWriter::se_len(v, k) as usize;
            w.put(i as u32 & 0x1f, 5);
            expect_bits += 5;
        }
        w.put_ue(u32::MAX, 0);
        assert_eq!(w.len_bits(), expect_bits + 65);
        let bytes = w.finish();
        let mut r = BitReader::new(&bytes);
        for (i, &v) in vals.iter().enumerate() {
            assert_eq!(r.get_se((i % 4) as u32).unwrap(), v);
            assert_eq!(r.get(5).unwrap(), i as u32 & 0x1f);
        }
        assert_eq!(r.get_ue(0).unwrap(), u32::MAX);
    }

    #[test]
    fn reading_past_the_end_is_an_error() {
        let mut r = BitReader::new(&[0u8, 0, 0, 0, 0]);
        assert!(r.get_ue(0).is_err());
        let mut r = BitReader::new(&[0xff]);
        assert!(r.get(9).is_err());
    }
}
