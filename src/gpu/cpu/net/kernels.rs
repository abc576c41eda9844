//! The interpreter's CPU kernels, NHWC batch 1. Shapes are checked when a graph is loaded
//! (`graph`), so these index without further tests.
//!
//! Why they look like this: the regressor is 34 M multiply-adds a crop, 95 % of them in
//! regular convolutions, which run as one matrix product each (`matrixmultiply` blocks it for
//! the cache and picks AVX2/FMA at run time); the depthwise 3×3 convolutions keep eight
//! channels of one output pixel in a register while they sum the nine taps.

use super::graph::{Kernel, Shape};

/// Activation buffers kept between runs, so a crop's activations (up to 600 kB each) reuse
/// memory instead of faulting in fresh pages every frame (a third of the run went to the
/// kernel before). A buffer comes back when its tensor's last reader has run, so the pool
/// stays at the few activations alive at once.
#[derive(Default)]
pub(super) struct Buffers(Vec<Vec<f32>>);

impl Buffers {
    /// `len` values of `fill`, in the smallest kept buffer that holds them (or the largest).
    pub fn get(&mut self, len: usize, fill: f32) -> Vec<f32> {
        let fits = (0..self.0.len())
            .filter(|&i| self.0[i].capacity() >= len)
            .min_by_key(|&i| self.0[i].capacity());
        let largest = (0..self.0.len()).max_by_key(|&i| self.0[i].capacity());
        let mut v = fits
            .or(largest)
            .map(|i| self.0.swap_remove(i))
            .unwrap_or_default();
        v.clear();
        v.resize(len, fill);
        v
    }

    pub fn put(&mut self, v: Vec<f32>) {
        if v.capacity() > 0 {
            self.0.push(v);
        }
    }
}

/// Input pixel for output position `o`, kernel tap `t`: None in the zero padding.
#[inline]
pub(super) fn tap(o: usize, t: usize, stride: usize, pad: usize, n: usize) -> Option<usize> {
    (o * stride + t).checked_sub(pad).filter(|&i| i < n)
}

/// The output positions `lo..hi` whose kernel tap `t` lands inside an input of `n` pixels
/// (`o * stride + t - pad` in `0..n`), so the inner loops need no bounds tests.
#[inline]
fn taps_inside(t: usize, stride: usize, pad: usize, n: usize, outs: usize) -> (usize, usize) {
    let lo = pad.saturating_sub(t).div_ceil(stride).min(outs);
    let hi = (n + pad).saturating_sub(t).div_ceil(stride).min(outs);
    (lo, hi.max(lo))
}

/// `y += conv(x)`: `y` holds the bias (and any residual) on entry. The product is
/// `Y[pixels × out] += X'[pixels × k·k·in] · W[k·k·in × out]`, X' the input itself for a 1×1
/// stride-1 kernel and its im2col unfolding otherwise.
pub(super) fn conv_acc(
    x: &[f32],
    si: Shape,
    so: Shape,
    kn: &Kernel,
    y: &mut [f32],
    bufs: &mut Buffers,
) {
    let (m, depth, n) = (so.h * so.w, kn.k * kn.k * si.c, so.c);
    let direct = kn.k == 1 && kn.stride == 1 && (si.h, si.w) == (so.h, so.w);
    if direct {
        gemm_acc(m, depth, n, x, &kn.w, y);
    } else {
        let mut cols = bufs.get(m * depth, 0.0);
        im2col(x, si, so, kn, &mut cols);
        gemm_acc(m, depth, n, &cols, &kn.w, y);
        bufs.put(cols);
    }
}

