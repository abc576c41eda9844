//! The sender and the receiver back to back on one clip, what `encode --loopback` writes: the
//! decoded clip, a side-by-side picture (the frame with its tracked mesh, and what the
//! receiver shows) and the stats, with the face-region quality.

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use glam::Vec2;
use image::RgbaImage;

use crate::capture::{open_source, Frame, Y4mWriter};
use crate::codec::encoder::{Analysis, Encoded};
use crate::codec::score::{face_masks, Quality, Scorer};
use crate::codec::stream::{decode_stream, DecodeStats};
use crate::gpu::kernels::Kernels;
use crate::render::MeshRenderer;

#[derive(Clone, Debug, serde::Serialize)]
pub struct Loopback {
    pub decode: DecodeStats,
    pub quality: Quality,
    /// The frame the side-by-side picture shows.
    pub frame: usize,
}

/// Decodes `enc` (coded from `input`), writing `dir/decoded.y4m`, `dir/side_by_side.png` and
/// `dir/stats.json`.
pub fn run(
    k: &dyn Kernels,
    renderer: Option<Arc<MeshRenderer>>,
    input: &str,
    an: &Analysis,
    enc: &Encoded,
    dir: &Path,
) -> Result<Loopback> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
    let (w, h) = (an.info.width, an.info.height);
    let stream = crate::codec::fcv::Stream {
        setup: enc.setup.clone(),
        frames: enc.frames.clone(),
        trailing: 0,
    };
    let masks = face_masks(an, None)?;
    let show = an
        .meshes
        .iter()
        .enumerate()
        .rev()
        .find_map(|(i, m)| (m.is_some() && i <= an.frames / 2).then_some(i));
    let show = show.unwrap_or(0);
    let mut scorer = Scorer::new(Path::new(input), &masks).ok();
    let mut writer = Y4mWriter::create(
        dir.join("decoded.y4m"),
        w,
        h,
        an.info.fps_num.max(1),
        an.info.fps_den.max(1),
    )?;
    let mut shown: Option<RgbaImage> = None;
    let mut i = 0usize;
    let decode = decode_stream(k, renderer, &stream, &mut |img: RgbaImage| {
        if let Some(s) = scorer.as_mut() {
            s.push(img.as_raw())?;
        }
        if i == show {
            shown = Some(img.clone());
        }
        writer.write_frame(&Frame {
            width: w,
            height: h,
            pts: i as u64,
            rgba: img.into_raw(),
        })?;
        i += 1;
        Ok(())
    })?;
    writer.finish()?;
    let quality = scorer.map(|s| s.finish()).unwrap_or_default();
    // The original frame with its tracked mesh, beside the decoded one.
    let mut src = open_source(input)?;
    let mut original = None;
    for j in 0..=show {
        let f = src.next_frame()?;
        if j == show {
            original = f;
        }
    }
    if let (Some(o), Some(d)) = (original, shown) {
        let mut left = RgbaImage::from_raw(w, h, o.rgba).context("frame size")?;
        if let Some(m) = &an.meshes[show] {
            // The tracked features: the mesh's outline and template curves, and its landmarks.
            let mesh = crate::model::FaceMesh::generic();
            let at = |v: u32| m.get(v as usize).copied();
            let loops =
                std::iter::once(&mesh.oval).chain(mesh.contours.iter().map(|c| &c.vertices));
            for (n, vs) in loops.enumerate() {
                let closed = n == 0;
                let count = if closed {
                    vs.len()
                } else {
                    vs.len().saturating_sub(1)
                };
                for j in 0..count {
                    if let (Some(a), Some(b)) = (at(vs[j]), at(vs[(j + 1) % vs.len()])) {
                        crate::render::overlay::line(&mut left, a, b, [0, 255, 0, 255]);
                    }
                }
            }
            for &v in &mesh.landmarks {
                if let Some(p) = at(v) {
                    let d = Vec2::new(1.5, 0.0);
                    let e = Vec2::new(0.0, 1.5);
                    crate::render::overlay::line(&mut left, p - d, p + d, [255, 0, 0, 255]);
                    crate::render::overlay::line(&mut left, p - e, p + e, [255, 0, 0, 255]);
                }
            }
        }
        let mut both = RgbaImage::new(2 * w, h);
        image::imageops::replace(&mut both, &left, 0, 0);
        image::imageops::replace(&mut both, &d, w as i64, 0);
        both.save(dir.join("side_by_side.png"))
            .with_context(|| format!("{}", dir.display()))?;
    }
    let out = Loopback {
        decode,
        quality,
        frame: show,
    };
    std::fs::write(
        dir.join("stats.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "report": enc.report,
            "loopback": out,
        }))?,
    )?;
    Ok(out)
}
