//! A small NHWC float32 interpreter for the `.fcnet` graphs `tools/face_landmark_to_fcnet.py`
//! writes: the six operator kinds of MediaPipe's face-mesh regressor (conv, depthwise conv,
//! PReLU, add, max pool, channel pad), batch 1. Everything in the file is checked on load
//! (sizes, offsets, every operator's shapes), so running a loaded graph cannot go out of
//! bounds.

use super::kernels;
use anyhow::{bail, ensure, Context, Result};
use serde::Deserialize;
use std::sync::atomic::{AtomicU64, Ordering};

const MAGIC: &[u8; 8] = b"FCNET001";
/// Bounds checked before anything is allocated.
const MAX_HEADER: usize = 1 << 20;
const MAX_TENSORS: usize = 4096;
const MAX_ELEMENTS: usize = 1 << 24;

#[derive(Deserialize)]
struct Header {
    input: usize,
    outputs: Vec<usize>,
    tensors: Vec<TensorDecl>,
    ops: Vec<OpDecl>,
}

#[derive(Deserialize)]
struct TensorDecl {
    shape: Vec<i64>,
    #[serde(default)]
    data: Option<[usize; 2]>,
}

#[derive(Deserialize)]
struct OpDecl {
    op: String,
    inputs: Vec<usize>,
    output: usize,
    #[serde(default)]
    stride: usize,
    #[serde(default)]
    same: bool,
    #[serde(default)]
    size: usize,
    #[serde(default)]
    pads: Vec<[i64; 2]>,
}

/// An activation's shape: height, width, channels (batch 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    pub h: usize,
    pub w: usize,
    pub c: usize,
}

impl Shape {
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn len(&self) -> usize {
        self.h * self.w * self.c
    }
}

/// A convolution's weights and geometry (regular or depthwise).
#[derive(Clone, Debug)]
pub(crate) struct Kernel {
    /// Regular: [ky][kx][in][out] (transposed from TFLite's [out][ky][kx][in], so the weights
    /// are the right-hand matrix of the im2col product). Depthwise: [ky][kx][c].
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    pub k: usize,
    pub stride: usize,
    /// Zero padding before the first row and column.
    pub pad: (usize, usize),
}

#[derive(Clone, Debug)]
pub(crate) enum Op {
    /// A regular convolution; `fuse` folds a following residual add and PReLU into it.
    Conv {
        x: usize,
        kernel: Kernel,
        residual: Option<usize>,
        prelu: Option<Vec<f32>>,
        out: usize,
    },
    DwConv {
        x: usize,
        kernel: Kernel,
        out: usize,
    },
    Prelu {
        x: usize,
        alpha: Vec<f32>,
        out: usize,
    },
    Add {
        a: usize,
        b: usize,
        out: usize,
    },
    MaxPool {
        x: usize,
        k: usize,
        stride: usize,
        out: usize,
    },
    /// Zero channels appended after the input's (the residual branch of a widening block).
    PadChannels {
        x: usize,
        before: usize,
        out: usize,
    },
}

impl Op {
    pub(crate) fn output(&self) -> usize {
        match *self {
            Op::Conv { out, .. }
            | Op::DwConv { out, .. }
            | Op::Prelu { out, .. }
            | Op::Add { out, .. }
            | Op::MaxPool { out, .. }
            | Op::PadChannels { out, .. } => out,
        }
    }

    /// The tensors an operator reads (one or two; no allocation, it runs per operator).
    pub(crate) fn inputs(&self) -> impl Iterator<Item = usize> {
        let (a, b) = match *self {
            Op::Conv { x, residual, .. } => (x, residual),
            Op::DwConv { x, .. }
            | Op::Prelu { x, .. }
            | Op::MaxPool { x, .. }
            | Op::PadChannels { x, .. } => (x, None),
            Op::Add { a, b, .. } => (a, Some(b)),
        };
        std::iter::once(a).chain(b)
    }
}

/// A loaded graph.
#[derive(Clone, Debug)]
pub struct Graph {
    ops: Vec<Op>,
    shapes: Vec<Shape>,
    input: usize,
    outputs: Vec<usize>,
    /// The index of the last operator reading each tensor (`usize::MAX` for the graph's
    /// input and outputs, which are never overwritten).
    last_use: Vec<usize>,
    /// Unique to each parse (clones share it): what the GPU keys its uploaded weights by.
    id: u64,
}

