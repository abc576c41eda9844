//! The reference frame's picture in the setup: a baseline JPEG, optionally at 1/2–1/4 of the
//! frame's size (a quick setup's), scaled back up the same way at both ends. Our encoder writes
//! the same markers and tables for a given size and quality, so a small picture travels
//! without them (`ABBREVIATED`, the quality and the scale, then the scan): at 90×72 the tables
//! are 620 of 1400 bytes.

use std::io::Cursor;

use anyhow::{anyhow, bail, Context, Result};
use image::RgbaImage;

use super::setup::MAX_SIDE;

/// The fractions of the frame's size a reference frame may travel at.
pub const SCALES: [u32; 3] = [2, 3, 4];

/// First byte of a picture sent without its JPEG header (a JPEG starts 0xFF).
const ABBREVIATED: u8 = 0xFA;

/// A frame's size divided by `scale`, rounded up.
pub fn scaled_size(width: u32, height: u32, scale: u32) -> (u32, u32) {
    (width.div_ceil(scale), height.div_ceil(scale))
}

fn jpeg(rgb: &[u8], w: u32, h: u32, quality: u8) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .encode(rgb, w, h, image::ExtendedColorType::Rgb8)
        .context("reference frame: JPEG encoding")?;
    Ok(out)
}

/// Bytes up to the end of the first start-of-scan segment (None: no scan).
fn header_len(j: &[u8]) -> Option<usize> {
    let mut k = 2;
    while k + 4 <= j.len() {
        if j[k] != 0xFF {
            return None;
        }
        let len = u16::from_be_bytes([j[k + 2], j[k + 3]]) as usize;
        if j[k + 1] == 0xDA {
            return Some(k + 2 + len).filter(|&e| e <= j.len());
        }
        k += 2 + len;
    }
    None
}

/// The header our encoder writes for this size and quality.
fn template(w: u32, h: u32, quality: u8) -> Result<Vec<u8>> {
    let t = jpeg(&vec![128; (w * h * 3) as usize], w, h, quality)?;
    let n = header_len(&t).context("reference frame: our JPEG has no scan")?;
    Ok(t[..n].to_vec())
}

/// The frame (RGBA, `w`×`h`) as the setup carries it, at 1/`scale` of its size.
pub fn encode(rgba: &[u8], w: u32, h: u32, quality: u8, scale: u32) -> Result<Vec<u8>> {
    let (sw, sh, rgba) = match scale {
        0 | 1 => (w, h, rgba.to_vec()),
        s if SCALES.contains(&s) => {
            let full =
                RgbaImage::from_raw(w, h, rgba.to_vec()).context("reference frame: wrong size")?;
            let (sw, sh) = scaled_size(w, h, s);
            let small =
                image::imageops::resize(&full, sw, sh, image::imageops::FilterType::Triangle);
            (sw, sh, small.into_raw())
        }
        s => bail!("a reference at 1/{s} of the frame's size"),
    };
    let rgb: Vec<u8> = rgba
        .chunks_exact(4)
        .flat_map(|p| [p[0], p[1], p[2]])
        .collect();
    let full = jpeg(&rgb, sw, sh, quality)?;
    if scale <= 1 {
        return Ok(full);
    }
    let head = template(sw, sh, quality)?;
    if !full.starts_with(&head) {
        return Ok(full);
    }
    let mut out = vec![ABBREVIATED, quality, scale as u8];
    out.extend_from_slice(&full[head.len()..]);
    Ok(out)
}

/// The reference frame at the stream's size, from what `encode` wrote (or any baseline JPEG
/// of the frame's size or of one of its `SCALES`).
pub fn decode(bytes: &[u8], width: u32, height: u32) -> Result<RgbaImage> {
    let expanded;
    let jpeg_bytes = match bytes {
        [ABBREVIATED, quality, scale, scan @ ..] => {
            let scale = *scale as u32;
            if !SCALES.contains(&scale) || !(1..=100).contains(quality) {
                bail!("setup: a reference at 1/{scale}, quality {quality}");
            }
            let (sw, sh) = scaled_size(width, height, scale);
            let mut j = template(sw, sh, *quality)?;
            j.extend_from_slice(scan);
            expanded = j;
            &expanded[..]
        }
        _ => bytes,
    };
    let mut r = image::ImageReader::with_format(Cursor::new(jpeg_bytes), image::ImageFormat::Jpeg);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_SIDE);
    limits.max_image_height = Some(MAX_SIDE);
    r.limits(limits);
    let img = r
        .decode()
        .map_err(|e| anyhow!("setup: reference frame does not decode: {e}"))?
        .to_rgba8();
    if img.dimensions() == (width, height) {
        return Ok(img);
    }
    if SCALES
        .iter()
        .any(|&s| img.dimensions() == scaled_size(width, height, s))
    {
        return Ok(image::imageops::resize(
            &img,
            width,
            height,
            image::imageops::FilterType::Triangle,
        ));
    }
    bail!(
        "setup: reference frame is {}x{}, the stream {width}x{height}",
        img.width(),
        img.height()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn picture(w: u32, h: u32) -> Vec<u8> {
        (0..w * h)
            .flat_map(|i| {
                let (x, y) = (i % w, i / w);
                [(x * 255 / w) as u8, (y * 255 / h) as u8, 90, 255]
            })
            .collect()
    }

    #[test]
    fn a_small_reference_travels_without_its_tables_and_comes_back_at_full_size() {
        let (w, h) = (360, 288);
        let rgba = picture(w, h);
        let full = encode(&rgba, w, h, 30, 1).unwrap();
        let small = encode(&rgba, w, h, 30, 4).unwrap();
        assert_eq!(small[0], ABBREVIATED);
        let img = decode(&small, w, h).unwrap();
        assert_eq!(img.dimensions(), (w, h));
        // A smooth ramp survives the quarter size within a few grey levels.
        let err: f64 = img
            .as_raw()
            .iter()
            .zip(&rgba)
            .step_by(4)
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / (w * h) as f64;
        assert!(err < 4.0, "mean error {err}");
        assert!(
            small.len() * 2 < full.len(),
            "{} vs {}",
            small.len(),
            full.len()
        );
        assert!(decode(&full, w, h).is_ok());
    }

    #[test]
    fn a_bad_reference_is_an_error() {
        let (w, h) = (120, 96);
        assert!(decode(&[ABBREVIATED, 30, 5, 1, 2], w, h).is_err());
        assert!(decode(&[ABBREVIATED, 0, 4], w, h).is_err());
        let full = encode(&picture(w, h), w, h, 30, 1).unwrap();
        assert!(decode(&full, w + 7, h).is_err(), "another stream's size");
        assert!(decode(&full[..full.len() / 3], w, h).is_err(), "cut off");
    }
}
