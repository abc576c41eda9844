//! Enrollment from the first frames of a frontal clip, what a webcam user does: the generic
//! depth, the person's frontal shape (the generic mesh adapted to the templates, ch. 4, then
//! taken back through the global pose), and the frame as the texture.

use std::collections::BTreeMap;

use anyhow::{bail, Result};
use glam::Vec2;
use image::RgbaImage;

use crate::analysis::Analyzer;
use crate::capture::FrameSource;
use crate::gpu::Kernels;
use crate::model::adapt::{AdaptedMesh, Adapter, EomOrder, Targets};
use crate::model::FaceModel;

/// The iBUG points enrollment needs: every template curve's.
const NEEDED: [std::ops::RangeInclusive<u32>; 5] = [4..=12, 17..=26, 31..=35, 36..=47, 48..=67];

pub struct VideoEnrollment {
    pub model: FaceModel,
    /// The frame the model was taken from.
    pub frame_index: u64,
    pub frame: RgbaImage,
    pub adapted: AdaptedMesh,
    pub points: BTreeMap<u32, (f32, f32)>,
}

/// Reads up to `max_frames` frames and builds the model from the last one of them whose
/// templates found every curve (the first frames are tracked, so the smoothed points have
/// settled by then).
pub fn enroll_video(
    k: &dyn Kernels,
    src: &mut dyn FrameSource,
    max_frames: usize,
) -> Result<VideoEnrollment> {
    enroll_video_watched(k, src, max_frames, &mut |_, _| {})
}

/// [`enroll_video`], showing each frame and its analysis to `watch` (the app's guided
/// enrollment draws them).
pub fn enroll_video_watched(
    k: &dyn Kernels,
    src: &mut dyn FrameSource,
    max_frames: usize,
    watch: &mut dyn FnMut(&crate::capture::Frame, &crate::analysis::FrameAnalysis),
) -> Result<VideoEnrollment> {
    let info = src.info().clone();
    let mut analyzer = Analyzer::new(info.width, info.height);
    if info.fps_num > 0 && info.fps_den > 0 {
        analyzer.set_frame_rate(info.fps_num as f32 / info.fps_den as f32);
    }
    // (frame index, pixels, template points, luminance) of the latest complete frame.
    type Candidate = (u64, Vec<u8>, BTreeMap<u32, (f32, f32)>, crate::gpu::Plane);
    let mut best: Option<Candidate> = None;
    for i in 0..max_frames as u64 {
        let Some(frame) = src.next_frame()? else {
            break;
        };
        if frame.width != info.width || frame.height != info.height {
            bail!("{}: frame {i} changes size", info.description);
        }
        let a = analyzer.process(k, &frame.rgba, i);
        watch(&frame, &a);
        if let Some(f) = &a.landmarks {
            if NEEDED
                .iter()
                .all(|r| r.clone().all(|j| f.points.contains_key(&j)))
            {
                best = Some((i, frame.rgba, f.points.clone(), a.planes.y.clone()));
            }
        }
    }
    let Some((index, rgba, points, luma)) = best else {
        bail!(
            "{}: no frontal face with eyes, brows, nose, mouth and chin found in the first {max_frames} frames",
            info.description
        );
    };
    let frame = RgbaImage::from_raw(info.width, info.height, rgba)
        .ok_or_else(|| anyhow::anyhow!("frame buffer has the wrong size"))?;
    from_frame(k, &frame, &luma, &points, index)
}

/// The model from one frame and its template points.
pub fn from_frame(
    k: &dyn Kernels,
    frame: &RgbaImage,
    luma: &crate::gpu::Plane,
    points: &BTreeMap<u32, (f32, f32)>,
    frame_index: u64,
) -> Result<VideoEnrollment> {
    let generic = FaceModel::generic();
    let adapter = Adapter::new(generic.clone(), EomOrder::Sequential);
    let Some(adapted) = adapter.adapt(k, luma, Targets::Points(points)) else {
        bail!("the face's eye corners and nostrils do not give a pose");
    };
    // The texture: the frame cropped around the face with a margin.
    let (lo, hi) = adapted.fine.iter().fold(
        (Vec2::splat(f32::INFINITY), Vec2::splat(f32::NEG_INFINITY)),
        |(lo, hi), p| (lo.min(*p), hi.max(*p)),
    );
    let margin = 0.1 * (hi - lo).max_element();
    let x0 = (lo.x - margin)
        .floor()
        .clamp(0.0, frame.width() as f32 - 1.0) as u32;
    let y0 = (lo.y - margin)
        .floor()
        .clamp(0.0, frame.height() as f32 - 1.0) as u32;
    let x1 = (hi.x + margin)
        .ceil()
        .clamp(0.0, frame.width() as f32 - 1.0) as u32;
    let y1 = (hi.y + margin)
        .ceil()
        .clamp(0.0, frame.height() as f32 - 1.0) as u32;
    if x1 <= x0 || y1 <= y0 {
        bail!("the adapted face lies outside the frame");
    }
    let texture = image::imageops::crop_imm(frame, x0, y0, x1 - x0 + 1, y1 - y0 + 1).to_image();
    let size = Vec2::new(texture.width() as f32, texture.height() as f32);
    let origin = Vec2::new(x0 as f32, y0 as f32);
    let uvs = adapted
        .fine
        .iter()
        .map(|p| (*p - origin + Vec2::splat(0.5)) / size)
        .collect();
    let positions = adapted
        .fine
        .iter()
        .zip(&generic.positions)
        .map(|(p, g)| adapted.pose.unproject(*p, g.z))
        .collect();
    let mut model = FaceModel {
        mesh: generic.mesh,
        positions,
        texture,
        uvs,
        source: "video".into(),
    };
    model.normalise();
    Ok(VideoEnrollment {
        model,
        frame_index,
        frame: frame.clone(),
        adapted,
        points: points.clone(),
    })
}
