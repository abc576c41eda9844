//! A small NHWC float32 interpreter for the `.fcnet` graphs `tools/face_landmark_to_fcnet.py`
//! writes: the six operator kinds of MediaPipe's face-mesh regressor (conv, depthwise conv,
//! PReLU, add, max pool, channel pad), batch 1. Everything in the file is checked on load
//! (sizes, offsets, every operator's shapes), so running a loaded graph cannot go out of
//! bounds.

use anyhow::{bail, ensure, Context, Result};
use serde::Deserialize;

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
    fn len(&self) -> usize {
        self.h * self.w * self.c
    }
}

#[derive(Clone, Debug)]
enum Op {
    /// Weights stored [ky][kx][in][out] (transposed from TFLite's [out][ky][kx][in] so the
    /// innermost loop runs over contiguous output channels).
    Conv {
        x: usize,
        w: Vec<f32>,
        b: Vec<f32>,
        k: usize,
        stride: usize,
        pad: (usize, usize),
        out: usize,
    },
    /// Weights [ky][kx][c].
    DwConv {
        x: usize,
        w: Vec<f32>,
        b: Vec<f32>,
        k: usize,
        stride: usize,
        pad: (usize, usize),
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

/// A loaded graph.
#[derive(Clone, Debug)]
pub struct Graph {
    ops: Vec<Op>,
    shapes: Vec<Shape>,
    input: usize,
    outputs: Vec<usize>,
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
        ensure!(
            bytes.len() >= 12 && &bytes[..8] == MAGIC,
            "not a facecall network (.fcnet): bad magic"
        );
        let n = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
        ensure!(
            n <= MAX_HEADER && 12 + n <= bytes.len(),
            "network header of {n} bytes does not fit the file"
        );
        let header: Header =
            serde_json::from_slice(&bytes[12..12 + n]).context("network header")?;
        let blob = &bytes[12 + n..];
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
                    let [o, kh, kw, i] = wt.shape[..] else {
                        bail!("weights of rank {}", wt.shape.len())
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
                                        t[((ky * k + kx) * i + ic) * o + oc] =
                                            w[((oc * k + ky) * k + kx) * i + ic];
                                    }
                                }
                            }
                        }
                        let op = Op::Conv {
                            x,
                            w: t,
                            b,
                            k,
                            stride: d.stride,
                            pad: (ph, pw),
                            out: d.output,
                        };
                        (op, Shape { h: oh, w: ow, c: o })
                    } else {
                        ensure!(
                            o == 1 && i as usize == s.c && w.len() == k * k * s.c && b.len() == s.c,
                            "depthwise conv shapes"
                        );
                        let op = Op::DwConv {
                            x,
                            w,
                            b,
                            k,
                            stride: d.stride,
                            pad: (ph, pw),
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
        let mut out = Vec::new();
        for &o in &header.outputs {
            ensure!(
                shapes.get(o).copied().flatten().is_some(),
                "output tensor {o} is never computed"
            );
            out.push(o);
        }
        let shapes = shapes
            .into_iter()
            .map(|s| s.unwrap_or(Shape { h: 0, w: 0, c: 0 }))
            .collect();
        Ok(Graph {
            ops,
            shapes,
            input,
            outputs: out,
        })
    }

    pub fn input_shape(&self) -> Shape {
        self.shapes[self.input]
    }

    /// Runs the graph on an NHWC input of `input_shape()`; returns the outputs in file order.
    pub fn run(&self, input: &[f32]) -> Result<Vec<Vec<f32>>> {
        ensure!(
            input.len() == self.input_shape().len(),
            "network input has {} values, expected {}",
            input.len(),
            self.input_shape().len()
        );
        let mut vals: Vec<Vec<f32>> = vec![Vec::new(); self.shapes.len()];
        vals[self.input] = input.to_vec();
        for op in &self.ops {
            let (out, v) = match op {
                Op::Conv {
                    x,
                    w,
                    b,
                    k,
                    stride,
                    pad,
                    out,
                } => (
                    *out,
                    conv(
                        &vals[*x],
                        self.shapes[*x],
                        self.shapes[*out],
                        w,
                        b,
                        *k,
                        *stride,
                        *pad,
                    ),
                ),
                Op::DwConv {
                    x,
                    w,
                    b,
                    k,
                    stride,
                    pad,
                    out,
                } => (
                    *out,
                    dwconv(
                        &vals[*x],
                        self.shapes[*x],
                        self.shapes[*out],
                        w,
                        b,
                        *k,
                        *stride,
                        *pad,
                    ),
                ),
                Op::Prelu { x, alpha, out } => {
                    let c = alpha.len();
                    let v = vals[*x]
                        .iter()
                        .enumerate()
                        .map(|(i, &v)| if v >= 0.0 { v } else { alpha[i % c] * v })
                        .collect();
                    (*out, v)
                }
                Op::Add { a, b, out } => {
                    let v = vals[*a].iter().zip(&vals[*b]).map(|(p, q)| p + q).collect();
                    (*out, v)
                }
                Op::MaxPool { x, k, stride, out } => (
                    *out,
                    maxpool(&vals[*x], self.shapes[*x], self.shapes[*out], *k, *stride),
                ),
                Op::PadChannels { x, before, out } => {
                    let (si, so) = (self.shapes[*x], self.shapes[*out]);
                    let mut v = vec![0f32; so.len()];
                    for (p, src) in vals[*x].chunks_exact(si.c).enumerate() {
                        v[p * so.c + before..p * so.c + before + si.c].copy_from_slice(src);
                    }
                    (*out, v)
                }
            };
            vals[out] = v;
        }
        Ok(self
            .outputs
            .iter()
            .map(|&o| std::mem::take(&mut vals[o]))
            .collect())
    }
}

