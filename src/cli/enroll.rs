//! `facecall enroll`: a person's face model from a frontal clip or from two photos.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use super::common::{open_clip, Backend};

#[derive(Args)]
pub struct EnrollArgs {
    /// A frontal clip (.y4m, image folder or camera); default: the sample clip.
    #[arg(long, conflicts_with_all = ["front", "side"])]
    video: Option<String>,
    #[arg(long, requires = "side")]
    front: Option<PathBuf>,
    #[arg(long, requires = "front")]
    side: Option<PathBuf>,
    /// Two-view: where the front photo's points come from: the face-mesh net's 468
    /// vertices (default), the deformable templates of ch. 3, or the thesis's Sobel-edge
    /// extremes in search windows.
    #[arg(long, value_enum, default_value_t = FrontPoints::Net, requires = "front")]
    points: FrontPoints,
    /// Frames of the clip to look at.
    #[arg(long, default_value_t = 10)]
    frames: usize,
    /// Where to write the model.
    #[arg(short, long)]
    output: PathBuf,
    /// Also write a PNG of the enrolled model drawn over its frame.
    #[arg(long)]
    overlay: Option<PathBuf>,
    #[command(flatten)]
    backend: Backend,
}

/// The two photos side by side, each with the built model's wireframe (green) and the
/// points found in it (red).
fn two_view_overlay(
    front: &image::RgbaImage,
    side: &image::RgbaImage,
    r: &facecall::model::enroll::two_view::TwoViewResult,
) -> image::RgbaImage {
    let mut out = image::RgbaImage::new(
        front.width() + side.width(),
        front.height().max(side.height()),
    );
    image::imageops::replace(&mut out, front, 0, 0);
    image::imageops::replace(&mut out, side, front.width() as i64, 0);
    let edges = &r.model.mesh.edges;
    let dx = glam::Vec2::new(front.width() as f32, 0.0);
    let side_mesh: Vec<glam::Vec2> = r.side_mesh.iter().map(|&p| p + dx).collect();
    use facecall::render::overlay::{line, wireframe};
    wireframe(&mut out, &r.front_mesh, edges, [0, 255, 0, 255]);
    wireframe(&mut out, &side_mesh, edges, [0, 255, 0, 255]);
    let pts = r
        .front_points
        .iter()
        .map(|(_, p)| glam::Vec2::from(*p))
        .chain(r.side_points.iter().map(|(_, p)| glam::Vec2::from(*p) + dx));
    for p in pts {
        for d in [glam::Vec2::new(3.0, 0.0), glam::Vec2::new(0.0, 3.0)] {
            line(&mut out, p - d, p + d, [255, 0, 0, 255]);
        }
    }
    out
}

/// The two-view enrollment's front points (`enroll --points`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum FrontPoints {
    Net,
    Templates,
    Thesis,
}

impl EnrollArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let EnrollArgs {
            video,
            front,
            side,
            points,
            frames,
            output,
            overlay,
            backend,
        } = self;
        let k = backend.kernels()?;
        let model = match (front, side) {
            (Some(f), Some(s)) => {
                let load = |p: &PathBuf| -> anyhow::Result<image::RgbaImage> {
                    Ok(image::open(p)
                        .with_context(|| format!("reading {}", p.display()))?
                        .to_rgba8())
                };
                let (fi, si) = (load(&f)?, load(&s)?);
                use facecall::model::enroll::two_view as tv;
                let r = match points {
                    FrontPoints::Net => tv::enroll_two_view_net(k.as_ref(), &fi, &si)?,
                    FrontPoints::Templates => tv::enroll_two_view_templates(k.as_ref(), &fi, &si)?,
                    FrontPoints::Thesis => tv::enroll_two_view(&fi, &si)?,
                };
                eprintln!(
                    "enroll: two-view model from {} and {}",
                    f.display(),
                    s.display()
                );
                if let Some(o) = &overlay {
                    two_view_overlay(&fi, &si, &r)
                        .save(o)
                        .with_context(|| format!("writing {}", o.display()))?;
                }
                r.model
            }
            _ => {
                let mut src = open_clip(video)?;
                let e =
                    facecall::model::enroll::video::enroll_video(k.as_ref(), src.as_mut(), frames)?;
                eprintln!(
                "enroll: model from frame {} of {} (pose: roll {:.1}°, scale {:.2} x {:.2}; DM {} steps, EOM {} moves)",
                e.frame_index,
                src.info().description,
                e.adapted.pose.angle.to_degrees(),
                e.adapted.pose.sx,
                e.adapted.pose.sy,
                e.adapted.stats.dm_steps,
                e.adapted.stats.eom_moves
            );
                if let Some(o) = &overlay {
                    let mut img = e.frame.clone();
                    facecall::render::overlay::wireframe(
                        &mut img,
                        &e.adapted.fine,
                        &e.model.mesh.edges,
                        [0, 255, 0, 255],
                    );
                    img.save(o)
                        .with_context(|| format!("writing {}", o.display()))?;
                }
                e.model
            }
        };
        model.save(&output)?;
        eprintln!(
            "enroll: wrote {} ({} vertices, texture {}x{})",
            output.display(),
            model.positions.len(),
            model.texture.width(),
            model.texture.height()
        );
        Ok(())
    }
}