fn f16_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = ((h >> 10) & 0x1f) as i32;
    let frac = (h & 0x3ff) as f32;
    match exp {
        0 => sign * frac * 2f32.powi(-24),
        31 if frac == 0.0 => sign * f32::INFINITY,
        31 => f32::NAN,
        e => sign * (1.0 + frac / 1024.0) * 2f32.powi(e - 15),
    }
}

/// TFLite's padding rule: output size and the padding before, per axis.
fn out_size(input: usize, k: usize, stride: usize, same: bool) -> Option<(usize, usize)> {
    if stride == 0 || k == 0 {
        return None;
    }
    if same {
        let out = input.div_ceil(stride);
        let total = ((out - 1) * stride + k).saturating_sub(input);
        Some((out, total / 2))
    } else {
        (input >= k).then(|| ((input - k) / stride + 1, 0))
    }
}

impl Graph {
    pub fn parse(bytes: &[u8]) -> Result<Graph> {
        let (header, blob) = read_header(bytes)?;
        ensure!(blob.len().is_multiple_of(2), "network weights cut short");
        let halves = blob.len() / 2;
        ensure!(
            header.tensors.len() <= MAX_TENSORS,
            "{} tensors",
            header.tensors.len()
        );
        let weights = |t: &TensorDecl| -> Result<Vec<f32>> {
            let Some([off, len]) = t.data else {
                bail!("a weight tensor has no data")
            };
            ensure!(
                len <= MAX_ELEMENTS && off.checked_add(len).is_some_and(|e| e <= halves),
                "weights [{off}, +{len}) outside the file"
            );
            Ok(blob[2 * off..2 * (off + len)]
                .chunks_exact(2)
                .map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]])))
                .collect())
        };
        let tensor = |i: usize| {
            header
                .tensors
                .get(i)
                .with_context(|| format!("tensor {i} out of range"))
        };
        // Activation shapes, filled in operator order from the input.
        let mut shapes: Vec<Option<Shape>> = vec![None; header.tensors.len()];
        let decl_shape = |t: &TensorDecl| -> Result<Shape> {
            match t.shape[..] {
                [1, h, w, c] if h > 0 && w > 0 && c > 0 => {
                    let s = Shape {
                        h: h as usize,
                        w: w as usize,
                        c: c as usize,
                    };
                    ensure!(s.len() <= MAX_ELEMENTS, "activation too large");
                    Ok(s)
                }
                _ => bail!("activation shape {:?} is not [1, h, w, c]", t.shape),
            }
        };
        let input = header.input;
        *shapes.get_mut(input).context("input tensor out of range")? =
            Some(decl_shape(tensor(input)?)?);
        let mut ops = Vec::with_capacity(header.ops.len());
        for (n, d) in header.ops.iter().enumerate() {
            let act = |i: usize| -> Result<(usize, Shape)> {
                let t = *d.inputs.get(i).context("missing input")?;
                let s = shapes
                    .get(t)
                    .copied()
                    .flatten()
                    .with_context(|| format!("tensor {t} used before it is computed"))?;
                Ok((t, s))
            };
            let declared = decl_shape(tensor(d.output)?)?;
            let (op, shape) = match d.op.as_str() {
                "conv" | "dwconv" => {
                    let (x, s) = act(0)?;
                    let wt = tensor(*d.inputs.get(1).context("missing weights")?)?;
                    let bt = tensor(*d.inputs.get(2).context("missing bias")?)?;
                    let (w, b) = (weights(wt)?, weights(bt)?);
                    conv_op(d, x, s, &wt.shape, w, b)?
                }
                "prelu" => {
                    let (x, s) = act(0)?;
                    let alpha = weights(tensor(*d.inputs.get(1).context("missing alpha")?)?)?;
                    ensure!(
                        alpha.len() == s.c,
                        "PReLU has {} slopes for {} channels",
                        alpha.len(),
                        s.c
                    );
                    (
                        Op::Prelu {
                            x,
                            alpha,
                            out: d.output,
                        },
                        s,
                    )
                }
                "add" => {
                    let ((a, sa), (b, sb)) = (act(0)?, act(1)?);
                    ensure!(sa == sb, "add of {sa:?} and {sb:?}");
                    (
                        Op::Add {
                            a,
                            b,
                            out: d.output,
                        },
                        sa,
                    )
                }
                "maxpool" => {
                    let (x, s) = act(0)?;
                    ensure!(!d.same, "max pool with SAME padding");
                    let (oh, _) = out_size(s.h, d.size, d.stride, false).context("pool")?;
                    let (ow, _) = out_size(s.w, d.size, d.stride, false).context("pool")?;
                    let op = Op::MaxPool {
                        x,
                        k: d.size,
                        stride: d.stride,
                        out: d.output,
                    };
                    (
                        op,
                        Shape {
                            h: oh,
                            w: ow,
                            c: s.c,
                        },
                    )
                }
                "pad" => {
                    let (x, s) = act(0)?;
                    let ok = d.pads.len() == 4
                        && d.pads[..3].iter().all(|p| *p == [0, 0])
                        && d.pads[3].iter().all(|&p| (0..=4096).contains(&p));
                    ensure!(ok, "only channel padding is supported, got {:?}", d.pads);
                    let [before, after] = d.pads[3];
                    let c = s.c + (before + after) as usize;
                    let op = Op::PadChannels {
                        x,
                        before: before as usize,
                        out: d.output,
                    };
                    (op, Shape { c, ..s })
                }
                other => bail!("operator {n}: unknown kind {other:?}"),
            };
            ensure!(
                shape == declared,
                "operator {n} ({}) makes {shape:?}, the file says {declared:?}",
                d.op
            );
            shapes[d.output] = Some(shape);
            ops.push(op);
        }
        Self::assemble(ops, shapes, input, &header.outputs)
    }

    /// The parsed operators as a graph: outputs checked, convolutions fused with the add and
    /// PReLU after them, each tensor's last use (for reusing its buffer).
    fn assemble(
        ops: Vec<Op>,
        shapes: Vec<Option<Shape>>,
        input: usize,
        outputs: &[usize],
    ) -> Result<Graph> {
        let mut out = Vec::new();
        for &o in outputs {
            ensure!(
                shapes.get(o).copied().flatten().is_some(),
                "output tensor {o} is never computed"
            );
            out.push(o);
        }
        let shapes: Vec<Shape> = shapes
            .into_iter()
            .map(|s| s.unwrap_or(Shape { h: 0, w: 0, c: 0 }))
            .collect();
        let ops = fuse(ops, &out, shapes.len());
        let mut last_use = vec![0; shapes.len()];
        for (n, op) in ops.iter().enumerate() {
            for t in op.inputs() {
                last_use[t] = n;
            }
        }
        for &t in out.iter().chain([&input]) {
            last_use[t] = usize::MAX;
        }
        static NEXT_ID: AtomicU64 = AtomicU64::new(0);
        Ok(Graph {
            ops,
            shapes,
            input,
            outputs: out,
            last_use,
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
        })
    }

    pub fn input_shape(&self) -> Shape {
        self.shapes[self.input]
    }

    /// The operators in run order, with the convolutions' chains folded in.
    pub(crate) fn ops(&self) -> &[Op] {
        &self.ops
    }

    /// Every tensor's shape, by tensor index (weights and unused tensors 0×0×0).
    pub(crate) fn shapes(&self) -> &[Shape] {
        &self.shapes
    }

    pub(crate) fn input(&self) -> usize {
        self.input
    }

    pub(crate) fn outputs(&self) -> &[usize] {
        &self.outputs
    }

    /// The index of the last operator reading each tensor (`usize::MAX`: never freed).
    pub(crate) fn last_use(&self) -> &[usize] {
        &self.last_use
    }

    pub(crate) fn id(&self) -> u64 {
        self.id
    }

    /// Runs the graph on an NHWC input of `input_shape()`; returns the outputs in file order.
    pub fn run(&self, input: &[f32]) -> Result<Vec<Vec<f32>>> {
        ensure!(
            input.len() == self.input_shape().len(),
            "network input has {} values, expected {}",
            input.len(),
            self.input_shape().len()
        );
        thread_local! {
            static BUFFERS: std::cell::RefCell<kernels::Buffers> = Default::default();
        }
        BUFFERS.with_borrow_mut(|bufs| self.run_with(input, bufs))
    }

    fn run_with(&self, input: &[f32], bufs: &mut kernels::Buffers) -> Result<Vec<Vec<f32>>> {
        let mut vals: Vec<Vec<f32>> = vec![Vec::new(); self.shapes.len()];
        let mut x0 = bufs.get(input.len(), 0.0);
        x0.copy_from_slice(input);
        vals[self.input] = x0;
        for (n, op) in self.ops.iter().enumerate() {
            let so = self.shapes[op.output()];
            let (out, v) = match op {
                Op::Conv {
                    x,
                    kernel,
                    residual,
                    prelu,
                    out,
                } => {
                    let mut y = match *residual {
                        Some(r) if self.last_use[r] == n && r != *x => std::mem::take(&mut vals[r]),
                        Some(r) => {
                            let mut y = bufs.get(so.len(), 0.0);
                            y.copy_from_slice(&vals[r]);
                            y
                        }
                        None => bufs.get(so.len(), 0.0),
                    };
                    kernels::add_bias(&mut y, &kernel.b);
                    kernels::conv_acc(&vals[*x], self.shapes[*x], so, kernel, &mut y, bufs);
                    if let Some(alpha) = prelu {
                        kernels::prelu(&mut y, alpha);
                    }
                    (*out, y)
                }
                Op::DwConv { x, kernel, out } => {
                    let mut y = bufs.get(so.len(), 0.0);
                    kernels::dwconv(&vals[*x], self.shapes[*x], so, kernel, &mut y);
                    (*out, y)
                }
                Op::Prelu { x, alpha, out } => {
                    let mut v = take_or_copy(&mut vals, *x, self.last_use[*x] == n, bufs);
                    kernels::prelu(&mut v, alpha);
                    (*out, v)
                }
                Op::Add { a, b, out } => {
                    let (a, b) = if self.last_use[*a] != n && self.last_use[*b] == n {
                        (*b, *a)
                    } else {
                        (*a, *b)
                    };
                    let mut v = take_or_copy(&mut vals, a, self.last_use[a] == n && a != b, bufs);
                    for (p, &q) in v.iter_mut().zip(&vals[b]) {
                        *p += q;
                    }
                    (*out, v)
                }
                Op::MaxPool { x, k, stride, out } => {
                    let mut y = bufs.get(so.len(), f32::NEG_INFINITY);
                    kernels::maxpool(&vals[*x], self.shapes[*x], so, *k, *stride, &mut y);
                    (*out, y)
                }
                Op::PadChannels { x, before, out } => {
                    let si = self.shapes[*x];
                    let mut v = bufs.get(so.len(), 0.0);
                    for (p, src) in vals[*x].chunks_exact(si.c).enumerate() {
                        v[p * so.c + before..p * so.c + before + si.c].copy_from_slice(src);
                    }
                    (*out, v)
                }
            };
            for t in op.inputs() {
                if self.last_use[t] == n {
                    bufs.put(std::mem::take(&mut vals[t]));
                }
            }
            bufs.put(std::mem::replace(&mut vals[out], v));
        }
        Ok(self
            .outputs
            .iter()
            .map(|&o| std::mem::take(&mut vals[o]))
            .collect())
    }
}

