//! What several commands share: the compute backend, the face model to use, the coder's
//! options, the input clip.

use std::path::PathBuf;
use std::str::FromStr;
use std::sync::Arc;

use clap::{Args, ValueEnum};
use facecall::capture;
use facecall::codec::encoder::{EncoderConfig, TextureMode};
use facecall::codec::motion::MotionBasis;
use facecall::gpu::{Choice, Kernels};
use facecall::model::FaceModel;
use facecall::render::MeshRenderer;

#[derive(Args, Clone, Copy)]
pub struct Backend {
    /// Force the software Vulkan adapter (Mesa lavapipe).
    #[arg(long, conflicts_with = "cpu")]
    pub software_adapter: bool,
    /// Run the plain-Rust CPU references instead of the GPU kernels.
    #[arg(long)]
    pub cpu: bool,
    /// Run every kernel on the GPU, the organ crops included (by default they run on the CPU
    /// twins, where a dispatch costs more than the work).
    #[arg(long, conflicts_with = "cpu")]
    pub all_gpu: bool,
}

impl Backend {
    pub fn choice(self) -> Choice {
        if self.cpu {
            Choice::Cpu
        } else {
            Choice::Gpu {
                software: self.software_adapter,
                all_gpu: self.all_gpu,
            }
        }
    }

    pub fn kernels(self) -> anyhow::Result<Box<dyn Kernels>> {
        Ok(self.choice().kernels()?)
    }

    pub fn renderer(self) -> Option<Arc<MeshRenderer>> {
        self.choice().renderer()
    }
}

/// How the analysis runs, the same for `analyze` and `eval`.
#[derive(Args, Clone, Copy, Debug)]
pub struct AnalysisArgs {
    /// Organ windows from the thesis's blob localization alone, without the face-proportion
    /// prior of the detected head box.
    #[arg(long)]
    pub no_prior: bool,
    /// Report the templates' points as fitted, without the temporal smoothing.
    #[arg(long)]
    pub raw_points: bool,
    /// Also run the thesis's head tracking and organ localization (§3.2–3.3) beside the
    /// net, for the JSON's "windows", "loc", "symmetry", "motion_head" and "camera" and
    /// the debug panels (implied by --debug-dir and --tracker templates; `eval`'s
    /// organ-window columns need them).
    #[arg(long)]
    pub thesis_stages: bool,
}

/// `--model`: "auto" (enrolled from the input's first frames), "generic", or a .fcm file.
#[derive(Clone, Debug, PartialEq)]
pub enum ModelSpec {
    Auto,
    Generic,
    File(PathBuf),
}

impl FromStr for ModelSpec {
    type Err = std::convert::Infallible;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s {
            "auto" => Self::Auto,
            "generic" => Self::Generic,
            p => Self::File(PathBuf::from(p)),
        })
    }
}

impl ModelSpec {
    /// The model: "auto" enrolls the person from `input`'s first frames, or says why not
    /// (prefixed by `who`) and takes the generic model.
    pub fn resolve(&self, k: &dyn Kernels, input: &str, who: &str) -> anyhow::Result<FaceModel> {
        match self {
            Self::Generic => Ok(FaceModel::generic()),
            Self::File(p) => FaceModel::load(p),
            Self::Auto => {
                let mut src = capture::open_source(input)?;
                match facecall::model::enroll::video::enroll_video(k, src.as_mut(), 10) {
                    Ok(e) => {
                        eprintln!(
                            "{who}: enrolled the face from frame {} (as `facecall enroll` would)",
                            e.frame_index
                        );
                        Ok(e.model)
                    }
                    Err(e) => {
                        eprintln!("{who}: {e:#}; adapting the generic model instead");
                        Ok(FaceModel::generic())
                    }
                }
            }
        }
    }
}

/// `--textures`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Textures {
    /// The patches met at their edges (default).
    Seam,
    /// The thesis's Gaussian band and low-pass.
    Blend,
    /// No blending.
    Hard,
    /// The reference texture only.
    Off,
}

