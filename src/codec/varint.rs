//! Unsigned LEB128: 7 bits a byte, low first, the top bit set on every byte but the last. The
//! `.fcv` file's lengths and a room's frame indices use it.

/// Appends `v`.
pub fn put(v: u64, out: &mut Vec<u8>) {
    let mut v = v;
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// The bytes `put` writes for `v`, without writing them: the encoder asks this of every
/// frame it weighs.
pub fn len(v: u64) -> usize {
    ((u64::BITS - v.leading_zeros()) as usize)
        .div_ceil(7)
        .max(1)
}

/// The value at `bytes[*pos..]` and `*pos` moved past it; None when the bytes end first or
/// it runs past 64 bits (ten bytes).
pub fn get(bytes: &[u8], pos: &mut usize) -> Option<u64> {
    let mut v = 0u64;
    for i in 0..10 {
        let b = *bytes.get(*pos + i)?;
        // The tenth byte holds bit 63 alone.
        if i == 9 && b > 1 {
            return None;
        }
        v |= ((b & 0x7f) as u64) << (7 * i);
        if b & 0x80 == 0 {
            *pos += i + 1;
            return Some(v);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_is_put_is_got_back_in_the_bytes_len_counts() {
        for v in [
            0,
            1,
            127,
            128,
            300,
            16_383,
            16_384,
            1 << 21,
            1 << 35,
            u64::MAX,
        ] {
            let mut out = vec![9];
            put(v, &mut out);
            assert_eq!(len(v), out.len() - 1, "{v}");
            let mut pos = 1;
            assert_eq!(get(&out, &mut pos), Some(v));
            assert_eq!(pos, out.len());
        }
        assert_eq!(len(127), 1);
        assert_eq!(len(128), 2);
    }

    #[test]
    fn cut_or_overlong_bytes_read_as_nothing() {
        let mut pos = 0;
        assert_eq!(get(&[0x80, 0x80], &mut pos), None);
        assert_eq!(get(&[], &mut pos), None);
        // Eleven bytes, or a tenth that carries past bit 63.
        assert_eq!(get(&[0xff; 11], &mut pos), None);
        let mut over = vec![0xff; 9];
        over.push(0x02);
        assert_eq!(get(&over, &mut pos), None);
        assert_eq!(pos, 0, "nothing read moves nothing");
    }
}
