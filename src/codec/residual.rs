//! Residual texture coding, beside the eigen textures (not in the thesis). An area's change
//! against the decoded reference texture goes through an orthonormal DCT in 8×8 blocks of each
//! eq. 5.6 plane (Y, then U and V at half size), a dead-zone quantizer of one step an area,
//! and run-level Exp-Golomb codes along one frequency-major scan of all the area's blocks (every
//! block's DC first, then every block's lowest AC, ...): a coarse step sends a few block means,
//! a fine one the detail.
//!
//! Why: the eigen textures exist only for the areas the thesis's thresholds find active, and
//! a basis costs setup bytes; this needs none, so every area can be sent and a rate above what
//! the bases can spend is spent. The rate control weighs both per bit of error removed.

use anyhow::{bail, Result};

use super::bits::{BitReader, BitWriter};

/// Quantizer steps in grey levels, indexed by 3 bits.
pub const STEPS: [f32; 8] = [2.5, 3.5, 5.0, 7.0, 10.0, 14.0, 20.0, 28.0];
/// Magnitudes below this fraction of a step above a level round down (a dead zone: a level
/// costs bits that a coefficient just past half a step does not repay). On cap12 at 8 and
/// 16 kbit/s, 0.2 and 0.35 scored alike (face SSIM within .0002) and 0.5 lost .0004–.0010.
const ROUNDING: f32 = 0.35;
const RUN_K: u32 = 1;
const MAX_LEVEL: u32 = 1 << 12;
const BLOCK: usize = 8;

/// One area's residual: the step index and the non-zero levels as (scan position, level),
/// positions ascending.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Residual {
    pub step: u8,
    pub coeffs: Vec<(u32, i32)>,
}

/// The size (width, height, both even) of a vector's Y plane: an area's grid
/// (`Placement::size`) or a block of the frame (`codec::novelty`).
pub type Size = [u32; 2];

/// Samples of a vector of `size`: Y, then U and V at a quarter each.
pub fn dim(size: Size) -> usize {
    let n = (size[0] * size[1]) as usize;
    n + n / 2
}

/// The planes of a vector: offset, width, height.
fn planes(size: Size) -> [(usize, usize, usize); 3] {
    let (w, h) = (size[0] as usize, size[1] as usize);
    let n = w * h;
    [(0, w, h), (n, w / 2, h / 2), (n + n / 4, w / 2, h / 2)]
}

/// Rows of the orthonormal DCT-II of size n (1..=8): `m[k][i]`.
fn dct_matrix(n: usize) -> [[f32; BLOCK]; BLOCK] {
    let mut m = [[0f32; BLOCK]; BLOCK];
    for (k, row) in m.iter_mut().enumerate().take(n) {
        let a = if k == 0 {
            (1.0 / n as f64).sqrt()
        } else {
            (2.0 / n as f64).sqrt()
        };
        for (i, v) in row.iter_mut().enumerate().take(n) {
            *v = (a * (std::f64::consts::PI * (2 * i + 1) as f64 * k as f64 / (2 * n) as f64).cos())
                as f32;
        }
    }
    m
}

fn matrices() -> &'static [[[f32; BLOCK]; BLOCK]; BLOCK + 1] {
    static M: std::sync::OnceLock<[[[f32; BLOCK]; BLOCK]; BLOCK + 1]> = std::sync::OnceLock::new();
    M.get_or_init(|| std::array::from_fn(dct_matrix))
}

/// Every block of every plane: (plane offset, plane width, x, y, block width, block height).
fn blocks(size: Size) -> Vec<(usize, usize, usize, usize, usize, usize)> {
    let mut out = Vec::new();
    for (off, w, h) in planes(size) {
        for y in (0..h).step_by(BLOCK) {
            for x in (0..w).step_by(BLOCK) {
                out.push((off, w, x, y, (w - x).min(BLOCK), (h - y).min(BLOCK)));
            }
        }
    }
    out
}

/// The 2-D transform of every block in place of its samples (`inverse`: back).
fn transform(size: Size, x: &[f32], inverse: bool) -> Vec<f32> {
    let m = matrices();
    let mut out = vec![0f32; x.len()];
    for (off, w, bx, by, bw, bh) in blocks(size) {
        let (mw, mh) = (&m[bw], &m[bh]);
        let at = |i: usize, j: usize| off + (by + j) * w + bx + i;
        // Rows, then columns: t[j][u] = Σ_i M(u, i) x[j][i] (or its transpose).
        let mut t = [[0f32; BLOCK]; BLOCK];
        for (j, tj) in t.iter_mut().enumerate().take(bh) {
            for (u, tu) in tj.iter_mut().enumerate().take(bw) {
                *tu = (0..bw)
                    .map(|i| {
                        let c = if inverse { mw[i][u] } else { mw[u][i] };
                        c * x[at(i, j)]
                    })
                    .sum();
            }
        }
        for v in 0..bh {
            for u in 0..bw {
                out[at(u, v)] = (0..bh)
                    .map(|j| {
                        let c = if inverse { mh[j][v] } else { mh[v][j] };
                        c * t[j][u]
                    })
                    .sum();
            }
        }
    }
    out
}

