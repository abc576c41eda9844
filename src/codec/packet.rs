//! The two packets (DESIGN.md "Bitstream"): a setup, once, on the reliable path, and a frame
//! packet per frame, a datagram. Both start with one byte, version (high nibble) and kind (low
//! nibble), and end with a checksum; every count is checked against what is left before
//! anything is allocated.
//!
//! Frame packet: kind byte, sequence number (8 bits, wraps), the fields bit-packed (see
//! `FrameParams::write`), the low 16 bits of the CRC-32 of everything before it. Its motion
//! is whole, or (in a file, `FaceParams::from_last`) the change from the frame before's; its
//! held novelty blocks refer to the picture shown before it; nothing else refers to another
//! frame. A file stores the fields and a check byte only (`fcv`).
//!
//! Setup: kind byte, uncompressed length (u32), the zlib-deflated body, CRC-32 of everything
//! before it.

use std::io::Read;

use anyhow::{anyhow, bail, Result};

use super::bits::{BitReader, BitWriter};
use super::novelty::{Grid, Novelty};
use super::residual::{self, Residual};

pub const VERSION: u8 = 2;
pub const KIND_SETUP: u8 = 1;
pub const KIND_FRAME: u8 = 2;
/// Largest setup body a decoder inflates (a 4K reference frame and every basis fit many times).
pub const MAX_SETUP_BODY: usize = 64 << 20;
/// Largest frame packet (the datagram size of the link is far below).
pub const MAX_FRAME_PACKET: usize = 4096;

/// A bounded little-endian reader over a byte slice.
pub struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, pos: 0 }
    }
    pub fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }
    /// Errors unless `n` more bytes are there (check before allocating for them).
    pub fn need(&self, n: usize) -> Result<()> {
        if n > self.remaining() {
            bail!(
                "setup truncated: {n} bytes needed at {}, {} left",
                self.pos,
                self.remaining()
            );
        }
        Ok(())
    }
    pub fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        self.need(n)?;
        let s = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    pub fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    pub fn u16(&mut self) -> Result<u16> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    pub fn i16(&mut self) -> Result<i16> {
        Ok(self.u16()? as i16)
    }
    pub fn u32(&mut self) -> Result<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    pub fn f32(&mut self) -> Result<f32> {
        let v = f32::from_bits(self.u32()?);
        if !v.is_finite() {
            bail!("setup holds a non-finite number at {}", self.pos - 4);
        }
        Ok(v)
    }
}

/// Little-endian writing helpers for the setup body.
pub trait Put {
    fn u8(&mut self, v: u8);
    fn u16(&mut self, v: u16);
    fn u32(&mut self, v: u32);
    fn f32(&mut self, v: f32);
}

impl Put for Vec<u8> {
    fn u8(&mut self, v: u8) {
        self.push(v)
    }
    fn u16(&mut self, v: u16) {
        self.extend_from_slice(&v.to_le_bytes())
    }
    fn u32(&mut self, v: u32) {
        self.extend_from_slice(&v.to_le_bytes())
    }
    fn f32(&mut self, v: f32) {
        self.extend_from_slice(&v.to_le_bytes())
    }
}

fn kind_byte(kind: u8) -> u8 {
    (VERSION << 4) | kind
}

/// The kind of a packet after checking its version, or an error.
pub fn kind_of(packet: &[u8]) -> Result<u8> {
    let &b = packet.first().ok_or_else(|| anyhow!("empty packet"))?;
    if b >> 4 != VERSION {
        bail!("packet of bitstream version {} (this is {VERSION})", b >> 4);
    }
    match b & 15 {
        k @ (KIND_SETUP | KIND_FRAME) => Ok(k),
        k => bail!("unknown packet kind {k}"),
    }
}

/// A frame packet's bits without its kind byte, sequence number and checksum, for a transport
/// that authenticates every datagram and numbers them itself (QUIC), or a file that numbers
/// them by their place (`fcv`): four bytes a frame, which at 25 frames a second is 0.8
/// kbit/s. Checks the packet first.
pub fn frame_bits(packet: &[u8]) -> Result<&[u8]> {
    if kind_of(packet)? != KIND_FRAME || packet.len() < FRAME_OVERHEAD {
        bail!("not a frame packet");
    }
    let (data, crc) = packet.split_at(packet.len() - 2);
    if crc32fast::hash(data) as u16 != u16::from_le_bytes([crc[0], crc[1]]) {
        bail!("frame packet checksum mismatch");
    }
    Ok(&data[2..])
}

