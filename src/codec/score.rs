//! Scoring decoded pictures against the originals over one face mask shared by every codec
//! (the original's adapted mesh, or reference landmarks): what `bench-codec`, `encode
//! --loopback`, `compare` and the preview's live figures report.

use std::path::Path;

use anyhow::Result;
use glam::Vec2;

use super::encoder::Analysis;
use super::quality::{frame_scores, Accumulator, Scores};
use crate::capture::FrameSource;
use crate::capture::Y4mReader;

/// Pixels inside any triangle of a mesh (pixel centres at integers).
pub fn mesh_mask(vertices: &[Vec2], triangles: &[[u32; 3]], width: u32, height: u32) -> Vec<bool> {
    let mut m = vec![false; (width * height) as usize];
    for t in triangles {
        if t.iter().any(|&i| i as usize >= vertices.len()) {
            continue;
        }
        let p = t.map(|i| vertices[i as usize]);
        crate::render::raster::for_each_pixel(p, width, height, 1, |x, y, _| {
            m[(y * width + x) as usize] = true;
        });
    }
    m
}

/// BT.601 luma of an RGBA8 buffer, as the analysis computes it.
pub fn luma(rgba: &[u8]) -> Vec<u8> {
    rgba.chunks_exact(4)
        .map(|p| {
            (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
                .round()
                .clamp(0.0, 255.0) as u8
        })
        .collect()
}

/// Face masks for every frame: reference landmarks when given, else the original's mesh.
pub fn face_masks(an: &Analysis, landmarks: Option<&Path>) -> Result<Vec<Option<Vec<bool>>>> {
    let (w, h) = (an.info.width, an.info.height);
    if let Some(path) = landmarks {
        let refs = crate::analysis::eval::read_jsonl(path)?;
        return Ok((0..an.frames)
            .map(|i| landmark_mask(&refs, i as u64, w, h))
            .collect());
    }
    let tris = crate::model::FaceMesh::generic().triangles;
    Ok(an
        .meshes
        .iter()
        .map(|m| m.as_ref().map(|m| mesh_mask(m, &tris, w, h)))
        .collect())
}

type References = std::collections::BTreeMap<u64, serde_json::Value>;

/// The face polygon of reference landmarks of frame `i`, as a mask.
fn landmark_mask(refs: &References, i: u64, w: u32, h: u32) -> Option<Vec<bool>> {
    let pts: std::collections::BTreeMap<u32, (f32, f32)> = refs
        .get(&i)
        .map(crate::analysis::eval::points)
        .unwrap_or_default()
        .into_iter()
        .map(|(k, (x, y))| (k, (x as f32, y as f32)))
        .collect();
    super::quality::landmark_face_polygon(&pts)
        .map(|poly| super::quality::polygon_mask(&poly, w, h))
}

/// Face-region and whole-frame scores of a decoded sequence against the original.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct Quality {
    pub face: Scores,
    pub frame: Scores,
    pub face_frames: usize,
    /// The decoded pictures' luma gradient along the head region's outer boundary (where the
    /// warp ends, `Decoder::warp_boundary`) over the original's: above 1, an edge the
    /// original does not have (0: not measured).
    pub seam: f64,
    /// The same across the 16-pixel block grid's lines (the novelty layer's block edges).
    pub block_edges: f64,
}

/// Sums of luma gradient magnitude, decoded and original, at the boundary's pixels and across
/// the block grid's lines.
#[derive(Clone, Debug, Default)]
struct Edges {
    boundary: Vec<u32>,
    sums: [f64; 4],
}

/// Central-difference gradient magnitude of a luma plane at pixel `i` (0 on the border).
fn gradient(y: &[u8], w: usize, i: usize) -> f64 {
    let (x, r) = (i % w, i / w);
    if x == 0 || x + 1 >= w || r == 0 || (r + 1) * w >= y.len() {
        return 0.0;
    }
    let gx = y[i + 1] as f64 - y[i - 1] as f64;
    let gy = y[i + w] as f64 - y[i - w] as f64;
    (gx * gx + gy * gy).sqrt()
}

/// Sum of absolute steps across the lines between 16-pixel blocks.
fn block_steps(y: &[u8], w: usize) -> f64 {
    let b = crate::codec::novelty::BLOCK as usize;
    let h = y.len() / w.max(1);
    let mut s = 0.0;
    for r in 0..h {
        for x in (b..w).step_by(b) {
            s += (y[r * w + x] as f64 - y[r * w + x - 1] as f64).abs();
        }
    }
    for r in (b..h).step_by(b) {
        for x in 0..w {
            s += (y[r * w + x] as f64 - y[(r - 1) * w + x] as f64).abs();
        }
    }
    s
}

fn ratio(a: f64, b: f64) -> f64 {
    if b > 0.0 {
        a / b
    } else {
        0.0
    }
}

/// Scores decoded frames (as they come) against the original clip, frame by frame.
pub struct Scorer<'a> {
    original: Y4mReader,
    masks: &'a [Option<Vec<bool>>],
    face: Accumulator,
    frame: Accumulator,
    index: usize,
    edges: Edges,
}

