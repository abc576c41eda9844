//! The novelty layer (not in the thesis): what the model's synthesis does not explain (a hand,
//! glasses taken off, an expression the bases never saw, hair past the head region, the
//! shoulders, the room when the camera moves) sent as 16×16 blocks of the frame, anywhere in
//! it. A block is predicted from what the receiver draws: this frame's synthesis, or the
//! picture it showed for the frame before (a block that has not changed since costs a few bits
//! to keep); its change against that goes through the area residuals' DCT, quantizer and codes
//! (`codec::residual`) as an eq. 5.6 vector of the block (Y, then U and V at half size).
//!
//! Why: the thesis's model explains a frontal face and its areas of interest; whatever else a
//! camera sees was frozen in the reference or warped wrongly, and more bits bought nothing.
//!
//! A block sent holds its picture in the frames after (moved with the face) until a frame
//! sends it again or releases it to the synthesis: holding costs no bits. That makes a frame
//! depend on the one before. Over a link that loses frames the receiver holds what it did
//! show, and the refresh bounds how long a difference can last: one row of blocks a frame goes
//! back to the synthesis and may not predict from the shown picture, so each row is fresh
//! again every `rows` frames.

use anyhow::{bail, Result};
use image::RgbaImage;

use super::bits::{BitReader, BitWriter};
use super::residual::{self, Residual, Size};
use crate::gpu::cpu::texture::{rgb_to_yuv, yuv_to_rgb};

/// Side of a block, pixels.
pub const BLOCK: u32 = 16;
/// The pixels a sample of a block's vector stands for: errors in the frame's units, as the
/// areas' (`Placement::pixels` over `dim`).
const WEIGHT: f64 = 2.0 / 3.0;
/// How much more an error on the face counts than one elsewhere: a call is about the face
/// (a hand over it, an expression the bases lack), as regions of interest in conferencing
/// coders are; the areas' textures, all on the face, count this much too.
pub const FACE_EMPHASIS: f64 = 3.0;
/// Bits a block's place is reckoned at while choosing (its gap to the one before, Exp-Golomb).
const PLACE_BITS: f64 = 3.0;
/// The quantizer steps a block is tried at (every other one of `residual::STEPS`, times
/// `STEP_SCALE`: the options are reckoned every frame, and a step between two chosen ones buys
/// little).
const STEPS: [u8; 4] = [1, 3, 5, 7];
/// Mean squared difference per vector sample below which a block is not looked at (about one
/// grey level and a half).
const QUIET: f64 = 2.0;
/// A block's levels are at this many times the areas' steps (`residual::STEPS`: 5 to 56 grey
/// levels of an orthonormal coefficient, the tried ones 7, 14, 28 and 56). A block is new
/// content, a hand or the shirt, where the areas' finest steps buy detail a few bits a frame
/// cannot pay for: at 4 kbit/s the coarse steps let more blocks go (franck's 30 s, face SSIM
/// 0.8985 -> 0.9042, franck_360x288 0.8832 -> 0.8911, cap12 0.9588 -> 0.9621; the hand clip
/// 0.8464 -> 0.8443); at 16 kbit/s it is all the same (within 0.0007).
const STEP_SCALE: f32 = 2.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Base {
    /// This frame's synthesis (the model, its textures).
    Synthesis,
    /// The picture the receiver showed for the frame before, moved by the mesh's motion since
    /// (`Decoder::moved`; where nothing moves, that picture as it was).
    Shown,
}

/// One block of a frame: its index in the grid, what predicts it, and the change against that
/// (none: kept as the shown picture has it, which only `Base::Shown` may be).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Block {
    pub index: u32,
    pub base: Base,
    pub residual: Option<Residual>,
}

/// The frame's blocks: columns and rows of `BLOCK`, the last ones narrower where the frame
/// is not a multiple (even sizes, so chroma halves; an odd frame's last column of pixels is
/// synthesis only).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Grid {
    width: u32,
    height: u32,
    cols: u32,
    rows: u32,
    even: [u32; 2],
    /// Residual scans by block size.
    scans: Vec<(Size, Vec<u32>)>,
}