/// The frame packet `frame_bits` came from, given its sequence number.
pub fn frame_from_bits(seq: u8, bits: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(bits.len() + FRAME_OVERHEAD);
    out.push(kind_byte(KIND_FRAME));
    out.push(seq);
    out.extend_from_slice(bits);
    let crc = crc32fast::hash(&out) as u16;
    out.u16(crc);
    out
}

/// Wraps a setup body: deflate, length, CRC-32.
pub fn seal_setup(body: &[u8]) -> Vec<u8> {
    let mut out = vec![kind_byte(KIND_SETUP)];
    out.u32(body.len() as u32);
    let mut z = flate2::write::ZlibEncoder::new(out, flate2::Compression::best());
    // Writing into a Vec cannot fail.
    let _ = std::io::Write::write_all(&mut z, body);
    let mut out = z.finish().unwrap_or_default();
    let crc = crc32fast::hash(&out);
    out.u32(crc);
    out
}

/// The body of a setup packet, checked and inflated (bounded by `MAX_SETUP_BODY`).
pub fn open_setup(packet: &[u8]) -> Result<Vec<u8>> {
    if kind_of(packet)? != KIND_SETUP {
        bail!("expected a setup packet");
    }
    if packet.len() < 9 {
        bail!("setup packet truncated ({} bytes)", packet.len());
    }
    let (data, crc) = packet.split_at(packet.len() - 4);
    let want = u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]);
    if crc32fast::hash(data) != want {
        bail!("setup packet checksum mismatch");
    }
    let len = u32::from_le_bytes([data[1], data[2], data[3], data[4]]) as usize;
    if len > MAX_SETUP_BODY {
        bail!("setup body of {len} bytes (at most {MAX_SETUP_BODY})");
    }
    let mut body = Vec::with_capacity(len);
    flate2::read::ZlibDecoder::new(&data[5..])
        .take(len as u64 + 1)
        .read_to_end(&mut body)
        .map_err(|e| anyhow!("setup body does not inflate: {e}"))?;
    if body.len() != len {
        bail!("setup body is {} bytes, its header says {len}", body.len());
    }
    Ok(body)
}

/// What one frame packet carries (quantized values; `codec::motion` and `codec::texture` give
/// them meaning).
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct FrameParams {
    pub seq: u8,
    pub face: Option<FaceParams>,
    /// Blocks of the frame drawn over the synthesis (`codec::novelty`; streams whose setup
    /// has no novelty layer have none).
    pub novelty: Novelty,
}

#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct FaceParams {
    /// Translation x, y, log scale, roll, yaw, pitch, in the setup's steps.
    pub pose: [i32; super::motion::POSE],
    /// Deformation coefficients, in the setup's step.
    pub motion: Vec<i32>,
    /// Per area: what updates its texture, or None (the reference texture).
    pub textures: Vec<Option<TextureCode>>,
    /// `pose` and `motion` are their change from the frame before's (`relative_to`,
    /// `resolve`), coded at Exp-Golomb order 0: a head moves little in 40 ms, and on franck's
    /// 30 s the change costs 20.6 bits a frame where the values cost 54.3.
    pub from_last: bool,
}

/// A frame's coded motion: the pose and the deformation coefficients.
pub type Motion = ([i32; super::motion::POSE], Vec<i32>);

impl FaceParams {
    pub fn motion_of(&self) -> Motion {
        (self.pose, self.motion.clone())
    }

    /// The same frame with its motion coded as the change from `last`'s.
    pub fn relative_to(&self, last: &Motion) -> Result<FaceParams> {
        if last.1.len() != self.motion.len() || self.from_last {
            bail!("motion of another layout");
        }
        let mut f = self.clone();
        for (v, l) in f
            .pose
            .iter_mut()
            .chain(&mut f.motion)
            .zip(last.0.iter().chain(&last.1))
        {
            *v -= l;
        }
        f.from_last = true;
        Ok(f)
    }

    /// Motion coded as a change made whole again from the frame before's. `last`: the newest
    /// decoded motion, `frames` before this one (None when no frame with a face came before,
    /// which such a frame cannot be decoded without). Over frames lost between, the head is
    /// taken to have moved as it does now (up to three frames' worth).
    pub fn resolve(&mut self, last: Option<&Motion>, frames: u32) -> Result<()> {
        if !self.from_last {
            return Ok(());
        }
        let Some((pose, motion)) = last else {
            bail!("a frame's motion coded against a frame that did not arrive");
        };
        if motion.len() != self.motion.len() {
            bail!("motion of another layout");
        }
        let times = frames.clamp(1, 3) as i32;
        let values = self.pose.iter_mut().chain(&mut self.motion);
        for (v, l) in values.zip(pose.iter().chain(motion)) {
            *v = v.saturating_mul(times).saturating_add(*l);
        }
        self.from_last = false;
        Ok(())
    }
}

