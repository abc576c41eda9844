//! CPU twin of `shaders/gaussian.wgsl`: separable Gaussian low-pass, clamp-to-edge.
//!
//! Weights `w_k = exp(-k^2 / (2 sigma^2))` for `k in -r..=r`, `r = ceil(3 sigma)`, divided by
//! their sum (f32). The horizontal pass runs first, then the vertical one; each sums its taps
//! from `k = -r` upwards.

use crate::gpu::types::Plane;

/// Cap on the radius so that an absurd sigma cannot allocate or loop without bound; at this
/// size the kernel already spans any realistic frame many times over.
pub const MAX_RADIUS: usize = 4096;

/// Normalised 1-D kernel (length `2r + 1`) for `sigma > 0`; `[1.0]` otherwise.
pub fn gaussian_weights(sigma: f32) -> Vec<f32> {
    if sigma.is_nan() || sigma <= 0.0 {
        return vec![1.0];
    }
    let r = ((3.0 * sigma).ceil() as usize).min(MAX_RADIUS);
    let denom = 2.0 * sigma * sigma;
    let mut w: Vec<f32> = (0..=2 * r)
        .map(|i| {
            let k = i as f32 - r as f32;
            (-(k * k) / denom).exp()
        })
        .collect();
    let sum: f32 = w.iter().sum();
    for v in &mut w {
        *v /= sum;
    }
    w
}

/// Separable Gaussian blur of `p`; `sigma <= 0` (or NaN) returns a copy.
pub fn gaussian_blur(p: &Plane, sigma: f32) -> Plane {
    let (w, h) = (p.width as usize, p.height as usize);
    if sigma.is_nan() || sigma <= 0.0 || w == 0 || h == 0 {
        return p.clone();
    }
    let kernel = gaussian_weights(sigma);
    let r = kernel.len() / 2;

    // Horizontal: copy each row into a buffer padded by r edge copies on each side, so the
    // inner loop has no clamping or bounds branches.
    let mut tmp = vec![0.0f32; w * h];
    let mut padded = vec![0.0f32; w + 2 * r];
    for y in 0..h {
        let row = &p.data[y * w..(y + 1) * w];
        padded[..r].fill(row[0]);
        padded[r..r + w].copy_from_slice(row);
        padded[r + w..].fill(row[w - 1]);
        let out = &mut tmp[y * w..(y + 1) * w];
        for (x, o) in out.iter_mut().enumerate() {
            let taps = &padded[x..x + 2 * r + 1];
            *o = taps
                .iter()
                .zip(kernel.iter())
                .fold(0.0, |acc, (a, b)| acc + a * b);
        }
    }

    // Vertical: accumulate whole rows, which walks memory linearly and vectorises.
    let mut data = vec![0.0f32; w * h];
    for y in 0..h {
        let out = &mut data[y * w..(y + 1) * w];
        for (i, &wk) in kernel.iter().enumerate() {
            let sy = (y as isize + i as isize - r as isize).clamp(0, h as isize - 1) as usize;
            let src = &tmp[sy * w..(sy + 1) * w];
            for (o, &s) in out.iter_mut().zip(src) {
                *o += wk * s;
            }
        }
    }
    Plane::from_vec(p.width, p.height, data)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_are_normalised_and_symmetric() {
        for sigma in [0.3f32, 1.0, 1.5, 2.7] {
            let k = gaussian_weights(sigma);
            assert_eq!(k.len(), 2 * (3.0 * sigma).ceil() as usize + 1);
            assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            for i in 0..k.len() {
                assert_eq!(k[i], k[k.len() - 1 - i]);
            }
        }
        assert_eq!(gaussian_weights(0.0), vec![1.0]);
        assert_eq!(gaussian_weights(f32::NAN), vec![1.0]);
    }

    #[test]
    fn constant_stays_constant() {
        let p = Plane::from_vec(13, 7, vec![42.5; 13 * 7]);
        let b = gaussian_blur(&p, 2.0);
        for v in b.data {
            assert!((v - 42.5).abs() < 1e-4, "{v}");
        }
    }

    #[test]
    fn impulse_sums_to_one_and_is_symmetric() {
        let (w, h) = (31u32, 29u32);
        let mut p = Plane::new(w, h);
        p.data[(14 * w + 15) as usize] = 1.0;
        let b = gaussian_blur(&p, 1.5);
        let sum: f32 = b.data.iter().sum();
        assert!((sum - 1.0).abs() < 1e-5, "{sum}");
        let c = b.get(15, 14);
        assert!(b.data.iter().all(|&v| v <= c));
        for dy in -5i32..=5 {
            for dx in -5i32..=5 {
                let v = b.get((15 + dx) as u32, (14 + dy) as u32);
                for (sx, sy) in [(-dx, dy), (dx, -dy), (-dx, -dy), (dy, dx)] {
                    let u = b.get((15 + sx) as u32, (14 + sy) as u32);
                    assert!((u - v).abs() < 1e-7, "({dx},{dy}) vs ({sx},{sy})");
                }
            }
        }
        // Separable: the 2-D response is the outer product of the 1-D kernel.
        let k = gaussian_weights(1.5);
        let r = k.len() / 2;
        assert!((b.get(15, 14) - k[r] * k[r]).abs() < 1e-7);
        assert!((b.get(17, 13) - k[r + 2] * k[r - 1]).abs() < 1e-7);
    }

    #[test]
    fn matches_naive_clamped_convolution() {
        let (w, h) = (9u32, 6u32);
        let p = Plane::from_vec(w, h, (0..w * h).map(|i| ((i * 37) % 11) as f32).collect());
        let sigma = 1.2;
        let k = gaussian_weights(sigma);
        let r = (k.len() / 2) as i32;
        let b = gaussian_blur(&p, sigma);
        for y in 0..h as i32 {
            for x in 0..w as i32 {
                let mut acc = 0.0;
                for j in -r..=r {
                    for i in -r..=r {
                        acc +=
                            k[(i + r) as usize] * k[(j + r) as usize] * p.get_clamped(x + i, y + j);
                    }
                }
                assert!((acc - b.get(x as u32, y as u32)).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn odd_sizes_and_copies() {
        let p = Plane::from_vec(1, 1, vec![3.0]);
        assert!((gaussian_blur(&p, 5.0).data[0] - 3.0).abs() < 1e-5);
        let q = Plane::from_vec(3, 1, vec![1.0, 2.0, 3.0]);
        assert_eq!(gaussian_blur(&q, 0.0), q);
        assert_eq!(gaussian_blur(&q, -1.0), q);
        assert_eq!(gaussian_blur(&Plane::new(0, 5), 1.0), Plane::new(0, 5));
    }
}