impl<'a> Scorer<'a> {
    pub fn new(original: &Path, masks: &'a [Option<Vec<bool>>]) -> Result<Self> {
        Ok(Self {
            original: Y4mReader::open(original)?,
            masks,
            face: Accumulator::new(),
            frame: Accumulator::new(),
            index: 0,
            edges: Edges::default(),
        })
    }

    /// Also measures the seam along `boundary` (pixel indices) and the block edges.
    pub fn with_boundary(mut self, boundary: Vec<u32>) -> Self {
        self.edges.boundary = boundary;
        self
    }

    pub fn push(&mut self, decoded_rgba: &[u8]) -> Result<()> {
        let Some(orig) = self.original.next_frame()? else {
            anyhow::bail!("decoded clip is longer than the original");
        };
        let (w, h) = (orig.width, orig.height);
        let (a, b) = (luma(&orig.rgba), luma(decoded_rgba));
        if let Some(s) = frame_scores(&a, &b, w, h, None) {
            self.frame.push(s);
        }
        if a.len() == b.len() {
            let e = &mut self.edges;
            for &i in &e.boundary {
                if (i as usize) < a.len() {
                    e.sums[0] += gradient(&b, w as usize, i as usize);
                    e.sums[1] += gradient(&a, w as usize, i as usize);
                }
            }
            e.sums[2] += block_steps(&b, w as usize);
            e.sums[3] += block_steps(&a, w as usize);
        }
        if let Some(Some(m)) = self.masks.get(self.index) {
            if let Some(s) = frame_scores(&a, &b, w, h, Some(m)) {
                self.face.push(s);
            }
        }
        self.index += 1;
        Ok(())
    }

    pub fn finish(self) -> Quality {
        Quality {
            face_frames: self.face.count(),
            face: self.face.mean().unwrap_or_default(),
            frame: self.frame.mean().unwrap_or_default(),
            seam: ratio(self.edges.sums[0], self.edges.sums[1]),
            block_edges: ratio(self.edges.sums[2], self.edges.sums[3]),
        }
    }
}

/// Scores a recording against the clip it shows: recording frame j against clip frame
/// `from + j` (the clip started over at its end with `looped`), the first `skip` left out, the face masked by reference
/// landmarks when given (frame `i` of the clip takes the landmarks of frame `i mod length`).
pub fn compare(
    recording: &Path,
    original: &str,
    from: u64,
    skip: u64,
    looped: bool,
    landmarks: Option<&Path>,
) -> Result<Quality> {
    let refs = landmarks
        .map(crate::analysis::eval::read_jsonl)
        .transpose()?;
    let mut rec = Y4mReader::open(recording)?;
    let mut orig = crate::capture::Replay::open(original, looped, 1.0)?;
    let known = orig.clip_info().frames;
    let length = known.unwrap_or(u64::MAX).max(1);
    // A looped clip shows frame `from` where it shows `from mod length`: start there, so the
    // offset costs at most one pass over the clip whatever its size.
    let start = match known {
        Some(n) if looped => from % n.max(1),
        Some(n) if from >= n => {
            anyhow::bail!("{original} has {n} frames, fewer than --from {from} (--loop to wrap)")
        }
        _ => from,
    };
    for i in 0..start {
        if orig.next_frame()?.is_none() {
            anyhow::bail!("{original} has {i} frames, fewer than --from {from}");
        }
    }
    let (mut face, mut frame) = (Accumulator::new(), Accumulator::new());
    let mut recorded = 0u64;
    while let Some(r) = rec.next_frame()? {
        let i = start + recorded;
        recorded += 1;
        if recorded <= skip {
            orig.next_frame()?;
            continue;
        }
        let Some(o) = orig.next_frame()? else {
            anyhow::bail!("the recording is longer than {original} (from frame {from})");
        };
        if (o.width, o.height) != (r.width, r.height) {
            anyhow::bail!(
                "the recording is {}x{}, {original} {}x{}",
                r.width,
                r.height,
                o.width,
                o.height
            );
        }
        let (w, h) = (o.width, o.height);
        let (a, b) = (luma(&o.rgba), luma(&r.rgba));
        if let Some(s) = frame_scores(&a, &b, w, h, None) {
            frame.push(s);
        }
        if let Some(m) = refs
            .as_ref()
            .and_then(|r| landmark_mask(r, i % length, w, h))
        {
            if let Some(s) = frame_scores(&a, &b, w, h, Some(&m)) {
                face.push(s);
            }
        }
    }
    if frame.count() == 0 {
        anyhow::bail!(
            "nothing to score: {} holds {recorded} frames{}",
            recording.display(),
            if recorded > 0 {
                format!(", and --skip {skip} leaves none")
            } else {
                String::new()
            }
        );
    }
    Ok(Quality {
        face_frames: face.count(),
        face: face.mean().unwrap_or_default(),
        frame: frame.mean().unwrap_or_default(),
        ..Default::default()
    })
}