/// How one area's texture is sent.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TextureCode {
    /// The 5-bit levels of its first eigen-texture coefficients (§5.4).
    Eigen(Vec<u8>),
    /// Its change against the reference texture (`codec::residual`).
    Residual(Residual),
}

/// The shape of the fields, from the setup: Exp-Golomb orders of the pose and of each motion
/// coefficient, how many eigen coefficients each area may carry (0: no basis), and whether
/// residuals may be sent (then every area has a flag, and the length of its vector bounds them).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FrameLayout {
    pub pose_k: [u8; super::motion::POSE],
    pub motion_k: Vec<u8>,
    pub area_coeffs: Vec<u8>,
    pub residual: bool,
    pub area_dims: Vec<u32>,
    /// The frame's blocks, when the setup has the novelty layer.
    pub novelty: Option<Grid>,
    /// A progressive setup's generation: its parity is each frame's first bit.
    pub generation: Option<u8>,
}

impl FrameLayout {
    /// Whether area `a` has a flag in a frame packet.
    pub fn sendable(&self, a: usize) -> bool {
        self.residual || self.area_coeffs.get(a).is_some_and(|&n| n > 0)
    }

    /// The Exp-Golomb orders of a frame's pose then deformation coefficients: the setup's for
    /// values, 0 for their change from the frame before's.
    pub fn motion_orders(&self, from_last: bool) -> impl Iterator<Item = u32> + '_ {
        self.pose_k
            .iter()
            .chain(&self.motion_k)
            .map(move |&k| if from_last { 0 } else { k as u32 })
    }

    /// The bits a frame's motion and its flag take: `pose` and `motion` whole, or as their
    /// change from `last`'s.
    pub fn motion_bits(&self, pose: &[i32], motion: &[i32], last: Option<&Motion>) -> u32 {
        let values = pose.iter().chain(motion);
        let coded: Vec<i32> = match last {
            Some((lp, lm)) => values
                .zip(lp.iter().chain(lm))
                .map(|(v, l)| v - l)
                .collect(),
            None => values.copied().collect(),
        };
        1 + coded
            .iter()
            .zip(self.motion_orders(last.is_some()))
            .map(|(&v, k)| BitWriter::se_len(v, k))
            .sum::<u32>()
    }
}

/// The parity bit a frame of a progressive setup starts with (`Setup::generation`), read from
/// a whole frame packet; None for a packet too short to hold it.
pub fn generation_parity(packet: &[u8]) -> Option<bool> {
    (packet.len() > FRAME_OVERHEAD).then(|| packet[2] & 0x80 != 0)
}

/// Bytes of a frame packet around its bits: kind, sequence, checksum.
pub const FRAME_OVERHEAD: usize = 4;

impl FrameParams {
    pub fn write(&self, layout: &FrameLayout) -> Result<Vec<u8>> {
        let mut w = BitWriter::new();
        if let Some(g) = layout.generation {
            w.put_bool(g & 1 == 1);
        }
        w.put_bool(self.face.is_some());
        if let Some(f) = &self.face {
            if f.motion.len() != layout.motion_k.len()
                || f.textures.len() != layout.area_coeffs.len()
            {
                bail!("frame fields do not match the setup's layout");
            }
            w.put_bool(f.from_last);
            for (v, k) in f
                .pose
                .iter()
                .chain(&f.motion)
                .zip(layout.motion_orders(f.from_last))
            {
                w.put_se(*v, k);
            }
            if layout.residual && layout.area_dims.len() != layout.area_coeffs.len() {
                bail!("layout without the areas' sizes");
            }
            for (a, (t, &n)) in f.textures.iter().zip(&layout.area_coeffs).enumerate() {
                if !layout.sendable(a) {
                    if t.is_some() {
                        bail!("texture for an area the setup gives no basis");
                    }
                    continue;
                }
                w.put_bool(t.is_some());
                match t {
                    None => {}
                    Some(TextureCode::Eigen(levels)) => {
                        if n == 0 {
                            bail!("eigen texture for an area the setup gives no basis");
                        }
                        if layout.residual {
                            w.put_bool(false);
                        }
                        if levels.is_empty() || levels.len() > n as usize || levels.len() > 32 {
                            bail!("{} coefficients for an area of {n}", levels.len());
                        }
                        w.put(levels.len() as u32 - 1, 5);
                        for &l in levels {
                            w.put(l as u32 & 31, 5);
                        }
                    }
                    Some(TextureCode::Residual(r)) => {
                        if !layout.residual {
                            bail!("residual texture in a stream without residuals");
                        }
                        if n > 0 {
                            w.put_bool(true);
                        }
                        residual::check(r, layout.area_dims[a] as usize)?;
                        residual::write(&mut w, r);
                    }
                }
            }
        }
        match &layout.novelty {
            Some(grid) => grid.write(&mut w, &self.novelty)?,
            None if !self.novelty.is_empty() => {
                bail!("novelty blocks in a stream without the novelty layer")
            }
            None => {}
        }
        let mut out = vec![kind_byte(KIND_FRAME), self.seq];
        out.extend(w.finish());
        let crc = crc32fast::hash(&out) as u16;
        out.u16(crc);
        Ok(out)
    }