/// A tensor's values for an operator to overwrite: moved out when nothing reads it later.
fn take_or_copy(
    vals: &mut [Vec<f32>],
    t: usize,
    last: bool,
    bufs: &mut kernels::Buffers,
) -> Vec<f32> {
    if last {
        std::mem::take(&mut vals[t])
    } else {
        let mut v = bufs.get(vals[t].len(), 0.0);
        v.copy_from_slice(&vals[t]);
        v
    }
}

/// Folds each `conv → add(residual) → PReLU` chain (or `conv → PReLU`, `conv → add`) into
/// the convolution, which then runs where the chain's last operator was, when the residual is
/// ready: two passes over the activation saved per block. A link is folded only when its
/// tensor has that one reader and is no graph output, and only in a graph where every tensor
/// is written once (anything else runs as the file says).
fn fuse(ops: Vec<Op>, outputs: &[usize], tensors: usize) -> Vec<Op> {
    let mut writers = vec![0usize; tensors];
    let mut readers = vec![0usize; tensors];
    let mut reader = vec![0usize; tensors];
    for (i, op) in ops.iter().enumerate() {
        writers[op.output()] += 1;
        for t in op.inputs() {
            readers[t] += 1;
            reader[t] = i;
        }
    }
    for &o in outputs {
        readers[o] += 2;
    }
    if writers.iter().any(|&w| w > 1) {
        return ops;
    }
    let mut slots: Vec<Option<Op>> = ops.into_iter().map(Some).collect();
    for i in 0..slots.len() {
        let Some(Op::Conv {
            out,
            residual: None,
            prelu: None,
            ..
        }) = slots[i]
        else {
            continue;
        };
        let (mut end, mut at, mut residual, mut alpha) = (out, i, None, None);
        let mut folded = Vec::new();
        // The one later operator reading `t`, if `t` has just that reader.
        let next = |t: usize, at: usize| (readers[t] == 1 && reader[t] > at).then(|| reader[t]);
        if let Some(j) = next(end, at) {
            if let Some(Op::Add { a, b, out }) = slots[j] {
                let other = if a == end { b } else { a };
                if other != end {
                    (residual, end, at) = (Some(other), out, j);
                    folded.push(j);
                }
            }
        }
        if let Some(j) = next(end, at) {
            if let Some(Op::Prelu { alpha: a, out, .. }) = &slots[j] {
                (alpha, end, at) = (Some(a.clone()), *out, j);
                folded.push(j);
            }
        }
        if at == i {
            continue;
        }
        let Some(Op::Conv { x, kernel, .. }) = slots[i].take() else {
            continue;
        };
        for j in folded {
            slots[j] = None;
        }
        slots[at] = Some(Op::Conv {
            x,
            kernel,
            residual,
            prelu: alpha,
            out: end,
        });
    }
    slots.into_iter().flatten().collect()
}

