//! K-L transform (thesis §5.4, eqs. 5.7–5.9) of one area's textures, and the same machinery for
//! the mesh deformations of the motion coder. With M samples of dimension D ≫ M, the
//! eigenvectors of C_x = E{(x − m)(x − m)ᵀ} come from the M×M Gram matrix (the eigenface trick).

use nalgebra::{DMatrix, SymmetricEigen};

/// A basis: the mean, `n` orthonormal rows of A (eq. 5.8), largest eigenvalue first, and each
/// coefficient's standard deviation over the training set.
#[derive(Clone, Debug, PartialEq)]
pub struct Basis {
    pub mean: Vec<f32>,
    pub rows: Vec<Vec<f32>>,
    pub sigma: Vec<f32>,
}

impl Basis {
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Trains on `samples` (equal lengths), keeping at most `n` components. `centred`: subtract
    /// the mean (eq. 5.9); otherwise the mean is zero and the basis spans the samples' second
    /// moment (the motion coder: zero coefficients are the reference shape).
    pub fn train(samples: &[Vec<f32>], n: usize, centred: bool) -> Option<Basis> {
        let m = samples.len();
        let d = samples.first()?.len();
        if d == 0 || samples.iter().any(|s| s.len() != d) {
            return None;
        }
        let mut mean = vec![0f64; d];
        if centred {
            for s in samples {
                for (a, &v) in mean.iter_mut().zip(s) {
                    *a += v as f64;
                }
            }
            for a in &mut mean {
                *a /= m as f64;
            }
        }
        let centred_rows: Vec<Vec<f64>> = samples
            .iter()
            .map(|s| s.iter().zip(&mean).map(|(&v, &mu)| v as f64 - mu).collect())
            .collect();
        let gram = DMatrix::from_fn(m, m, |i, j| {
            centred_rows[i]
                .iter()
                .zip(&centred_rows[j])
                .map(|(a, b)| a * b)
                .sum::<f64>()
        });
        let eig = SymmetricEigen::new(gram);
        let mut order: Vec<usize> = (0..m).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let mut rows = Vec::new();
        let mut sigma = Vec::new();
        for &k in order.iter().take(n) {
            let lambda = eig.eigenvalues[k];
            if lambda.is_nan() || lambda <= 1e-6 * eig.eigenvalues[order[0]].max(1e-12) {
                break;
            }
            // u_k = Xᵀ v_k / sqrt(λ_k) is a unit eigenvector of XᵀX.
            let mut u = vec![0f64; d];
            for (i, row) in centred_rows.iter().enumerate() {
                let c = eig.eigenvectors[(i, k)];
                for (a, &v) in u.iter_mut().zip(row) {
                    *a += c * v;
                }
            }
            let norm = u.iter().map(|v| v * v).sum::<f64>().sqrt();
            if norm <= 0.0 {
                break;
            }
            rows.push(u.iter().map(|v| (v / norm) as f32).collect());
            sigma.push((lambda / m as f64).sqrt() as f32);
        }
        Some(Basis {
            mean: mean.iter().map(|&v| v as f32).collect(),
            rows,
            sigma,
        })
    }

    /// Eq. 5.8: the first `n` coefficients of x.
    pub fn project(&self, x: &[f32], n: usize) -> Vec<f32> {
        self.rows
            .iter()
            .take(n)
            .map(|r| {
                r.iter()
                    .zip(x.iter().zip(&self.mean))
                    .map(|(a, (v, m))| a * (v - m))
                    .sum()
            })
            .collect()
    }

    /// m + Σ yᵢ aᵢ.
    pub fn reconstruct(&self, y: &[f32]) -> Vec<f32> {
        let mut x = self.mean.clone();
        for (r, &c) in self.rows.iter().zip(y) {
            if c != 0.0 {
                for (a, &b) in x.iter_mut().zip(r) {
                    *a += c * b;
                }
            }
        }
        x
    }

    /// The basis as the decoder gets it (what the bytes returned beside it hold): the mean on
    /// a grid of `mean_step` (1 for textures: the 8-bit sample grid), every row on ±`levels`
    /// steps of its own scale (textures: `setup::TEXTURE_LEVELS`).
    pub fn quantized_with(&self, mean_step: f32, levels: i32) -> (Basis, Vec<u8>) {
        let mut bytes = Vec::new();
        let mut q = self.clone();
        let put_f32 = |b: &mut Vec<u8>, v: f32| b.extend_from_slice(&v.to_le_bytes());
        bytes.extend_from_slice(&(self.mean.len() as u32).to_le_bytes());
        bytes.push(self.rows.len() as u8);
        let peak = self.mean.iter().fold(0f32, |a, v| a.max(v.abs()));
        let mscale = mean_step.max(peak / 32767.0).max(1e-6);
        let lv = levels.clamp(1, 127) as f32;
        put_f32(&mut bytes, mscale);
        for (i, m) in self.mean.iter().enumerate() {
            let v = (m / mscale).round().clamp(-32767.0, 32767.0) as i16;
            bytes.extend_from_slice(&v.to_le_bytes());
            q.mean[i] = v as f32 * mscale;
        }
        for (k, r) in self.rows.iter().enumerate() {
            let scale = r.iter().fold(0f32, |a, v| a.max(v.abs())).max(1e-12) / lv;
            put_f32(&mut bytes, scale);
            put_f32(&mut bytes, self.sigma[k]);
            for (i, v) in r.iter().enumerate() {
                let c = (v / scale).round().clamp(-lv, lv) as i8;
                bytes.push(c as u8);
                q.rows[k][i] = c as f32 * scale;
            }
        }
        (q, bytes)
    }