/// The DCT coefficients of a vector of `size`, each block's at its samples' places.
pub fn forward(size: Size, x: &[f32]) -> Vec<f32> {
    transform(size, x, false)
}

/// The vector of DCT coefficients laid out as `forward` gives them.
pub fn inverse(size: Size, c: &[f32]) -> Vec<f32> {
    transform(size, c, true)
}

/// The scan: the coefficient array's indices, lowest frequency (u + v, then u) first, planes
/// Y, U, V within one frequency, blocks in raster order within one plane.
pub fn scan(size: Size) -> Vec<u32> {
    let texels = (size[0] * size[1]) as usize;
    let mut entries: Vec<((usize, usize, usize), u32)> = Vec::with_capacity(dim(size));
    for (off, w, bx, by, bw, bh) in blocks(size) {
        let p = usize::from(off > 0) + usize::from(off > texels);
        for v in 0..bh {
            for u in 0..bw {
                entries.push(((u + v, u, p), (off + (by + v) * w + bx + u) as u32));
            }
        }
    }
    // Stable: blocks keep their raster order within a (frequency, plane).
    entries.sort_by_key(|e| e.0);
    entries.into_iter().map(|e| e.1).collect()
}

/// Quantizes coefficients (`forward`'s) at step `step` along `scan`.
pub fn quantize(c: &[f32], scan: &[u32], step: u8) -> Residual {
    let s = STEPS[step as usize % STEPS.len()];
    let coeffs = scan
        .iter()
        .enumerate()
        .filter_map(|(pos, &i)| {
            let v = c[i as usize];
            let l = ((v.abs() / s + ROUNDING).floor() as i32).min(MAX_LEVEL as i32);
            (l > 0).then(|| (pos as u32, if v < 0.0 { -l } else { l }))
        })
        .collect();
    Residual { step, coeffs }
}

/// The coefficient array a residual stands for.
pub fn dequantize(r: &Residual, scan: &[u32], dim: usize) -> Vec<f32> {
    let s = STEPS[r.step as usize % STEPS.len()];
    let mut c = vec![0f32; dim];
    for &(pos, l) in &r.coeffs {
        if let Some(&i) = scan.get(pos as usize) {
            if let Some(v) = c.get_mut(i as usize) {
                *v = l as f32 * s;
            }
        }
    }
    c
}

/// The squared error a residual leaves of the coefficients `c` it was quantized from (the
/// transform is orthonormal: the same as in the samples).
pub fn error(r: &Residual, c: &[f32], scan: &[u32], total: f64) -> f64 {
    let s = STEPS[r.step as usize % STEPS.len()] as f64;
    r.coeffs.iter().fold(total, |e, &(pos, l)| {
        let v = c[scan[pos as usize] as usize] as f64;
        e - v * v + (v - l as f64 * s).powi(2)
    })
}

/// Bits `write` takes.
pub fn bits(r: &Residual) -> usize {
    let mut n = 3 + ue_len(r.coeffs.len() as u32, 0);
    let mut next = 0;
    for &(pos, l) in &r.coeffs {
        n += ue_len(pos - next, RUN_K) + ue_len(l.unsigned_abs() - 1, 0) + 1;
        next = pos + 1;
    }
    n
}

fn ue_len(v: u32, k: u32) -> usize {
    BitWriter::ue_len(v as u64, k) as usize
}

/// Errors unless `r` is what `read` could return for an area of `len` positions.
pub fn check(r: &Residual, len: usize) -> Result<()> {
    if r.step as usize >= STEPS.len() || r.coeffs.len() > len {
        bail!("residual of step {} with {} levels", r.step, r.coeffs.len());
    }
    let mut next = 0u64;
    for &(pos, l) in &r.coeffs {
        if (pos as u64) < next || pos as usize >= len || l == 0 || l.unsigned_abs() > MAX_LEVEL {
            bail!("residual level {l} at {pos} out of order or range");
        }
        next = pos as u64 + 1;
    }
    Ok(())
}