/// `y[m × n] += a[m × depth] · b[depth × n]`, all row-major.
fn gemm_acc(m: usize, depth: usize, n: usize, a: &[f32], b: &[f32], y: &mut [f32]) {
    assert!(a.len() >= m * depth && b.len() >= depth * n && y.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the three slices hold at least the m×depth, depth×n and m×n row-major
    // matrices the strides describe (asserted above), and `y` is borrowed mutably alone.
    unsafe {
        matrixmultiply::sgemm(
            m,
            depth,
            n,
            1.0,
            a.as_ptr(),
            depth as isize,
            1,
            b.as_ptr(),
            n as isize,
            1,
            1.0,
            y.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// Each output pixel's receptive field laid out as one row of `cols` (zeroed by the caller),
/// [ky][kx][in] as the weights are, zeros in the padding.
fn im2col(x: &[f32], si: Shape, so: Shape, kn: &Kernel, cols: &mut [f32]) {
    let (c, k) = (si.c, kn.k);
    let depth = k * k * c;
    for oy in 0..so.h {
        for ky in 0..k {
            let Some(iy) = tap(oy, ky, kn.stride, kn.pad.0, si.h) else {
                continue;
            };
            let in_row = &x[iy * si.w * c..][..si.w * c];
            for kx in 0..k {
                let (lo, hi) = taps_inside(kx, kn.stride, kn.pad.1, si.w, so.w);
                for ox in lo..hi {
                    let ix = ox * kn.stride + kx - kn.pad.1;
                    let dst = ((oy * so.w + ox) * depth) + (ky * k + kx) * c;
                    cols[dst..dst + c].copy_from_slice(&in_row[ix * c..][..c]);
                }
            }
        }
    }
}

/// Channels summed together in the depthwise kernel's registers.
const LANES: usize = 8;

/// Depthwise convolution. Interior pixels of a 3×3 kernel over a multiple of eight channels
/// go through `dw3_interior`; the border (and any other kernel) through the tap-by-tap loop.
/// Every value of `y` is written.
pub(super) fn dwconv(x: &[f32], si: Shape, so: Shape, kn: &Kernel, y: &mut [f32]) {
    let c = si.c;
    let blocked = kn.k == 3 && c.is_multiple_of(LANES);
    // Output columns whose three taps all land inside the input.
    let (lo, hi) = {
        let (lo, _) = taps_inside(0, kn.stride, kn.pad.1, si.w, so.w);
        let (_, hi) = taps_inside(kn.k - 1, kn.stride, kn.pad.1, si.w, so.w);
        (lo, hi.max(lo))
    };
    for (oy, row) in y.chunks_exact_mut(so.w * c).enumerate() {
        let rows: Vec<Option<&[f32]>> = (0..kn.k)
            .map(|ky| {
                tap(oy, ky, kn.stride, kn.pad.0, si.h).map(|iy| &x[iy * si.w * c..][..si.w * c])
            })
            .collect();
        match rows[..] {
            [Some(r0), Some(r1), Some(r2)] if blocked => {
                dw_taps(&rows, si.w, row, kn, c, 0..lo);
                dw3_interior(&[r0, r1, r2], row, kn, c, lo..hi);
                dw_taps(&rows, si.w, row, kn, c, hi..so.w);
            }
            _ => dw_taps(&rows, si.w, row, kn, c, 0..so.w),
        }
    }
}

/// The general depthwise loop over output columns `span` of one row (`rows`: the input row
/// under each kernel row, none in the padding; `n_in` pixels each): bias, then each tap in
/// turn over the span's inside part.
fn dw_taps(
    rows: &[Option<&[f32]>],
    n_in: usize,
    row: &mut [f32],
    kn: &Kernel,
    c: usize,
    span: std::ops::Range<usize>,
) {
    for px in row[span.start * c..span.end * c].chunks_exact_mut(c) {
        px.copy_from_slice(&kn.b);
    }
    for (ky, in_row) in rows.iter().enumerate() {
        let Some(in_row) = in_row else { continue };
        for kx in 0..kn.k {
            let wk = &kn.w[(ky * kn.k + kx) * c..][..c];
            let (lo, hi) = taps_inside(kx, kn.stride, kn.pad.1, n_in, span.end);
            for ox in span.start.max(lo)..hi {
                let ix = ox * kn.stride + kx - kn.pad.1;
                let src = &in_row[ix * c..][..c];
                let dst = &mut row[ox * c..][..c];
                for ((d, &s), &wv) in dst.iter_mut().zip(src).zip(wk) {
                    *d += s * wv;
                }
            }
        }
    }
}

/// 3×3 depthwise over columns where every tap is inside: per eight channels, the nine weight
/// vectors stay loaded while the span's pixels each sum their taps in one accumulator.
fn dw3_interior(
    rows: &[&[f32]; 3],
    row: &mut [f32],
    kn: &Kernel,
    c: usize,
    span: std::ops::Range<usize>,
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features `dw3_interior_avx2` is compiled for.
        return unsafe { dw3_interior_avx2(rows, row, kn, c, span) };
    }
    dw3_interior_body(rows, row, kn, c, span, |a, s, w| a + s * w)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn dw3_interior_avx2(
    rows: &[&[f32]; 3],
    row: &mut [f32],
    kn: &Kernel,
    c: usize,
    span: std::ops::Range<usize>,
) {
    dw3_interior_body(rows, row, kn, c, span, |a, s, w| s.mul_add(w, a))
}

#[inline(always)]
fn dw3_interior_body(
    rows: &[&[f32]; 3],
    row: &mut [f32],
    kn: &Kernel,
    c: usize,
    span: std::ops::Range<usize>,
    fma: impl Fn(f32, f32, f32) -> f32,
) {
    let (stride, pad) = (kn.stride, kn.pad.1);
    for cb in (0..c).step_by(LANES) {
        let mut w = [[0f32; LANES]; 9];
        for (t, wt) in w.iter_mut().enumerate() {
            wt.copy_from_slice(&kn.w[t * c + cb..][..LANES]);
        }
        let mut b = [0f32; LANES];
        b.copy_from_slice(&kn.b[cb..cb + LANES]);
        for ox in span.clone() {
            let mut acc = b;
            for (ky, in_row) in rows.iter().enumerate() {
                for kx in 0..3 {
                    let ix = ox * stride + kx - pad;
                    let src = &in_row[ix * c + cb..][..LANES];
                    let wt = &w[ky * 3 + kx];
                    for l in 0..LANES {
                        acc[l] = fma(acc[l], src[l], wt[l]);
                    }
                }
            }
            row[ox * c + cb..][..LANES].copy_from_slice(&acc);
        }
    }
}

/// `y` starts at minus infinity.
pub(super) fn maxpool(x: &[f32], si: Shape, so: Shape, k: usize, stride: usize, y: &mut [f32]) {
    let c = si.c;
    for oy in 0..so.h {
        for ox in 0..so.w {
            let acc = &mut y[(oy * so.w + ox) * c..][..c];
            for ky in 0..k {
                for kx in 0..k {
                    let (iy, ix) = (oy * stride + ky, ox * stride + kx);
                    let px = &x[(iy * si.w + ix) * c..][..c];
                    for (a, &v) in acc.iter_mut().zip(px) {
                        *a = a.max(v);
                    }
                }
            }
        }
    }
}

/// PReLU in place: negative values scaled by their channel's slope.
pub(super) fn prelu(v: &mut [f32], alpha: &[f32]) {
    for px in v.chunks_exact_mut(alpha.len()) {
        for (v, &a) in px.iter_mut().zip(alpha) {
            // A select of the factor, not a branch, so the loop vectorises.
            *v *= if *v < 0.0 { a } else { 1.0 };
        }
    }
}

/// `v += bias` per pixel.
pub(super) fn add_bias(v: &mut [f32], b: &[f32]) {
    for px in v.chunks_exact_mut(b.len()) {
        for (v, &b) in px.iter_mut().zip(b) {
            *v += b;
        }
    }
}