    /// Bytes `quantized_with` writes for this basis.
    pub fn encoded_len(&self) -> usize {
        let d = self.mean.len();
        9 + 2 * d + self.rows.len() * (8 + d)
    }

    /// `quantized_with` at 8-bit rows and a fine mean (the motion basis).
    pub fn quantized(&self) -> (Basis, Vec<u8>) {
        self.quantized_with(0.0, 127)
    }

    /// Reads what `quantized` wrote; `max_dim` bounds the allocation.
    pub fn from_bytes(r: &mut super::packet::Reader, max_dim: usize) -> anyhow::Result<Basis> {
        let d = r.u32()? as usize;
        let n = r.u8()? as usize;
        if d == 0 || d > max_dim {
            anyhow::bail!("basis of dimension {d} (at most {max_dim})");
        }
        r.need(4 + 2 * d + n * (8 + d))?;
        let mscale = r.f32()?;
        let mut mean = Vec::with_capacity(d);
        for _ in 0..d {
            mean.push(r.i16()? as f32 * mscale);
        }
        let mut rows = Vec::with_capacity(n);
        let mut sigma = Vec::with_capacity(n);
        for _ in 0..n {
            let scale = r.f32()?;
            sigma.push(r.f32()?);
            let bytes = r.take(d)?;
            rows.push(bytes.iter().map(|&b| (b as i8) as f32 * scale).collect());
        }
        if !mean
            .iter()
            .chain(rows.iter().flatten())
            .chain(&sigma)
            .all(|v| v.is_finite())
        {
            anyhow::bail!("basis holds a non-finite value");
        }
        Ok(Basis { mean, rows, sigma })
    }
}

/// The thesis's 5-bit coefficient quantizer: 32 levels over ±2.5σ.
pub const COEFF_BITS: u32 = 5;

pub fn quantize(y: f32, sigma: f32) -> u32 {
    let step = 5.0 * sigma.max(1e-6) / 32.0;
    ((y / step).round().clamp(-16.0, 15.0) + 16.0) as u32
}

pub fn dequantize(q: u32, sigma: f32) -> f32 {
    let step = 5.0 * sigma.max(1e-6) / 32.0;
    (q.min(31) as f32 - 16.0) * step
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_two_dimensional_set_is_recovered_by_two_components() {
        // Samples in a 2-D subspace of R^50 plus a mean.
        let a: Vec<f32> = (0..50).map(|i| (i as f32 * 0.3).sin()).collect();
        let b: Vec<f32> = (0..50).map(|i| (i as f32 * 0.17).cos()).collect();
        let samples: Vec<Vec<f32>> = (0..30)
            .map(|k| {
                let (s, t) = ((k as f32 * 1.3).sin() * 4.0, (k as f32 * 0.7).cos() * 2.0);
                (0..50).map(|i| 10.0 + s * a[i] + t * b[i]).collect()
            })
            .collect();
        let basis = Basis::train(&samples, 5, true).unwrap();
        assert_eq!(basis.rows.len(), 2, "rank 2: no third component");
        for x in &samples {
            let y = basis.project(x, 2);
            let r = basis.reconstruct(&y);
            let err: f32 = r
                .iter()
                .zip(x)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f32::max);
            assert!(err < 1e-3, "reconstruction error {err}");
        }
        assert!(basis.sigma[0] >= basis.sigma[1]);
        let (q, bytes) = basis.quantized();
        assert_eq!(bytes.len(), basis.encoded_len());
        let mut r = crate::codec::packet::Reader::new(&bytes);
        assert_eq!(Basis::from_bytes(&mut r, 100).unwrap(), q);
    }

    #[test]
    fn quantizer_levels() {
        assert_eq!(quantize(0.0, 1.0), 16);
        assert_eq!(dequantize(quantize(1.0, 1.0), 1.0), 1.0 * 5.0 / 32.0 * 6.0);
        assert_eq!(quantize(1e9, 1.0), 31);
        assert_eq!(quantize(-1e9, 1.0), 0);
    }
}