/// Input pixel for output position `o`, kernel tap `t`: None in the zero padding.
#[inline]
fn tap(o: usize, t: usize, stride: usize, pad: usize, n: usize) -> Option<usize> {
    (o * stride + t).checked_sub(pad).filter(|&i| i < n)
}

/// The loop both convolutions share: each output pixel starts at the bias, then `mac` adds
/// every in-bounds kernel tap (the input pixel, the tap's `per_tap` weights).
#[allow(clippy::too_many_arguments)]
fn convolve(
    x: &[f32],
    si: Shape,
    so: Shape,
    w: &[f32],
    b: &[f32],
    k: usize,
    stride: usize,
    pad: (usize, usize),
    per_tap: usize,
    mac: impl Fn(&mut [f32], &[f32], &[f32]),
) -> Vec<f32> {
    let mut y = vec![0f32; so.len()];
    for oy in 0..so.h {
        for ox in 0..so.w {
            let acc = &mut y[(oy * so.w + ox) * so.c..][..so.c];
            acc.copy_from_slice(b);
            for ky in 0..k {
                let Some(iy) = tap(oy, ky, stride, pad.0, si.h) else {
                    continue;
                };
                for kx in 0..k {
                    let Some(ix) = tap(ox, kx, stride, pad.1, si.w) else {
                        continue;
                    };
                    let px = &x[(iy * si.w + ix) * si.c..][..si.c];
                    mac(acc, px, &w[(ky * k + kx) * per_tap..][..per_tap]);
                }
            }
        }
    }
    y
}

#[allow(clippy::too_many_arguments)]
fn conv(
    x: &[f32],
    si: Shape,
    so: Shape,
    w: &[f32],
    b: &[f32],
    k: usize,
    stride: usize,
    pad: (usize, usize),
) -> Vec<f32> {
    let n = so.c;
    convolve(x, si, so, w, b, k, stride, pad, si.c * n, |acc, px, wk| {
        for (&v, row) in px.iter().zip(wk.chunks_exact(n)) {
            for (a, &wv) in acc.iter_mut().zip(row) {
                *a += v * wv;
            }
        }
    })
}

#[allow(clippy::too_many_arguments)]
fn dwconv(
    x: &[f32],
    si: Shape,
    so: Shape,
    w: &[f32],
    b: &[f32],
    k: usize,
    stride: usize,
    pad: (usize, usize),
) -> Vec<f32> {
    convolve(x, si, so, w, b, k, stride, pad, si.c, |acc, px, wk| {
        for ((a, &v), &wv) in acc.iter_mut().zip(px).zip(wk) {
            *a += v * wv;
        }
    })
}

fn maxpool(x: &[f32], si: Shape, so: Shape, k: usize, stride: usize) -> Vec<f32> {
    let c = si.c;
    let mut y = vec![f32::NEG_INFINITY; so.len()];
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
    y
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