impl Grid {
    pub fn new(width: u32, height: u32) -> Grid {
        let even = [width & !1, height & !1];
        let cols = even[0].div_ceil(BLOCK);
        let rows = even[1].div_ceil(BLOCK);
        let mut g = Grid {
            width,
            height,
            cols,
            rows,
            even,
            scans: Vec::new(),
        };
        for b in 0..g.len() as u32 {
            let s = g.size(b);
            if !g.scans.iter().any(|(t, _)| *t == s) {
                g.scans.push((s, residual::scan(s)));
            }
        }
        g
    }

    pub fn len(&self) -> usize {
        (self.cols * self.rows) as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn rows(&self) -> u32 {
        self.rows
    }

    pub fn row(&self, b: u32) -> u32 {
        b / self.cols.max(1)
    }

    /// Left, top of block `b`.
    pub fn origin(&self, b: u32) -> [u32; 2] {
        [(b % self.cols) * BLOCK, (b / self.cols) * BLOCK]
    }

    /// The share of block `b` inside `rect` (x0, y0, x1, y1).
    fn inside(&self, b: u32, rect: Option<[f32; 4]>) -> f64 {
        let Some([x0, y0, x1, y1]) = rect else {
            return 0.0;
        };
        let [bx, by] = self.origin(b).map(|v| v as f32);
        let s = BLOCK as f32;
        let w = (x1.min(bx + s) - x0.max(bx)).max(0.0);
        let h = (y1.min(by + s) - y0.max(by)).max(0.0);
        (w * h / (s * s)) as f64
    }

    pub fn size(&self, b: u32) -> Size {
        let [x, y] = self.origin(b);
        [BLOCK.min(self.even[0] - x), BLOCK.min(self.even[1] - y)]
    }

    pub fn scan(&self, size: Size) -> &[u32] {
        self.scans
            .iter()
            .find(|(s, _)| *s == size)
            .map_or(&[], |(_, v)| v.as_slice())
    }

    /// Block `b`'s eq. 5.6 vector in an RGBA image of the grid's frame.
    pub fn vector(&self, rgba: &[u8], b: u32) -> Vec<f32> {
        let ([x0, y0], [w, h]) = (self.origin(b), self.size(b));
        let n = (w * h) as usize;
        let mut out = vec![0f32; n + n / 2];
        let (cw, q) = ((w / 2) as usize, n / 4);
        for j in 0..h {
            for i in 0..w {
                let o = (((y0 + j) * self.width + x0 + i) * 4) as usize;
                let [y, u, v] = rgb_to_yuv(rgba[o] as f32, rgba[o + 1] as f32, rgba[o + 2] as f32);
                out[(j * w + i) as usize] = y;
                let c = (j / 2) as usize * cw + (i / 2) as usize;
                out[n + c] += 0.25 * u;
                out[n + q + c] += 0.25 * v;
            }
        }
        out
    }

    /// The pixels of the blocks `blocks` marks, as a row-major mask of the frame.
    pub fn mask(&self, blocks: &[bool]) -> Vec<bool> {
        let mut m = vec![false; (self.width * self.height) as usize];
        for (b, _) in blocks.iter().enumerate().filter(|(_, on)| **on) {
            let ([x0, y0], [w, bh]) = (self.origin(b as u32), self.size(b as u32));
            for y in y0..y0 + bh {
                let o = (y * self.width + x0) as usize;
                m[o..o + w as usize].iter_mut().for_each(|v| *v = true);
            }
        }
        m
    }

    /// The squared error of `img` against `frame` over every block, in the options' units.
    pub fn error(&self, frame: &[u8], img: &[u8]) -> f64 {
        (0..self.len() as u32)
            .map(|b| {
                let (x, y) = (self.vector(frame, b), self.vector(img, b));
                x.iter()
                    .zip(&y)
                    .map(|(p, q)| ((p - q) as f64).powi(2))
                    .sum::<f64>()
            })
            .sum::<f64>()
            * WEIGHT
    }

    /// Writes an eq. 5.6 vector into block `b` of an RGBA image.
    fn paint(&self, rgba: &mut [u8], b: u32, x: &[f32]) {
        let ([x0, y0], [w, h]) = (self.origin(b), self.size(b));
        let n = (w * h) as usize;
        let (cw, q) = ((w / 2) as usize, n / 4);
        for j in 0..h {
            for i in 0..w {
                let c = (j / 2) as usize * cw + (i / 2) as usize;
                let rgb = yuv_to_rgb(x[(j * w + i) as usize], x[n + c], x[n + q + c]);
                let o = (((y0 + j) * self.width + x0 + i) * 4) as usize;
                for (d, v) in rgba[o..o + 3].iter_mut().zip(rgb) {
                    *d = v.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }

    fn copy(&self, to: &mut [u8], from: &[u8], b: u32) {
        let ([x0, y0], [w, h]) = (self.origin(b), self.size(b));
        for j in y0..y0 + h {
            let o = ((j * self.width + x0) * 4) as usize;
            let e = o + (w * 4) as usize;
            to[o..e].copy_from_slice(&from[o..e]);
        }
    }

    /// The blocks that hold their own picture after a frame's fields: those sent or kept
    /// now, and those held before that the frame neither released nor refreshed.
    pub fn hold(&self, held: &[bool], n: &Novelty) -> Vec<bool> {
        let mut out: Vec<bool> = (0..self.len())
            .map(|b| held.get(b).copied().unwrap_or(false) && n.refresh != Some(self.row(b as u32)))
            .collect();
        for blk in &n.blocks {
            if let Some(h) = out.get_mut(blk.index as usize) {
                *h = !(blk.base == Base::Synthesis && blk.residual.is_none());
            }
        }
        out
    }

    /// What the receiver shows: the synthesis; over it each block sent, from its base and
    /// change, and each block `held` (`hold`'s) as `shown` has it.
    pub fn composite(
        &self,
        synthesis: &RgbaImage,
        shown: &RgbaImage,
        blocks: &[Block],
        held: &[bool],
    ) -> RgbaImage {
        let mut out = synthesis.clone();
        if shown.dimensions() != synthesis.dimensions() {
            return out;
        }
        let mut sent = vec![false; self.len()];
        for blk in blocks {
            let b = blk.index;
            if b as usize >= self.len() {
                continue;
            }
            sent[b as usize] = true;
            let base = match blk.base {
                Base::Synthesis => synthesis.as_raw(),
                Base::Shown => shown.as_raw(),
            };
            match &blk.residual {
                None => self.copy(&mut out, base, b),
                Some(r) => {
                    let size = self.size(b);
                    let mut x = self.vector(base, b);
                    let mut c = residual::dequantize(r, self.scan(size), x.len());
                    c.iter_mut().for_each(|v| *v *= STEP_SCALE);
                    let d = residual::inverse(size, &c);
                    for (v, d) in x.iter_mut().zip(d) {
                        *v += d;
                    }
                    self.paint(&mut out, b, &x);
                }
            }
        }
        for (b, _) in held
            .iter()
            .enumerate()
            .filter(|(b, h)| **h && !sent.get(*b).copied().unwrap_or(true))
        {
            self.copy(&mut out, shown.as_raw(), b as u32);
        }
        out
    }

    /// Every block's options for the rate control, from the camera's frame, this frame's
    /// synthesis and the shown picture moved (`Base::Shown`):
    /// (bits, squared error removed against the synthesis alone, the block), the first sending
    /// nothing (which keeps a held block and leaves the others to the synthesis). A held block
    /// may be refined against the shown picture or released, another kept from it; any block
    /// may be sent against the synthesis or the shown picture. `refresh`: the row whose blocks
    /// go back to the synthesis and may not predict from the shown picture. `face`: the
    /// face's box in the frame (x0, y0, x1, y1), whose blocks' errors count
    /// [`FACE_EMPHASIS`] times.
    pub fn options(
        &self,
        frame: &[u8],
        synthesis: &[u8],
        shown: &[u8],
        held: &[bool],
        refresh: Option<u32>,
        face: Option<[f32; 4]>,
    ) -> Vec<Vec<(f64, f64, Option<Block>)>> {
        (0..self.len() as u32)
            .map(|b| {
                let weight = WEIGHT * (1.0 + (FACE_EMPHASIS - 1.0) * self.inside(b, face));
                let may_keep = refresh != Some(self.row(b));
                let held = may_keep && held.get(b as usize).copied().unwrap_or(false);
                let x = self.vector(frame, b);
                let s = self.vector(synthesis, b);
                let dim = x.len() as f64;
                let err = |v: &[f32]| -> f64 {
                    v.iter()
                        .zip(&x)
                        .map(|(p, q)| ((p - q) as f64).powi(2))
                        .sum()
                };
                let e_synth = err(&s);
                let keep = may_keep.then(|| self.vector(shown, b));
                let e_shown = keep.as_ref().map(|p| err(p));
                let block = |base, residual| {
                    Some(Block {
                        index: b,
                        base,
                        residual,
                    })
                };
                let mut opts = Vec::new();
                match e_shown {
                    Some(e) if held => {
                        opts.push((0.0, weight * (e_synth - e), None));
                        opts.push((PLACE_BITS + 2.0, 0.0, block(Base::Synthesis, None)));
                    }
                    _ => opts.push((0.0, 0.0, None)),
                }
                if !held && e_synth.min(e_shown.unwrap_or(f64::INFINITY)) < QUIET * dim {
                    return opts;
                }
                if let (Some(e), false) = (e_shown, held) {
                    if e < e_synth {
                        opts.push((
                            PLACE_BITS + 2.0,
                            weight * (e_synth - e),
                            block(Base::Shown, None),
                        ));
                    }
                }
                let size = self.size(b);
                let scan = self.scan(size);
                // The shown picture predicts only where it is the closer of the two.
                let shown_closer = e_shown.is_some_and(|e| e < e_synth);
                let bases = [
                    (Base::Synthesis, Some(&s)),
                    (Base::Shown, keep.as_ref().filter(|_| shown_closer)),
                ];
                for (base, p) in bases {
                    let Some(p) = p else { continue };
                    let d: Vec<f32> = x.iter().zip(p.iter()).map(|(x, p)| x - p).collect();
                    let mut c = residual::forward(size, &d);
                    c.iter_mut().for_each(|v| *v /= STEP_SCALE);
                    let total: f64 = c.iter().map(|v| (*v as f64).powi(2)).sum();
                    for &step in &STEPS {
                        let q = residual::quantize(&c, scan, step);
                        if q.coeffs.is_empty() {
                            continue;
                        }
                        let left =
                            residual::error(&q, &c, scan, total) * (STEP_SCALE as f64).powi(2);
                        opts.push((
                            PLACE_BITS + 2.0 + residual::bits(&q) as f64,
                            weight * (e_synth - left),
                            block(base, Some(q)),
                        ));
                    }
                }
                opts
            })
            .collect()
    }

    /// Errors unless `n` is what `read` could return.
    pub fn check(&self, n: &Novelty) -> Result<()> {
        if n.refresh.is_some_and(|r| r >= self.rows) {
            bail!("refresh of row {:?} in a grid of {}", n.refresh, self.rows);
        }
        let mut next = 0u64;
        for blk in &n.blocks {
            if (blk.index as u64) < next || blk.index as usize >= self.len() {
                bail!("novelty block {} out of order or past the grid", blk.index);
            }
            if let Some(r) = &blk.residual {
                residual::check(r, residual::dim(self.size(blk.index)))?;
            }
            next = blk.index as u64 + 1;
        }
        Ok(())
    }

    /// The layer's fields: the refresh row (a flag, then its number), the blocks' count, then
    /// each one's gap to the one before, whether it carries a residual, its base (without a
    /// residual: kept as shown, or released to the synthesis), its residual.
    pub fn write(&self, w: &mut BitWriter, n: &Novelty) -> Result<()> {
        self.check(n)?;
        w.put_bool(n.refresh.is_some());
        if let Some(r) = n.refresh {
            w.put_ue(r, 0);
        }
        w.put_ue(n.blocks.len() as u32, 0);
        let mut next = 0;
        for blk in &n.blocks {
            w.put_ue(blk.index - next, 0);
            next = blk.index + 1;
            w.put_bool(blk.residual.is_some());
            w.put_bool(blk.base == Base::Shown);
            if let Some(r) = &blk.residual {
                residual::write(w, r);
            }
        }
        Ok(())
    }

    pub fn read(&self, r: &mut BitReader) -> Result<Novelty> {
        let refresh = if r.get_bool()? {
            let row = r.get_ue(0)?;
            if row >= self.rows {
                bail!("refresh of row {row} in a grid of {}", self.rows);
            }
            Some(row)
        } else {
            None
        };
        let count = r.get_ue(0)? as usize;
        if count > self.len() {
            bail!("{count} novelty blocks in a grid of {}", self.len());
        }
        let mut blocks = Vec::with_capacity(count);
        let mut next = 0u64;
        for _ in 0..count {
            let index = next + r.get_ue(0)? as u64;
            if index >= self.len() as u64 {
                bail!("novelty block {index} past the grid's {}", self.len());
            }
            next = index + 1;
            let index = index as u32;
            let coded = r.get_bool()?;
            let base = if r.get_bool()? {
                Base::Shown
            } else {
                Base::Synthesis
            };
            let residual = if coded {
                Some(residual::read(r, residual::dim(self.size(index)))?)
            } else {
                None
            };
            blocks.push(Block {
                index,
                base,
                residual,
            });
        }
        Ok(Novelty { refresh, blocks })
    }
}

/// A frame's novelty fields.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Novelty {
    /// The row whose held blocks go back to the synthesis before the blocks apply (over a
    /// lossy link, one a frame in turn).
    pub refresh: Option<u32>,
    pub blocks: Vec<Block>,
}

impl Novelty {
    pub fn is_empty(&self) -> bool {
        self.refresh.is_none() && self.blocks.is_empty()
    }

    /// Whether a block predicts from the shown picture, sent or held.
    pub fn uses_shown(&self, held: &[bool]) -> bool {
        held.iter().any(|h| *h) || self.blocks.iter().any(|b| b.base == Base::Shown)
    }
}

type Options = [Vec<(f64, f64, Option<Block>)>];

fn allocate(options: &Options, room: f64) -> (Vec<usize>, f64) {
    let mut chosen = vec![0usize; options.len()];
    // One bit of the count is there with no block.
    let (_, lowest) = super::allocate::greedy(options, &mut chosen, room - 1.0, |_| true, 0.0);
    (chosen, lowest)
}

/// The blocks the rate control takes from `options` within `room` bits.
pub fn choose(options: Vec<Vec<(f64, f64, Option<Block>)>>, room: f64) -> Vec<Block> {
    let (chosen, _) = allocate(&options, room);
    options
        .into_iter()
        .zip(chosen)
        .filter_map(|(mut o, c)| o.swap_remove(c).2)
        .collect()
}

/// The lowest error a bit the blocks would be bought at with `room` bits to themselves (0
/// when none is worth a bit: nothing holds other layers back).
pub fn margin(options: &Options, room: f64) -> f64 {
    let (_, lowest) = allocate(options, room);
    if lowest.is_finite() {
        lowest
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> RgbaImage {
        RgbaImage::from_fn(w, h, |x, y| {
            let [r, g, b] = f(x, y);
            image::Rgba([r, g, b, 255])
        })
    }

    fn mean_abs(a: &RgbaImage, b: &RgbaImage, x0: u32, y0: u32, x1: u32, y1: u32) -> f64 {
        let mut s = 0.0;
        for y in y0..y1 {
            for x in x0..x1 {
                let (p, q) = (a.get_pixel(x, y), b.get_pixel(x, y));
                s += (0..3)
                    .map(|c| (p[c] as f64 - q[c] as f64).abs())
                    .sum::<f64>();
            }
        }
        s / (3 * (x1 - x0) * (y1 - y0)) as f64
    }

    #[test]
    fn with_room_for_one_block_the_one_on_the_face_goes() {
        // The same change in block 0 (outside the face) and block 2 (inside its box).
        let (w, h) = (64, 16);
        let grid = Grid::new(w, h);
        let synth = image(w, h, |_, _| [100, 100, 100]);
        let frame = image(w, h, |x, _| {
            if x < 16 || (32..48).contains(&x) {
                [160, 120, 100]
            } else {
                [100, 100, 100]
            }
        });
        let none = vec![false; grid.len()];
        let options = |face| {
            grid.options(
                frame.as_raw(),
                synth.as_raw(),
                synth.as_raw(),
                &none,
                None,
                face,
            )
        };
        // Room for the cheapest option of one block.
        let one = options(None)[0]
            .iter()
            .map(|o| o.0)
            .filter(|&c| c > 0.0)
            .fold(f64::MAX, f64::min)
            + 1.0;
        let chosen =
            |face| -> Vec<u32> { choose(options(face), one).iter().map(|b| b.index).collect() };
        assert_eq!(chosen(Some([30.0, 0.0, 50.0, 16.0])), vec![2]);
        // With no face box both are worth the same: one of them goes.
        assert_eq!(chosen(None).len(), 1);
    }

    #[test]
    fn a_blocks_error_as_reckoned_is_the_error_the_receiver_draws() {
        // A textured change (skin with stripes over a grey room): each option's error removed,
        // as the encoder reckons it, against what compositing its block leaves.
        let (w, h) = (16, 16);
        let grid = Grid::new(w, h);
        let synth = image(w, h, |_, _| [90, 100, 110]);
        let frame = image(w, h, |x, y| {
            let t = ((x * 7 + y * 3) % 11) as u8 * 6;
            [150 + t, 110 + t / 2, 90]
        });
        let err = |img: &RgbaImage| -> f64 {
            let (x, p) = (grid.vector(frame.as_raw(), 0), grid.vector(img.as_raw(), 0));
            x.iter()
                .zip(&p)
                .map(|(a, b)| ((a - b) as f64).powi(2))
                .sum()
        };
        let e_synth = err(&synth);
        let options = grid.options(
            frame.as_raw(),
            synth.as_raw(),
            synth.as_raw(),
            &[false],
            None,
            None,
        );
        let mut steps = Vec::new();
        for (bits, gain, block) in &options[0] {
            let Some(block) = block.clone().filter(|b| b.residual.is_some()) else {
                continue;
            };
            steps.extend(block.residual.as_ref().map(|r| r.step));
            let drawn = err(&grid.composite(&synth, &synth, &[block], &[false]));
            let reckoned = e_synth - gain / WEIGHT;
            // Pixels are rounded to bytes and chroma to its half size on the way.
            assert!(
                (drawn - reckoned).abs() < 0.05 * e_synth + 2.0 * 384.0,
                "{bits} bits: reckoned {reckoned:.0}, drawn {drawn:.0} of {e_synth:.0}"
            );
        }
        // Every step is tried on a change this large, the coarsest too.
        assert_eq!(steps, STEPS.to_vec());
    }

    #[test]
    fn a_hand_the_synthesis_lacks_is_drawn_held_for_no_bits_and_refreshed_row_by_row() {
        // A 70×50 frame (edge blocks of 6 and 2): a grey room, and a skin-coloured hand the
        // synthesis does not have, over blocks 1, 2, 6, 7.
        let (w, h) = (70, 50);
        let grid = Grid::new(w, h);
        assert_eq!((grid.len(), grid.rows()), (5 * 4, 4));
        assert_eq!(grid.size(4), [6, 16]);
        assert_eq!(grid.size(19), [6, 2]);
        let synth = image(w, h, |x, y| [90 + (x % 7) as u8, 100, 110 + (y % 5) as u8]);
        let hand = |x: u32, y: u32| (20..44).contains(&x) && (6..30).contains(&y);
        let frame = image(w, h, |x, y| {
            if hand(x, y) {
                [205, 150 + (x % 3) as u8 * 4, 120]
            } else {
                [90 + (x % 7) as u8, 100, 110 + (y % 5) as u8]
            }
        });
        let before = mean_abs(&frame, &synth, 20, 6, 44, 30);
        let none = vec![false; grid.len()];
        let opts = grid.options(
            frame.as_raw(),
            synth.as_raw(),
            synth.as_raw(),
            &none,
            None,
            None,
        );
        assert!(margin(&opts, 4000.0) > 0.0);
        let n = Novelty {
            refresh: None,
            blocks: choose(opts, 4000.0),
        };
        // Only the blocks the hand touches are sent, against the synthesis.
        let idx: Vec<u32> = n.blocks.iter().map(|b| b.index).collect();
        assert_eq!(idx, vec![1, 2, 6, 7]);
        assert!(n.blocks.iter().all(|b| b.base == Base::Synthesis));
        let mut wr = BitWriter::new();
        grid.write(&mut wr, &n).unwrap();
        let bytes = wr.finish();
        assert_eq!(grid.read(&mut BitReader::new(&bytes)).unwrap(), n);
        let held = grid.hold(&none, &n);
        assert_eq!(held.iter().filter(|h| **h).count(), 4);
        let shown = grid.composite(&synth, &synth, &n.blocks, &held);
        let after = mean_abs(&frame, &shown, 20, 6, 44, 30);
        assert!(after < 0.15 * before, "hand error {before:.1} → {after:.1}");
        // Outside the blocks the synthesis is untouched.
        assert_eq!(mean_abs(&shown, &synth, 0, 32, w, h), 0.0);
        // Next frame the hand is still there: held, with no bits at all.
        let opts = grid.options(
            frame.as_raw(),
            synth.as_raw(),
            shown.as_raw(),
            &held,
            None,
            None,
        );
        let next = Novelty {
            refresh: None,
            blocks: choose(opts, 0.0),
        };
        assert!(next.blocks.is_empty());
        let mut wr = BitWriter::new();
        grid.write(&mut wr, &next).unwrap();
        assert_eq!(wr.len_bits(), 2);
        let held = grid.hold(&held, &next);
        let again = grid.composite(&synth, &shown, &next.blocks, &held);
        assert_eq!(mean_abs(&again, &shown, 0, 0, w, h), 0.0);
        // The hand goes: the held blocks are worse than the synthesis and are released.
        let opts = grid.options(
            synth.as_raw(),
            synth.as_raw(),
            again.as_raw(),
            &held,
            None,
            None,
        );
        let gone = Novelty {
            refresh: None,
            blocks: choose(opts, 100.0),
        };
        assert!(gone
            .blocks
            .iter()
            .all(|b| b.base == Base::Synthesis && b.residual.is_none()));
        assert!(grid.hold(&held, &gone).iter().all(|h| !h));
        // Under refresh the row's held blocks go back to the synthesis and are sent against
        // it again; the other row stays held for nothing.
        let opts = grid.options(
            frame.as_raw(),
            synth.as_raw(),
            shown.as_raw(),
            &held,
            Some(0),
            None,
        );
        let fresh = Novelty {
            refresh: Some(0),
            blocks: choose(opts, 4000.0),
        };
        let row0: Vec<&Block> = fresh
            .blocks
            .iter()
            .filter(|b| grid.row(b.index) == 0)
            .collect();
        assert_eq!(row0.iter().map(|b| b.index).collect::<Vec<_>>(), vec![1, 2]);
        assert!(row0
            .iter()
            .all(|b| b.base == Base::Synthesis && b.residual.is_some()));
        let held = grid.hold(&held, &fresh);
        assert_eq!(held.iter().filter(|h| **h).count(), 4);
    }

    #[test]
    fn hostile_block_fields_are_refused() {
        let grid = Grid::new(64, 32);
        let mut w = BitWriter::new();
        w.put_bool(false);
        w.put_ue(9, 0);
        assert!(grid.read(&mut BitReader::new(&w.finish())).is_err());
        let mut w = BitWriter::new();
        w.put_bool(false);
        w.put_ue(1, 0);
        w.put_ue(8, 0);
        assert!(grid.read(&mut BitReader::new(&w.finish())).is_err());
        let mut w = BitWriter::new();
        w.put_bool(true);
        w.put_ue(2, 0);
        assert!(grid.read(&mut BitReader::new(&w.finish())).is_err());
        let keep = Block {
            index: 3,
            base: Base::Shown,
            residual: None,
        };
        let twice = Novelty {
            refresh: None,
            blocks: vec![keep.clone(), keep],
        };
        assert!(grid.check(&twice).is_err());
        assert!(grid.write(&mut BitWriter::new(), &twice).is_err());
    }
}