impl From<Textures> for TextureMode {
    fn from(t: Textures) -> Self {
        match t {
            Textures::Seam => TextureMode::Seam,
            Textures::Blend => TextureMode::Blend,
            Textures::Hard => TextureMode::Hard,
            Textures::Off => TextureMode::Off,
        }
    }
}

/// `--motion-basis`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Motion {
    /// Four action units both ends derive.
    Au,
    /// The person's tracked deformations, sent in the setup.
    Pca,
}

/// `--reference`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Reference {
    /// The clip's most typical face.
    Typical,
    /// The first face, as the thesis.
    First,
}

/// The coder's options, the same for `encode`, `bench-codec` and `call`.
#[derive(Args, Clone, Debug)]
pub struct CoderArgs {
    /// Texture update: the patches met at their edges, the thesis's Gaussian band and
    /// low-pass, no blending, or none.
    #[arg(long, value_enum, default_value_t = Textures::Seam)]
    pub textures: Textures,
    /// Train the eigen textures and the motion basis on the first N frames only (a call:
    /// the face frames it learns from before it starts, default 40).
    #[arg(long)]
    pub train_frames: Option<usize>,
    /// Most eigen textures per area.
    #[arg(long)]
    pub bases: Option<usize>,
    /// Deformation coefficients of the motion coder.
    #[arg(long)]
    pub motion_coeffs: Option<usize>,
    /// The motion coefficients' quantizer step.
    #[arg(long)]
    pub motion_step: Option<f32>,
    /// Code the tracker's mesh as it is, without the analysis-by-synthesis polish.
    #[arg(long)]
    pub no_refine: bool,
    /// Deformation basis: four action units both ends derive, or the person's tracked
    /// deformations (sent in the setup).
    #[arg(long, value_enum, default_value_t = Motion::Au)]
    pub motion_basis: Motion,
    /// Correlation thresholds of the active-texture detection (eq. 5.5): one for every
    /// area, or nine (forehead, glabella, crow's-feet L/R, nasolabial L/R, mouth, eye L/R);
    /// default the thesis's 0.8, 0.85, 0.7, 0.5, 0.45, 0.35.
    #[arg(long, value_delimiter = ',')]
    pub thresholds: Vec<f32>,
    /// Send only the active areas (the thesis); by default the bits they leave go to the
    /// other areas, most error removed per bit first.
    #[arg(long)]
    pub no_fill: bool,
    /// Eigen textures only (the thesis); by default an area may also go as a DCT residual
    /// against the reference, which needs no basis.
    #[arg(long)]
    pub no_residual: bool,
    /// The model's synthesis only (the thesis); by default blocks of the frame it does not
    /// explain (a hand, hair, the room) are sent over it, most error removed per bit first.
    #[arg(long)]
    pub no_novelty: bool,
    /// JPEG quality of the reference frame in the setup (1–100): lower starts a call sooner,
    /// and the novelty layer sends what it loses where it shows.
    #[arg(long, default_value_t = 85, value_parser = clap::value_parser!(u8).range(1..=100))]
    pub reference_quality: u8,
    /// The reference frame travels at 1/N of the frame's size (1–4; the decoder scales it
    /// up): a call's quick first setup uses 3 so its first picture comes within a second.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=4))]
    pub reference_scale: u32,
    /// The reference frame every frame is synthesised from (files; a call takes the most
    /// typical of its training frames).
    #[arg(long, value_enum, default_value_t = Reference::Typical)]
    pub reference: Reference,
}