pub fn write(w: &mut BitWriter, r: &Residual) {
    w.put(r.step as u32, 3);
    w.put_ue(r.coeffs.len() as u32, 0);
    let mut next = 0;
    for &(pos, l) in &r.coeffs {
        w.put_ue(pos - next, RUN_K);
        w.put_ue(l.unsigned_abs() - 1, 0);
        w.put_bool(l < 0);
        next = pos + 1;
    }
}

/// Reads a residual of an area whose scan has `len` positions, every field bounded.
pub fn read(r: &mut BitReader, len: usize) -> Result<Residual> {
    let step = r.get(3)? as u8;
    let count = r.get_ue(0)? as usize;
    if count > len {
        bail!("{count} residual levels for an area of {len}");
    }
    let mut coeffs = Vec::with_capacity(count);
    let mut next = 0u64;
    for _ in 0..count {
        let pos = next + r.get_ue(RUN_K)? as u64;
        if pos >= len as u64 {
            bail!("residual level at {pos} past the area's {len}");
        }
        let m = r.get_ue(0)?;
        if m >= MAX_LEVEL {
            bail!("residual level of {} steps", m as u64 + 1);
        }
        let l = m as i32 + 1;
        coeffs.push((pos as u32, if r.get_bool()? { -l } else { l }));
        next = pos + 1;
    }
    Ok(Residual { step, coeffs })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_transform_is_orthonormal_on_partial_blocks_and_the_scan_visits_every_coefficient() {
        // 22×14: blocks of 8, 8, 6 by 8, 6 in Y and 8, 3 by 7 in chroma.
        let pl: Size = [22, 14];
        let x: Vec<f32> = (0..dim(pl))
            .map(|i| ((i * 37) % 101) as f32 - 50.0)
            .collect();
        let c = forward(pl, &x);
        let back = inverse(pl, &c);
        let worst = x
            .iter()
            .zip(&back)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(worst < 1e-3, "inverse(forward(x)) off by {worst}");
        let e = |v: &[f32]| v.iter().map(|a| (*a as f64).powi(2)).sum::<f64>();
        assert!((e(&x) - e(&c)).abs() < 1e-3 * e(&x), "energy not kept");
        // A constant block is one DC coefficient of 8 × its value.
        let flat = vec![10f32; dim(pl)];
        let cf = forward(pl, &flat);
        assert!((cf[0] - 80.0).abs() < 1e-3 && cf[1].abs() < 1e-4);
        let mut s = scan(pl);
        // The DCs of Y's six blocks come first, in raster order, then U's and V's.
        assert_eq!(&s[..3], &[0, 8, 16]);
        assert_eq!(s[3], 8 * 22);
        s.sort_unstable();
        assert_eq!(s, (0..dim(pl) as u32).collect::<Vec<_>>());
    }

    #[test]
    fn residuals_round_trip_and_the_error_is_the_samples_error() {
        let pl: Size = [16, 8];
        let x: Vec<f32> = (0..dim(pl))
            .map(|i| 30.0 * ((i as f32) * 0.3).sin() + if i < 64 { 12.0 } else { 0.0 })
            .collect();
        let c = forward(pl, &x);
        let sc = scan(pl);
        let total: f64 = c.iter().map(|v| (*v as f64).powi(2)).sum();
        let mut last = 0.0;
        for step in (0..STEPS.len() as u8).rev() {
            let r = quantize(&c, &sc, step);
            let mut w = BitWriter::new();
            write(&mut w, &r);
            assert_eq!(w.len_bits(), bits(&r));
            let bytes = w.finish();
            assert_eq!(read(&mut BitReader::new(&bytes), sc.len()).unwrap(), r);
            let y = inverse(pl, &dequantize(&r, &sc, dim(pl)));
            let err: f64 = x
                .iter()
                .zip(&y)
                .map(|(a, b)| ((a - b) as f64).powi(2))
                .sum();
            assert!((err - error(&r, &c, &sc, total)).abs() < 1e-2 * total.max(1.0));
            // A finer step never costs fewer bits here, and removes more error.
            assert!(bits(&r) as f64 >= last);
            last = bits(&r) as f64;
            assert!(err < 0.3 * total, "step {step}: {err} of {total}");
        }
        // Hostile counts and positions are errors.
        let mut w = BitWriter::new();
        w.put(0, 3);
        w.put_ue(5000, 0);
        assert!(read(&mut BitReader::new(&w.finish()), sc.len()).is_err());
        let mut w = BitWriter::new();
        w.put(0, 3);
        w.put_ue(1, 0);
        w.put_ue(sc.len() as u32, RUN_K);
        assert!(read(&mut BitReader::new(&w.finish()), sc.len()).is_err());
    }
}