/// The file's JSON header and the f16 weight blob after it.
fn read_header(bytes: &[u8]) -> Result<(Header, &[u8])> {
    ensure!(
        bytes.len() >= 12 && &bytes[..8] == MAGIC,
        "not a facecall network (.fcnet): bad magic"
    );
    let n = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
    ensure!(
        n <= MAX_HEADER && 12 + n <= bytes.len(),
        "network header of {n} bytes does not fit the file"
    );
    let header: Header = serde_json::from_slice(&bytes[12..12 + n]).context("network header")?;
    Ok((header, &bytes[12 + n..]))
}

/// A convolution's operator (full or depthwise) from its declaration: the shapes checked, a
/// full convolution's weights re-laid [ky][kx][in][out] for the im2col GEMM.
fn conv_op(
    d: &OpDecl,
    x: usize,
    s: Shape,
    wshape: &[i64],
    w: Vec<f32>,
    b: Vec<f32>,
) -> Result<(Op, Shape)> {
    let [o, kh, kw, i] = wshape[..] else {
        bail!("weights of rank {}", wshape.len())
    };
    ensure!(kh == kw && kh > 0, "non-square kernel {kh}x{kw}");
    let k = kh as usize;
    let (oh, ph) = out_size(s.h, k, d.stride, d.same).context("kernel")?;
    let (ow, pw) = out_size(s.w, k, d.stride, d.same).context("kernel")?;
    if d.op == "conv" {
        let (o, i) = (o as usize, i as usize);
        ensure!(
            i == s.c && w.len() == o * k * k * i && b.len() == o,
            "conv shapes"
        );
        let mut t = vec![0f32; w.len()];
        for oc in 0..o {
            for ky in 0..k {
                for kx in 0..k {
                    for ic in 0..i {
                        t[((ky * k + kx) * i + ic) * o + oc] = w[((oc * k + ky) * k + kx) * i + ic];
                    }
                }
            }
        }
        let op = Op::Conv {
            x,
            kernel: Kernel {
                w: t,
                b,
                k,
                stride: d.stride,
                pad: (ph, pw),
            },
            residual: None,
            prelu: None,
            out: d.output,
        };
        Ok((op, Shape { h: oh, w: ow, c: o }))
    } else {
        ensure!(
            o == 1 && i as usize == s.c && w.len() == k * k * s.c && b.len() == s.c,
            "depthwise conv shapes"
        );
        let op = Op::DwConv {
            x,
            kernel: Kernel {
                w,
                b,
                k,
                stride: d.stride,
                pad: (ph, pw),
            },
            out: d.output,
        };
        Ok((
            op,
            Shape {
                h: oh,
                w: ow,
                c: s.c,
            },
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_values() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x3555), 0.333_251_95);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
    }

    #[test]
    fn tflite_padding() {
        assert_eq!(out_size(192, 3, 2, true), Some((96, 0)));
        assert_eq!(out_size(96, 3, 1, true), Some((96, 1)));
        assert_eq!(out_size(3, 3, 3, false), Some((1, 0)));
        assert_eq!(out_size(2, 3, 1, false), None);
    }

    /// The textbook loops, the fast paths' reference.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        x: &[f32],
        si: Shape,
        so: Shape,
        w: &[f32],
        b: &[f32],
        k: usize,
        stride: usize,
        pad: (usize, usize),
        depthwise: bool,
    ) -> Vec<f32> {
        let mut y = vec![0f32; so.len()];
        for oy in 0..so.h {
            for ox in 0..so.w {
                for oc in 0..so.c {
                    let mut acc = b[oc];
                    for ky in 0..k {
                        for kx in 0..k {
                            let (Some(iy), Some(ix)) = (
                                kernels::tap(oy, ky, stride, pad.0, si.h),
                                kernels::tap(ox, kx, stride, pad.1, si.w),
                            ) else {
                                continue;
                            };
                            let px = (iy * si.w + ix) * si.c;
                            if depthwise {
                                acc += x[px + oc] * w[(ky * k + kx) * si.c + oc];
                            } else {
                                for ic in 0..si.c {
                                    acc += x[px + ic] * w[((ky * k + kx) * si.c + ic) * so.c + oc];
                                }
                            }
                        }
                    }
                    y[(oy * so.w + ox) * so.c + oc] = acc;
                }
            }
        }
        y
    }

    #[test]
    fn fast_convolutions_match_the_textbook_loops() {
        let mut seed = 7u32;
        let mut rnd = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (seed >> 8) as f32 / (1 << 24) as f32 - 0.5
                })
                .collect()
        };
        // (input h, w, in channels, out channels, kernel, stride, SAME padding)
        for (h, w, ci, co, k, stride, same) in [
            (9, 7, 3, 5, 3, 2, true),
            (8, 8, 4, 6, 3, 1, true),
            (6, 5, 5, 4, 1, 1, false),
            (7, 7, 2, 3, 3, 3, false),
            (3, 3, 6, 9, 3, 1, false),
            (10, 4, 8, 8, 5, 2, true),
        ] {
            let si = Shape { h, w, c: ci };
            let (oh, ph) = out_size(h, k, stride, same).unwrap();
            let (ow, pw) = out_size(w, k, stride, same).unwrap();
            let x = rnd(si.len());
            let so = Shape {
                h: oh,
                w: ow,
                c: co,
            };
            let (wt, b) = (rnd(k * k * ci * co), rnd(co));
            let want = naive(&x, si, so, &wt, &b, k, stride, (ph, pw), false);
            let kn = Kernel {
                w: wt.clone(),
                b: b.clone(),
                k,
                stride,
                pad: (ph, pw),
            };
            let mut got = vec![0f32; so.len()];
            kernels::add_bias(&mut got, &b);
            kernels::conv_acc(&x, si, so, &kn, &mut got, &mut kernels::Buffers::default());
            let sd = Shape { c: ci, ..so };
            let (wd, bd) = (rnd(k * k * ci), rnd(ci));
            let want_dw = naive(&x, si, sd, &wd, &bd, k, stride, (ph, pw), true);
            let kd = Kernel {
                w: wd.clone(),
                b: bd.clone(),
                k,
                stride,
                pad: (ph, pw),
            };
            let mut got_dw = vec![0f32; sd.len()];
            kernels::dwconv(&x, si, sd, &kd, &mut got_dw);
            for (g, e) in got.iter().zip(&want).chain(got_dw.iter().zip(&want_dw)) {
                assert!((g - e).abs() < 1e-5, "{h}x{w} k{k} s{stride}: {g} vs {e}");
            }
            assert_eq!((got.len(), got_dw.len()), (want.len(), want_dw.len()));
        }
    }

    #[test]
    fn garbage_is_refused() {
        assert!(Graph::parse(b"").is_err());
        assert!(Graph::parse(b"FCNET001\xff\xff\xff\x7f{}").is_err());
        let mut f = b"FCNET001".to_vec();
        let h = br#"{"input":0,"outputs":[1],"tensors":[{"shape":[1,4,4,1]},{"shape":[1,4,4,1]}],"ops":[{"op":"prelu","inputs":[0,5],"output":1}]}"#;
        f.extend((h.len() as u32).to_le_bytes());
        f.extend(h);
        let e = Graph::parse(&f).unwrap_err().to_string();
        assert!(e.contains("out of range"), "{e}");
    }
}