impl CoderArgs {
    /// The coder's configuration at `kbps`.
    pub fn config(&self, kbps: f32) -> anyhow::Result<EncoderConfig> {
        if !(kbps.is_finite() && kbps > 0.0) {
            anyhow::bail!("--kbps must be a positive number");
        }
        let mut cfg = EncoderConfig::new(kbps);
        cfg.textures = self.textures.into();
        cfg.train_frames = self.train_frames;
        cfg.bases = self.bases;
        cfg.motion_coeffs = self.motion_coeffs;
        cfg.motion_step = self.motion_step;
        cfg.refine = !self.no_refine;
        cfg.motion_basis = match self.motion_basis {
            Motion::Au => MotionBasis::ActionUnits,
            Motion::Pca => MotionBasis::Pca,
        };
        cfg.thresholds = match self.thresholds.len() {
            0 => cfg.thresholds,
            1 => [self.thresholds[0]; 9],
            9 => {
                let mut a = [0.0; 9];
                a.copy_from_slice(&self.thresholds);
                a
            }
            n => anyhow::bail!("--thresholds takes one value or nine, not {n}"),
        };
        cfg.fill = !self.no_fill;
        cfg.residual = !self.no_residual;
        cfg.novelty = !self.no_novelty;
        cfg.jpeg_quality = self.reference_quality;
        cfg.reference_scale = self.reference_scale;
        Ok(cfg)
    }

    pub fn typical_reference(&self) -> bool {
        self.reference == Reference::Typical
    }
}

/// `input`, or the sample clip with a line saying so.
pub fn input_or_sample(input: Option<String>, what: &str) -> anyhow::Result<String> {
    if let Some(i) = input {
        return Ok(i);
    }
    let sample = capture::sample_clip()?;
    eprintln!("{what} the sample clip {}", sample.display());
    Ok(sample.to_string_lossy().into_owned())
}

/// The clip `video`, or the sample clip.
pub fn open_clip(video: Option<String>) -> anyhow::Result<Box<dyn capture::FrameSource>> {
    let input = match video {
        Some(v) => v,
        None => capture::sample_clip()?.to_string_lossy().into_owned(),
    };
    Ok(capture::open_source(&input)?)
}

/// Whether a window can open (an X or a Wayland display to open it on).
pub fn has_display() -> bool {
    std::env::var_os("DISPLAY").is_some() || std::env::var_os("WAYLAND_DISPLAY").is_some()
}

/// When the process started (the app counts its start-up from here).
pub static LAUNCHED: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();

/// A command that has said why it failed and ends with this exit code (a failed call: its
/// report is already out).
#[derive(Debug)]
pub struct Exit(pub i32);

impl std::fmt::Display for Exit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "exit code {}", self.0)
    }
}

impl std::error::Error for Exit {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coder_options_reach_the_config() {
        #[derive(clap::Parser)]
        struct T {
            #[command(flatten)]
            c: CoderArgs,
        }
        use clap::Parser;
        let t = T::parse_from([
            "t",
            "--textures",
            "blend",
            "--motion-basis",
            "pca",
            "--thresholds",
            "0.5",
            "--no-fill",
            "--reference",
            "first",
        ]);
        let cfg = t.c.config(4.0).expect("config");
        assert_eq!(cfg.textures, TextureMode::Blend);
        assert_eq!(cfg.motion_basis, MotionBasis::Pca);
        assert_eq!(cfg.thresholds, [0.5; 9]);
        assert!(!cfg.fill && cfg.residual);
        assert!(!t.c.typical_reference());
        assert!(t.c.config(0.0).is_err());
        assert!(T::try_parse_from(["t", "--textures", "smooth"]).is_err());
        let bad = T::parse_from(["t", "--thresholds", "0.1,0.2"]);
        assert!(bad.c.config(8.0).is_err());
    }

    #[test]
    fn a_model_is_auto_generic_or_a_file() {
        assert_eq!("auto".parse::<ModelSpec>(), Ok(ModelSpec::Auto));
        assert_eq!("generic".parse::<ModelSpec>(), Ok(ModelSpec::Generic));
        assert_eq!(
            "me.fcm".parse::<ModelSpec>(),
            Ok(ModelSpec::File("me.fcm".into()))
        );
    }
}