    pub fn read(packet: &[u8], layout: &FrameLayout) -> Result<FrameParams> {
        if kind_of(packet)? != KIND_FRAME {
            bail!("expected a frame packet");
        }
        if packet.len() < FRAME_OVERHEAD || packet.len() > MAX_FRAME_PACKET {
            bail!("frame packet of {} bytes", packet.len());
        }
        let (data, crc) = packet.split_at(packet.len() - 2);
        if crc32fast::hash(data) as u16 != u16::from_le_bytes([crc[0], crc[1]]) {
            bail!("frame packet checksum mismatch");
        }
        let seq = data[1];
        let mut r = BitReader::new(&data[2..]);
        if let Some(g) = layout.generation {
            if r.get_bool()? != (g & 1 == 1) {
                bail!("a frame of the other setup (generation {g} expected)");
            }
        }
        let face = if r.get_bool()? {
            let from_last = r.get_bool()?;
            let mut orders = layout.motion_orders(from_last);
            let mut pose = [0i32; super::motion::POSE];
            for (v, k) in pose.iter_mut().zip(orders.by_ref()) {
                *v = r.get_se(k)?;
            }
            let motion = orders
                .map(|k| r.get_se(k))
                .collect::<Result<Vec<i32>, _>>()?;
            if layout.residual && layout.area_dims.len() != layout.area_coeffs.len() {
                bail!("layout without the areas' sizes");
            }
            let mut textures = Vec::with_capacity(layout.area_coeffs.len());
            for (a, &n) in layout.area_coeffs.iter().enumerate() {
                if !layout.sendable(a) || !r.get_bool()? {
                    textures.push(None);
                    continue;
                }
                if layout.residual && (n == 0 || r.get_bool()?) {
                    let res = residual::read(&mut r, layout.area_dims[a] as usize)?;
                    textures.push(Some(TextureCode::Residual(res)));
                    continue;
                }
                let count = r.get(5)? as usize + 1;
                if count > n as usize {
                    bail!("{count} coefficients for an area of {n}");
                }
                let mut levels = Vec::with_capacity(count);
                for _ in 0..count {
                    levels.push(r.get(5)? as u8);
                }
                textures.push(Some(TextureCode::Eigen(levels)));
            }
            Some(FaceParams {
                pose,
                motion,
                textures,
                from_last,
            })
        } else {
            None
        };
        let novelty = match &layout.novelty {
            Some(grid) => grid.read(&mut r)?,
            None => Novelty::default(),
        };
        Ok(FrameParams { seq, face, novelty })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout() -> FrameLayout {
        FrameLayout {
            pose_k: [2, 2, 1, 1, 0, 3],
            motion_k: vec![3, 2, 0],
            area_coeffs: vec![25, 0, 12],
            residual: false,
            area_dims: vec![600, 150, 96],
            generation: None,
            novelty: None,
        }
    }

    #[test]
    fn residual_textures_round_trip_beside_eigen_ones() {
        let mut l = layout();
        let r = Residual {
            step: 3,
            coeffs: vec![(0, 4), (1, -1), (149, 2)],
        };
        let f = FrameParams {
            seq: 7,
            face: Some(FaceParams {
                pose: [0; super::super::motion::POSE],
                motion: vec![0, 1, -1],
                textures: vec![
                    Some(TextureCode::Eigen(vec![3])),
                    Some(TextureCode::Residual(r)),
                    Some(TextureCode::Residual(Residual {
                        step: 7,
                        coeffs: vec![(0, -4), (95, 3)],
                    })),
                ],
                from_last: false,
            }),
            novelty: Novelty::default(),
        };
        // Without residuals in the setup they are refused, and the area without a basis has
        // no flag.
        assert!(f.write(&l).is_err());
        l.residual = true;
        let bytes = f.write(&l).unwrap();
        assert_eq!(FrameParams::read(&bytes, &l).unwrap(), f);
        // A level past the area's vector is refused on both sides.
        let mut bad = f.clone();
        if let Some(face) = &mut bad.face {
            face.textures[2] = Some(TextureCode::Residual(Residual {
                step: 0,
                coeffs: vec![(96, 1)],
            }));
        }
        assert!(bad.write(&l).is_err());
        let mut small = l.clone();
        small.area_dims[1] = 100;
        assert!(FrameParams::read(&bytes, &small).is_err());
    }

    #[test]
    fn frame_packets_round_trip_and_reject_damage() {
        let f = FrameParams {
            seq: 200,
            face: Some(FaceParams {
                pose: [-40, 3, 0, -1, 7, 0],
                motion: vec![17, -2, 0],
                textures: vec![Some(TextureCode::Eigen(vec![16, 31, 0])), None, None],
                from_last: false,
            }),
            novelty: Novelty::default(),
        };
        let bytes = f.write(&layout()).unwrap();
        assert_eq!(FrameParams::read(&bytes, &layout()).unwrap(), f);
        for i in 0..bytes.len() {
            let mut bad = bytes.clone();
            bad[i] ^= 0x10;
            assert!(
                FrameParams::read(&bad, &layout()).is_err(),
                "flip in byte {i}"
            );
        }
        assert!(FrameParams::read(&bytes[..bytes.len() - 1], &layout()).is_err());
        let none = FrameParams {
            seq: 1,
            ..Default::default()
        };
        let b = none.write(&layout()).unwrap();
        assert_eq!(b.len(), FRAME_OVERHEAD + 1);
        assert_eq!(FrameParams::read(&b, &layout()).unwrap(), none);
        // The wire form drops four bytes and restores the packet exactly.
        let bits = frame_bits(&bytes).unwrap();
        assert_eq!(bits.len(), bytes.len() - FRAME_OVERHEAD);
        assert_eq!(frame_from_bits(200, bits), bytes);
        let mut bad = bytes.clone();
        bad[2] ^= 1;
        assert!(frame_bits(&bad).is_err());
    }

    #[test]
    fn motion_as_its_change_round_trips_and_bridges_a_lost_frame() {
        let face = |pose: [i32; 6], motion: Vec<i32>| FaceParams {
            pose,
            motion,
            textures: vec![None, None, None],
            from_last: false,
        };
        // A head moving 2 steps a frame in x, its first coefficient 1 a frame.
        let at = |i: i32| face([10 + 2 * i, -3, 0, 1, 0, 0], vec![i, 0, -5]);
        let wire = at(1).relative_to(&at(0).motion_of()).unwrap();
        assert_eq!((wire.pose[0], wire.motion[0], wire.pose[1]), (2, 1, 0));
        let f = FrameParams {
            seq: 9,
            face: Some(wire.clone()),
            novelty: Novelty::default(),
        };
        let bytes = f.write(&layout()).unwrap();
        let whole = FrameParams {
            face: Some(at(1)),
            ..f.clone()
        };
        // The change is cheaper than the values at the setup's orders.
        assert!(bytes.len() < whole.write(&layout()).unwrap().len());
        let mut read = FrameParams::read(&bytes, &layout()).unwrap();
        assert_eq!(read, f);
        let g = read.face.as_mut().unwrap();
        g.resolve(Some(&at(0).motion_of()), 1).unwrap();
        assert_eq!(*g, at(1));
        // Frame 2 lost: frame 3's change, taken over both frames, lands where the head is.
        let mut three = at(3).relative_to(&at(2).motion_of()).unwrap();
        three.resolve(Some(&at(1).motion_of()), 2).unwrap();
        assert_eq!(three, at(3));
        // No motion to add the change to: refused (the caller conceals).
        let mut orphan = wire;
        assert!(orphan.resolve(None, 1).is_err());
        // A whole frame needs nothing before it.
        let mut w = at(4);
        w.resolve(None, 1).unwrap();
        assert_eq!(w, at(4));
    }

    #[test]
    fn setup_bodies_round_trip_and_reject_damage() {
        let body: Vec<u8> = (0..5000u32).map(|i| (i * 31 % 251) as u8).collect();
        let p = seal_setup(&body);
        assert_eq!(open_setup(&p).unwrap(), body);
        let mut bad = p.clone();
        bad[7] ^= 1;
        assert!(open_setup(&bad).is_err());
        assert!(open_setup(&p[..p.len() - 3]).is_err());
        let mut v2 = p.clone();
        v2[0] = ((VERSION + 1) << 4) | KIND_SETUP;
        assert!(open_setup(&v2).unwrap_err().to_string().contains("version"));
    }
}
