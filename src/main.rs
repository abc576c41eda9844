//! The facecall command line.

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use facecall::analysis::eval;
use facecall::analysis::head::CameraMode;
use facecall::analysis::run::{analyze_source, AnalyzeOptions, LiveSource};
use facecall::capture;
use facecall::gpu::Kernels;
use facecall::model::adapt::EomOrder;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "facecall",
    version,
    about = "Model-based face videophone (Yin 2000): with no command, the desktop app"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Command>,
    /// Where the face's points come from: "net" (the learned face-mesh regressor, default) or
    /// "templates" (the thesis's deformable templates, §3.4).
    #[arg(long, global = true, default_value = "net")]
    tracker: facecall::analysis::LandmarkSource,
}

/// The desktop app's options (`facecall app`, `facecall preview`).
#[derive(Args, Clone)]
struct AppArgs {
    /// A clip to use as the camera (.y4m or frames); default: the first camera, or the sample
    /// clip when there is none.
    #[arg(long)]
    input: Option<PathBuf>,
    /// Use the software Vulkan adapter (Mesa lavapipe) for the window.
    #[arg(long)]
    software_adapter: bool,
    /// Run the analysis on the window's GPU (default: when it is a real GPU, not lavapipe).
    #[arg(long, conflicts_with = "cpu")]
    gpu_compute: bool,
    /// Run the analysis on the CPU references.
    #[arg(long)]
    cpu: bool,
    /// The person's face model (default: person.fcm in the platform's data directory).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Listen for a call straight away on PORT or ADDR:PORT (prints the code as JSON).
    #[arg(long, conflicts_with = "call")]
    listen: Option<String>,
    /// Call CODE@HOST:PORT straight away.
    #[arg(long)]
    call: Option<String>,
    /// Target bitrate, kbit/s.
    #[arg(long)]
    kbps: Option<f32>,
    /// Face frames the coder learns from before it codes.
    #[arg(long)]
    train_frames: Option<usize>,
    /// Save a screenshot of the window to this PNG after --screenshot-after seconds.
    #[arg(long)]
    screenshot: Option<PathBuf>,
    #[arg(long, default_value_t = 20.0)]
    screenshot_after: f64,
    /// Close the window after this many seconds (scripted runs).
    #[arg(long)]
    exit_after: Option<f64>,
    /// The network the preview simulates (the call's --impair keys; the preview uses loss,
    /// delay and jitter), e.g. loss=0.2,delay=100ms,jitter=30ms.
    #[arg(long)]
    impair: Option<String>,
    /// The window's size, WIDTHxHEIGHT (default 1280x800, or what the last run left).
    #[arg(long, value_parser = parse_size)]
    size: Option<[f32; 2]>,
    /// Ignore the remembered settings and window size, and remember nothing of this run.
    #[arg(long)]
    fresh: bool,
}

/// Whether a window can open (an X or a Wayland display to open it on).
fn has_display() -> bool {
    std::env::var_os("DISPLAY").is_some() || std::env::var_os("WAYLAND_DISPLAY").is_some()
}

fn app(a: AppArgs, start: facecall::ui::Start) -> anyhow::Result<()> {
    if !has_display() && a.listen.is_none() && a.call.is_none() {
        // No window to open: the same loopback, headless, into files.
        let input = match &a.input {
            Some(p) => p.to_string_lossy().into_owned(),
            None => capture::sample_clip()?.to_string_lossy().into_owned(),
        };
        eprintln!(
            "facecall: no display, so no window: running the loopback preview headless on {input}; \
             writing out/preview/decoded.y4m, side_by_side.png and stats.json"
        );
        let mut argv = vec![
            "facecall".to_string(),
            "encode".into(),
            input,
            "-o".into(),
            "out/preview/stream.fcv".into(),
            "--loopback".into(),
            "out/preview".into(),
        ];
        if let Some(k) = a.kbps {
            argv.extend(["--kbps".into(), k.to_string()]);
        }
        if let Some(m) = &a.model {
            argv.extend(["--model".into(), m.to_string_lossy().into_owned()]);
        }
        if a.software_adapter {
            argv.push("--software-adapter".into());
        } else if a.cpu {
            argv.push("--cpu".into());
        }
        return dispatch(Cli::parse_from(argv));
    }
    let opts = facecall::ui::AppOptions {
        start,
        input: a.input,
        model_path: a.model,
        listen: a.listen,
        dial: a.call,
        train_frames: a.train_frames,
        kbps: a.kbps,
        screenshot: a.screenshot.map(|p| (p, a.screenshot_after)),
        exit_after: a.exit_after,
        gpu_compute: if a.cpu {
            Some(false)
        } else if a.gpu_compute {
            Some(true)
        } else {
            None
        },
        fresh: a.fresh,
        launched: LAUNCHED.get().copied(),
        network: match &a.impair {
            Some(s) => {
                let p = facecall::net::impair::Impairment::parse(s)?;
                Some(facecall::ui::settings::Network {
                    loss: p.loss as f32,
                    delay_ms: p.delay.as_secs_f32() * 1e3,
                    jitter_ms: p.jitter.as_secs_f32() * 1e3,
                })
            }
            None => None,
        },
        ..Default::default()
    };
    facecall::ui::run(opts, a.software_adapter, a.size)
}

fn parse_size(s: &str) -> Result<[f32; 2], String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{s}: expected WIDTHxHEIGHT, e.g. 1280x800"))?;
    let n = |v: &str| {
        v.trim()
            .parse::<u16>()
            .ok()
            .filter(|&v| v >= 200)
            .map(f32::from)
            .ok_or_else(|| format!("{s}: sizes are whole numbers from 200 up"))
    };
    Ok([n(w)?, n(h)?])
}

#[derive(Args, Clone, Copy)]
struct Backend {
    /// Force the software Vulkan adapter (Mesa lavapipe).
    #[arg(long, conflicts_with = "cpu")]
    software_adapter: bool,
    /// Run the plain-Rust CPU references instead of the GPU kernels.
    #[arg(long)]
    cpu: bool,
    /// Run every kernel on the GPU, the organ crops included (by default they run on the CPU
    /// twins, where a dispatch costs more than the work).
    #[arg(long, conflicts_with = "cpu")]
    all_gpu: bool,
}

#[derive(Subcommand)]
enum Command {
    /// Track the head and locate the facial organs, one JSON object a frame.
    Analyze {
        /// A .y4m file, a directory or glob of PNG/JPEG frames, or "camera[:N]"; default: the
        /// sample clip in assets/.
        input: Option<String>,
        /// Write one JSON object per frame here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write one PNG of overlays per frame here.
        #[arg(long)]
        debug_dir: Option<PathBuf>,
        /// Stop after this many frames.
        #[arg(long)]
        frames: Option<u64>,
        /// Focal length in pixels (default: a 60° webcam, 0.866 × width).
        #[arg(long)]
        focal: Option<f32>,
        /// Initial camera inclination θ in radians (eqs. 3.5–3.6).
        #[arg(long)]
        theta: Option<f32>,
        /// Camera motion: "estimate" (default), "still", or "known:ALPHA,GAMMA" (radians a frame).
        #[arg(long)]
        camera: Option<String>,
        /// Organ windows from the thesis's blob localization alone, without the face-proportion
        /// prior of the detected head box.
        #[arg(long)]
        no_prior: bool,
        /// Report the templates' points as fitted, without the temporal smoothing.
        #[arg(long)]
        raw_points: bool,
        /// Also run the thesis's head tracking and organ localization (§3.2–3.3) beside the
        /// net, for the JSON's "windows", "loc", "symmetry", "motion_head" and "camera" and
        /// the debug panels (implied by --debug-dir and --tracker templates).
        #[arg(long)]
        thesis_stages: bool,
        /// Adapt this face model to every face frame and add "mesh" and "mesh_points" to the
        /// JSON: a .fcm from `enroll`, "generic", or "auto" (enroll from the input's first
        /// frames).
        #[arg(long)]
        model: Option<String>,
        #[command(flatten)]
        backend: Backend,
    },
    /// Build a person's face model (.fcm): from the first frames of a frontal clip
    /// (`--video`), or from a front and a profile photo (`--front`, `--side`, thesis ch. 2).
    Enroll {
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
    },
    /// The synthetic sequence of thesis Experiment II: a real face's texture on its model,
    /// deformed by known expressions and head motion, rendered, adapted; prints Table 4.1.
    Synth {
        /// The clip whose first frames give the face (default: the sample clip).
        #[arg(long)]
        video: Option<String>,
        #[arg(long, default_value_t = 120)]
        frames: usize,
        /// Write the rendered sequence (synthetic.y4m), the true vertices (truth.jsonl) and
        /// the adaptation (adapted.jsonl) here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// EOM order: "sequential" (the thesis, the default with --cpu) or "coloured" (the
        /// GPU's parallel sweeps, the default otherwise).
        #[arg(long)]
        eom: Option<String>,
        /// Enlarge the frame (and the face) this many times.
        #[arg(long, default_value_t = 2)]
        scale: u32,
        /// The DM's stopping |v| and |a| (the thesis: 60).
        #[arg(long)]
        dm_threshold: Option<f32>,
        /// Stiffness of the nodes' ties to the rigid head (0: the thesis's mesh).
        #[arg(long)]
        anchor: Option<f32>,
        /// Stiffness added to the nose's nodes' ties (0: the thesis's mesh).
        #[arg(long)]
        nose_anchor: Option<f32>,
        /// Also run the whole pipeline on the rendered frames (templates find the features,
        /// nothing known) and print its errors over every vertex.
        #[arg(long)]
        templates: bool,
        #[command(flatten)]
        backend: Backend,
    },
    /// Code a clip as facecall packets (.fcv): the setup (reference frame, face model,
    /// bases) and one packet a frame. Prints a final JSON line with the sizes and rates.
    Encode {
        /// A .y4m file (or image folder); default: the sample clip in assets/.
        input: Option<String>,
        #[arg(short, long)]
        output: PathBuf,
        /// Target rate of the frame packets, kbit/s.
        #[arg(long, default_value_t = 8.0)]
        kbps: f32,
        /// The face model to adapt: a .fcm from `enroll`, "generic", or "auto" (the default:
        /// enroll from the clip's first frames).
        #[arg(long)]
        model: Option<String>,
        /// Texture update: "seam" (the patches met at their edges, default), "blend" (the
        /// thesis's Gaussian band and low-pass), "hard" (no blending), "off".
        #[arg(long, default_value = "seam")]
        textures: String,
        /// Train the eigen textures and the motion basis on the first N frames only.
        #[arg(long)]
        train_frames: Option<usize>,
        /// Most eigen textures per area.
        #[arg(long)]
        bases: Option<usize>,
        /// Code only the first N frames.
        #[arg(long)]
        frames: Option<usize>,
        /// Deformation coefficients of the motion coder, and their quantizer step.
        #[arg(long)]
        motion_coeffs: Option<usize>,
        #[arg(long)]
        motion_step: Option<f32>,
        /// Code the tracker's mesh as it is, without the analysis-by-synthesis polish.
        #[arg(long)]
        no_refine: bool,
        /// Also decode the stream here, as the receiver would: DIR/decoded.y4m, a side-by-side
        /// PNG of a frame (the tracked mesh over the original, and the decoded frame) and
        /// DIR/stats.json with the face-region quality.
        #[arg(long)]
        loopback: Option<PathBuf>,
        /// Deformation basis: "au" (four action units both ends derive; default) or "pca"
        /// (the person's tracked deformations, sent in the setup).
        #[arg(long, default_value = "au")]
        motion_basis: String,
        /// Correlation thresholds of the active-texture detection (eq. 5.5): one for every
        /// area, or nine (forehead, glabella, crow's-feet L/R, nasolabial L/R, mouth, eye L/R);
        /// default the thesis's 0.8, 0.85, 0.7, 0.5, 0.45, 0.35.
        #[arg(long, value_delimiter = ',')]
        thresholds: Vec<f32>,
        /// Send only the active areas (the thesis); by default the bits they leave go to the
        /// other areas, most error removed per bit first.
        #[arg(long)]
        no_fill: bool,
        /// Eigen textures only (the thesis); by default an area may also go as a DCT residual
        /// against the reference, which needs no basis.
        #[arg(long)]
        no_residual: bool,
        /// The reference frame every frame is synthesised from: "typical" (the clip's most
        /// typical face, default) or "first" (the first face, as the thesis).
        #[arg(long, default_value = "typical")]
        reference: String,
        #[command(flatten)]
        backend: Backend,
    },
    /// Decode an .fcv stream to a .y4m of the original's size and frame count.
    Decode {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Drop this share of the frame packets first (a loss test; fixed seed).
        #[arg(long)]
        drop: Option<f64>,
        #[command(flatten)]
        backend: Backend,
    },
    /// A call: `--listen [ADDR:]PORT` waits for one caller and prints the pairing code;
    /// `CODE@HOST:PORT` calls. Each side sends its own face and shows the other's.
    Call(CallArgs),
    /// The desktop app: self view, loopback preview, enrollment, calls, live stats.
    App(AppArgs),
    /// The desktop app, opened into the loopback preview: your face encoded and decoded side
    /// by side at the chosen bitrate.
    Preview(AppArgs),
    /// Scores a recording (a call's, a decode's) against the clip it shows: PSNR-Y, SSIM-Y
    /// and the thesis SNR over the whole frame and, with reference landmarks, the face.
    Compare {
        recording: PathBuf,
        original: String,
        /// The clip frame the recording's first frame shows (a call's `training_frames`).
        #[arg(long, default_value_t = 0)]
        from: u64,
        /// Leave the recording's first frames out (to score a local decode over the frames
        /// a call's recording holds).
        #[arg(long, default_value_t = 0)]
        skip: u64,
        /// The clip started over at its end (a call with --loop).
        #[arg(long = "loop")]
        looped: bool,
        /// Reference landmarks of the clip (`<clip>.ref.jsonl`) for the face mask.
        #[arg(long)]
        landmarks: Option<PathBuf>,
    },
    /// facecall against H.264 and AV1 (ffmpeg) at the same total bytes: PSNR-Y, SSIM-Y and
    /// the thesis's SNR over the face and the whole frame.
    BenchCodec {
        /// A .y4m clip.
        input: PathBuf,
        #[arg(long, value_delimiter = ',', default_value = "4,8,16")]
        kbps: Vec<f32>,
        /// Face mask from these reference landmarks (JSON lines) instead of the adapted mesh.
        #[arg(long)]
        landmarks: Option<PathBuf>,
        /// Skip the H.264 / AV1 runs.
        #[arg(long)]
        no_baselines: bool,
        /// Also decode with this share of frame packets dropped.
        #[arg(long)]
        loss: Option<f64>,
        /// Also run the thesis's Table 5.2 ablation at each rate.
        #[arg(long)]
        ablation: bool,
        #[arg(long)]
        frames: Option<usize>,
        #[arg(long)]
        train_frames: Option<usize>,
        /// Code the tracker's meshes without the analysis-by-synthesis polish.
        #[arg(long)]
        no_refine: bool,
        /// Active-texture thresholds, as for `encode`.
        #[arg(long, value_delimiter = ',')]
        thresholds: Vec<f32>,
        /// Send only the active areas, as for `encode`.
        #[arg(long)]
        no_fill: bool,
        /// Eigen textures only, as for `encode`.
        #[arg(long)]
        no_residual: bool,
        /// Motion basis, coefficients and step, as for `encode`.
        #[arg(long, default_value = "au")]
        motion_basis: String,
        #[arg(long)]
        motion_coeffs: Option<usize>,
        #[arg(long)]
        motion_step: Option<f32>,
        /// The reference frame every frame is synthesised from: "typical" (the clip's most
        /// typical face, default) or "first" (the first face, as the thesis).
        #[arg(long, default_value = "typical")]
        reference: String,
        /// Where the streams and decoded clips go.
        #[arg(long, default_value = "target/bench-codec")]
        workdir: PathBuf,
        /// Also write the table as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        #[command(flatten)]
        backend: Backend,
    },
    /// Print the GPU adapter in use, its backend and limits.
    Info {
        #[arg(long)]
        software_adapter: bool,
    },
    /// Score `analyze` output against reference landmarks, or compare two runs.
    Score {
        /// Our JSON lines.
        ours: PathBuf,
        /// Reference landmarks (`<clip>.ref.jsonl`).
        #[arg(long, conflicts_with = "against")]
        reference: Option<PathBuf>,
        /// Another run of `analyze` to compare boxes with (e.g. GPU vs CPU).
        #[arg(long)]
        against: Option<PathBuf>,
    },
    /// Run `analyze` on every clip in DATA/clips and score it against DATA/landmarks.
    Eval {
        /// The shared data folder.
        #[arg(long, default_value = "../shared/data")]
        data: PathBuf,
        /// Only clips whose name contains this.
        #[arg(long)]
        only: Option<String>,
        /// Keep each clip's JSON lines in this folder.
        #[arg(long)]
        out: Option<PathBuf>,
        /// See `analyze --no-prior`.
        #[arg(long)]
        no_prior: bool,
        /// See `analyze --raw-points`.
        #[arg(long)]
        raw_points: bool,
        /// See `analyze --thesis-stages` (the organ-window columns need them).
        #[arg(long)]
        thesis_stages: bool,
        /// Also enroll each clip's person from its first frames, adapt the model to every
        /// frame and score the mesh's landmark vertices ("mesh_points") the same way.
        #[arg(long)]
        mesh: bool,
        #[command(flatten)]
        backend: Backend,
    },
}

impl Backend {
    fn choice(self) -> facecall::gpu::Choice {
        if self.cpu {
            facecall::gpu::Choice::Cpu
        } else {
            facecall::gpu::Choice::Gpu {
                software: self.software_adapter,
                all_gpu: self.all_gpu,
            }
        }
    }
}

fn kernels(b: Backend) -> anyhow::Result<Box<dyn Kernels>> {
    Ok(b.choice().kernels()?)
}

fn parse_camera(s: &str) -> anyhow::Result<CameraMode> {
    match s {
        "estimate" => Ok(CameraMode::Estimate),
        "still" => Ok(CameraMode::Still),
        _ => {
            let rest = s
                .strip_prefix("known:")
                .context("--camera: expected estimate, still or known:ALPHA,GAMMA")?;
            let (a, g) = rest
                .split_once(',')
                .context("--camera known: expected ALPHA,GAMMA")?;
            Ok(CameraMode::Known {
                alpha: a.trim().parse()?,
                gamma: g.trim().parse()?,
            })
        }
    }
}

fn print_score(name: &str, s: &eval::ClipScore) {
    let w = |k: &str| s.windows_ok.get(k).copied().unwrap_or(0.0) * 100.0;
    println!(
        "{:<22} {:>6} {:>6} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1}",
        name,
        s.frames,
        s.face_frames,
        s.face_recall * 100.0,
        s.nonface_correct * 100.0,
        s.head_ok * 100.0,
        w("eye_l"),
        w("eye_r"),
        w("nose"),
        w("mouth"),
        s.motion_head_ok * 100.0
    );
}

fn print_score_header() {
    println!(
        "{:<22} {:>6} {:>6} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7}",
        "clip",
        "frames",
        "faces",
        "face%",
        "noface%",
        "head%",
        "eye_l%",
        "eye_r%",
        "nose%",
        "mouth%",
        "mhead%"
    );
}

fn run() -> anyhow::Result<()> {
    dispatch(Cli::parse())
}

fn dispatch(cli: Cli) -> anyhow::Result<()> {
    facecall::analysis::set_default_landmarks(cli.tracker);
    let Some(cmd) = cli.cmd else {
        #[derive(Parser)]
        struct Defaults {
            #[command(flatten)]
            a: AppArgs,
        }
        return app(
            Defaults::parse_from(["facecall"]).a,
            facecall::ui::Start::Home,
        );
    };
    match cmd {
        Command::App(a) => app(a, facecall::ui::Start::Home)?,
        Command::Preview(a) => app(a, facecall::ui::Start::Preview)?,
        Command::Enroll {
            video,
            front,
            side,
            points,
            frames,
            output,
            overlay,
            backend,
        } => enroll(
            video,
            (front, side, points),
            frames,
            &output,
            overlay,
            backend,
        )?,
        Command::Synth {
            video,
            frames,
            out,
            eom,
            scale,
            dm_threshold,
            anchor,
            nose_anchor,
            templates,
            backend,
        } => synth(
            video,
            frames,
            out,
            eom,
            scale,
            dm_threshold,
            (anchor, nose_anchor),
            templates,
            backend,
        )?,
        Command::Encode {
            input,
            output,
            kbps,
            model,
            textures,
            train_frames,
            bases,
            frames,
            motion_coeffs,
            motion_step,
            no_refine,
            motion_basis,
            thresholds,
            no_fill,
            no_residual,
            loopback,
            reference,
            backend,
        } => {
            let k = kernels(backend)?;
            let input = input_or_sample(input, "encode: no input given, coding")?;
            if !(kbps.is_finite() && kbps > 0.0) {
                anyhow::bail!("--kbps must be a positive number");
            }
            let mode = match textures.as_str() {
                "blend" => facecall::codec::encoder::TextureMode::Blend,
                "seam" => facecall::codec::encoder::TextureMode::Seam,
                "hard" => facecall::codec::encoder::TextureMode::Hard,
                "off" => facecall::codec::encoder::TextureMode::Off,
                t => anyhow::bail!("--textures {t}: expected seam, blend, hard or off"),
            };
            let model = match model.as_deref().unwrap_or("auto") {
                "auto" => {
                    let mut src = capture::open_source(&input)?;
                    match facecall::model::enroll::video::enroll_video(k.as_ref(), src.as_mut(), 10)
                    {
                        Ok(e) => e.model,
                        Err(e) => {
                            eprintln!("encode: {e:#}; adapting the generic model instead");
                            facecall::model::FaceModel::generic()
                        }
                    }
                }
                m => load_model(m)?,
            };
            let from = facecall::codec::reference::reference_from(
                k.as_ref(),
                &input,
                parse_reference(&reference)?,
                frames,
            )?;
            let mut src = capture::open_source(&input)?;
            let an = facecall::codec::encoder::analyse(
                k.as_ref(),
                src.as_mut(),
                model,
                frames,
                from,
                true,
            )?;
            let mut cfg = facecall::codec::encoder::EncoderConfig::new(kbps);
            cfg.textures = mode;
            cfg.train_frames = train_frames;
            cfg.bases = bases;
            cfg.motion_coeffs = motion_coeffs;
            cfg.motion_step = motion_step;
            cfg.refine = !no_refine;
            cfg.motion_basis = parse_motion_basis(&motion_basis)?;
            cfg.thresholds = parse_thresholds(&thresholds)?.unwrap_or(cfg.thresholds);
            cfg.fill = !no_fill;
            cfg.residual = !no_residual;
            let mut src = capture::open_source(&input)?;
            let enc = facecall::codec::encoder::encode(k.as_ref(), &an, src.as_mut(), &cfg, true)?;
            let mut file = Vec::new();
            facecall::codec::fcv::write(&mut file, &enc.setup, &enc.frames)?;
            if let Some(d) = output.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(d).with_context(|| format!("{}", d.display()))?;
            }
            std::fs::write(&output, &file).with_context(|| format!("{}", output.display()))?;
            let fps = an.info.fps_num.max(1) as f64 / an.info.fps_den.max(1) as f64;
            let seconds = an.frames as f64 / fps;
            let bytes_setup = facecall::codec::fcv::record_len(&enc.setup) + 4;
            let bytes_frames = file.len() - bytes_setup;
            let r = &enc.report;
            eprintln!(
                "encode: {} frames ({} with a face) in {:.1} s; setup {bytes_setup} B (reference {} B, eigen textures {} B); motion {:.1} bit/frame, adds {:.2} px rms ({:.2} of it the basis), analysis by synthesis moves it {:.2} px rms; textures {:.1} bit/frame; peak {:.2} kbit/s over 1 s",
                an.frames, r.face_frames, an.seconds, r.setup_reference_bytes, r.setup_bases_bytes,
                r.motion_bits, r.motion_rms_px, r.motion_basis_rms_px, r.refine_shift_px, r.texture_bits, r.peak_kbps_1s
            );
            for (i, a) in facecall::codec::toi::AREAS.iter().enumerate() {
                eprintln!(
                    "encode:   {:<13} active in {:>4} frames, updated in {:>4} ({} as residuals)",
                    a.name(),
                    r.active[i],
                    r.sent[i],
                    r.residual_sent[i]
                );
            }
            if let Some(dir) = &loopback {
                let l = facecall::codec::loopback::run(
                    k.as_ref(),
                    renderer(backend),
                    &input,
                    &an,
                    &enc,
                    dir,
                )?;
                let q = &l.quality;
                eprintln!(
                    "encode: loopback: {} frames decoded ({} concealed) at {:.1} fps; face PSNR {:.2} dB, SSIM {:.4}, SNR {:.2} dB; frame PSNR {:.2}, SSIM {:.4}; wrote {}/decoded.y4m, side_by_side.png (frame {}), stats.json",
                    l.decode.frames, l.decode.concealed,
                    l.decode.frames as f64 / l.decode.seconds.max(1e-9),
                    q.face.psnr, q.face.ssim, q.face.snr, q.frame.psnr, q.frame.ssim,
                    dir.display(), l.frame
                );
            }
            println!(
                "{}",
                serde_json::json!({
                    "frames": an.frames,
                    "bytes_setup": bytes_setup,
                    "bytes_frames": bytes_frames,
                    "kbps": bytes_frames as f64 * 8.0 / seconds / 1000.0,
                    "kbps_total": file.len() as f64 * 8.0 / seconds / 1000.0,
                })
            );
        }
        Command::Decode {
            input,
            output,
            drop,
            backend,
        } => {
            let k = kernels(backend)?;
            let mut stream = facecall::codec::fcv::read_file(&input)?;
            if let Some(p) = drop {
                if !(0.0..=1.0).contains(&p) {
                    anyhow::bail!("--drop must be in 0..1");
                }
                stream.frames = facecall::codec::stream::drop_packets(&stream.frames, p, 1);
            }
            let setup = facecall::codec::setup::Setup::from_bytes(
                &facecall::codec::packet::open_setup(&stream.setup)?,
            )?;
            let (w, h, num, den) = (setup.width, setup.height, setup.fps_num, setup.fps_den);
            let mut out = capture::Y4mWriter::create(&output, w, h, num, den)?;
            let mut pts = 0u64;
            let stats = facecall::codec::stream::decode_stream(
                k.as_ref(),
                renderer(backend),
                &stream,
                &mut |img| {
                    let frame = capture::Frame {
                        width: w,
                        height: h,
                        pts,
                        rgba: img.into_raw(),
                    };
                    pts += 1;
                    out.write_frame(&frame)?;
                    Ok(())
                },
            )?;
            out.finish()?;
            if let Some(end) = facecall::codec::stream::describe_end(&stream, &stats) {
                eprintln!("decode: {}: {end}", input.display());
            }
            eprintln!(
                "decode: {} frames ({} concealed, {} damaged packets) in {:.1} s ({:.1} fps) -> {}",
                stats.frames,
                stats.concealed,
                stats.damaged,
                stats.seconds,
                stats.frames as f64 / stats.seconds.max(1e-9),
                output.display()
            );
        }
        Command::Call(args) => call(args)?,
        Command::Compare {
            recording,
            original,
            from,
            skip,
            looped,
            landmarks,
        } => {
            let q = facecall::codec::bench::compare(
                &recording,
                &original,
                from,
                skip,
                looped,
                landmarks.as_deref(),
            )?;
            println!("{}", serde_json::to_string(&q)?);
        }
        Command::BenchCodec {
            input,
            kbps,
            landmarks,
            no_baselines,
            loss,
            ablation,
            frames,
            train_frames,
            no_refine,
            thresholds,
            no_fill,
            no_residual,
            motion_basis,
            motion_coeffs,
            motion_step,
            reference,
            workdir,
            json,
            backend,
        } => {
            let k = kernels(backend)?;
            let opts = facecall::codec::bench::BenchOptions {
                rates: kbps,
                landmarks,
                baselines: !no_baselines,
                loss,
                ablation,
                frames,
                workdir,
                train_frames,
                no_refine,
                thresholds: parse_thresholds(&thresholds)?,
                fill: !no_fill,
                residual: !no_residual,
                motion_basis: parse_motion_basis(&motion_basis)?,
                motion_coeffs,
                motion_step,
                typical_reference: parse_reference(&reference)?,
            };
            let rows = facecall::codec::bench::run(
                k.as_ref(),
                renderer(backend),
                &input,
                &opts,
                &mut |r| {
                    eprintln!(
                        "bench-codec: {} @ {} kbit/s: face SSIM {:.4}",
                        r.codec, r.target_kbps, r.quality.face.ssim
                    );
                },
            )?;
            facecall::codec::bench::print_table(&rows);
            if let Some(j) = json {
                std::fs::write(&j, serde_json::to_string_pretty(&rows)?)
                    .with_context(|| format!("{}", j.display()))?;
            }
        }
        Command::Info { software_adapter } => {
            let ctx =
                std::sync::Arc::new(facecall::gpu::context::GpuContext::new(software_adapter)?);
            println!("{}", ctx.describe());
            // The routing the analysis would settle on for a 640x480 camera.
            let routed =
                facecall::gpu::RoutedKernels::new(facecall::gpu::dispatch::GpuKernels::new(ctx)?);
            routed.calibrate(640, 480);
            println!(
                "routing at 640x480 (measured, best of {} calls a route):\n{}",
                facecall::gpu::routed::TRIALS,
                routed.describe_routing()
            );
        }
        Command::Analyze {
            input,
            json,
            debug_dir,
            frames,
            focal,
            theta,
            camera,
            no_prior,
            raw_points,
            thesis_stages,
            model,
            backend,
        } => {
            let k = kernels(backend)?;
            let input = input_or_sample(input, "analyze: no input given, running on")?;
            let thesis_stages = thesis_stages || debug_dir.is_some();
            let model = match model.as_deref() {
                Some("auto") => {
                    let mut src = capture::open_source(&input)?;
                    match facecall::model::enroll::video::enroll_video(k.as_ref(), src.as_mut(), 10)
                    {
                        Ok(e) => {
                            eprintln!(
                                "analyze: enrolled the face from frame {} (as `facecall enroll` would)",
                                e.frame_index
                            );
                            Some(e.model)
                        }
                        Err(e) => {
                            eprintln!("analyze: {e:#}; adapting the generic model instead");
                            Some(facecall::model::FaceModel::generic())
                        }
                    }
                }
                Some(m) => Some(load_model(m)?),
                None => None,
            };
            let renderer = match (&model, debug_dir.is_some()) {
                (Some(_), true) => renderer(backend),
                _ => None,
            };
            let src = capture::open_source(&input)?;
            // Files: every frame is analysed. Cameras: through the drop-oldest capture thread.
            let mut dropped = None;
            let mut src: Box<dyn capture::FrameSource> = if src.is_live() {
                let live = LiveSource::new(src);
                dropped = Some(live.dropped_counter());
                Box::new(live)
            } else {
                src
            };
            let opts = AnalyzeOptions {
                json,
                debug_dir,
                max_frames: frames,
                focal,
                theta,
                camera: camera.as_deref().map(parse_camera).transpose()?,
                no_prior,
                raw_points,
                thesis_stages,
                tracker: None,
                progress: true,
                model,
                renderer,
            };
            let s = analyze_source(k.as_ref(), src.as_mut(), &opts)?;
            if let Some(d) = dropped {
                eprintln!(
                    "analyze: {} camera frames dropped while the analysis was busy",
                    d.load(std::sync::atomic::Ordering::Relaxed)
                );
            }
            let faces = s.records.iter().filter(|r| r.face).count();
            eprintln!(
                "analyze: {} frames in {:.1} s ({:.1} fps) on {}; face in {} frames",
                s.records.len(),
                s.seconds,
                s.records.len() as f64 / s.seconds.max(1e-9),
                k.name(),
                faces
            );
            eprintln!("analyze: mean per frame: {}", s.mean_times);
            if let Some(r) = k.routing().filter(|r| !r.is_empty()) {
                eprintln!("analyze: kernel routing:\n{r}");
            }
        }
        Command::Score {
            ours,
            reference,
            against,
        } => {
            let a = eval::read_jsonl(&ours)?;
            if let Some(r) = reference {
                let s = eval::score(&a, &eval::read_jsonl(&r)?);
                print_score_header();
                print_score(&ours.display().to_string(), &s);
            } else if let Some(b) = against {
                let (d, f) = eval::compare(&a, &eval::read_jsonl(&b)?);
                println!(
                    "max box / point difference {d:.2} px; frames whose face decision differs: {f}"
                );
            } else {
                anyhow::bail!("score: give --reference REF.jsonl or --against OTHER.jsonl");
            }
        }
        Command::Eval {
            data,
            only,
            out,
            no_prior,
            raw_points,
            thesis_stages,
            mesh,
            backend,
        } => {
            let k = kernels(backend)?;
            let clips = data.join("clips");
            let mut names: Vec<String> = std::fs::read_dir(&clips)
                .with_context(|| format!("{}", clips.display()))?
                .filter_map(|e| e.ok())
                .filter_map(|e| {
                    e.file_name()
                        .to_str()
                        .and_then(|n| n.strip_suffix(".y4m"))
                        .map(str::to_string)
                })
                .filter(|n| only.as_ref().is_none_or(|o| n.contains(o.as_str())))
                .collect();
            names.sort();
            if let Some(o) = &out {
                std::fs::create_dir_all(o)?;
            }
            println!("backend: {}", k.name());
            print_score_header();
            let mut landmarks = Vec::new();
            let mut mesh_landmarks = Vec::new();
            for n in names {
                let reference = data.join("landmarks").join(format!("{n}.ref.jsonl"));
                if !reference.exists() {
                    eprintln!("{n}: no reference landmarks, skipped");
                    continue;
                }
                let json = out
                    .as_ref()
                    .map(|o| o.join(format!("{n}.jsonl")))
                    .unwrap_or_else(|| {
                        std::env::temp_dir()
                            .join(format!("facecall-eval-{n}-{}.jsonl", std::process::id()))
                    });
                let clip = clips
                    .join(format!("{n}.y4m"))
                    .to_string_lossy()
                    .into_owned();
                let model = if mesh {
                    let mut src = capture::open_source(&clip)?;
                    match facecall::model::enroll::video::enroll_video(k.as_ref(), src.as_mut(), 10)
                    {
                        Ok(e) => Some(e.model),
                        Err(e) => {
                            eprintln!("  {n}: no model ({e:#}); the generic one adapts instead");
                            Some(facecall::model::FaceModel::generic())
                        }
                    }
                } else {
                    None
                };
                let mut src = capture::open_source(&clip)?;
                let opts = AnalyzeOptions {
                    json: Some(json.clone()),
                    no_prior,
                    raw_points,
                    thesis_stages,
                    model,
                    ..Default::default()
                };
                let s = analyze_source(k.as_ref(), src.as_mut(), &opts)?;
                let (ours, refs) = (eval::read_jsonl(&json)?, eval::read_jsonl(&reference)?);
                let score = eval::score(&ours, &refs);
                print_score(&n, &score);
                landmarks.push((n.clone(), eval::score_landmarks(&ours, &refs)));
                if mesh {
                    let as_points = eval::with_points_from(&ours, "mesh_points");
                    mesh_landmarks.push((n.clone(), eval::score_landmarks(&as_points, &refs)));
                }
                eprintln!(
                    "  {n}: {:.1} fps",
                    s.records.len() as f64 / s.seconds.max(1e-9)
                );
                if out.is_none() {
                    let _ = std::fs::remove_file(&json);
                }
            }
            print_landmarks("landmarks (NME)", &landmarks);
            if mesh {
                print_landmarks("mesh_points (NME)", &mesh_landmarks);
            }
        }
    }
    Ok(())
}

/// The landmark table: NME per group, over all group points, jitter against the reference's,
/// and the mean over the single-face clips (the bars of the templates issue).
fn print_landmarks(title: &str, rows: &[(String, eval::LandmarkScore)]) {
    print!("\n{:<22} {:>7}", title, "frames");
    for (g, _) in eval::LANDMARK_GROUPS.iter() {
        print!(" {:>10}", g);
    }
    println!(
        " {:>7} {:>7} {:>8} {:>7}",
        "all", "px", "reported", "jitter×"
    );
    let single: Vec<_> = rows
        .iter()
        .filter(|(n, _)| !n.starts_with("mother_daughter") && !n.starts_with("men_"))
        .collect();
    for (n, s) in rows {
        print!("{:<22} {:>3}/{:<3}", n, s.scored_frames, s.ref_frames);
        for (g, _) in eval::LANDMARK_GROUPS.iter() {
            print!(" {:>10.4}", s.nme.get(*g).copied().unwrap_or(f64::NAN));
        }
        println!(
            " {:>7.4} {:>7.2} {:>8.4} {:>7.2}",
            s.nme_all,
            s.px_all,
            s.nme_reported,
            s.jitter / s.jitter_ref.max(1e-12)
        );
    }
    if single.is_empty() {
        return;
    }
    let avg = |f: &dyn Fn(&eval::LandmarkScore) -> f64| {
        let v: Vec<f64> = single
            .iter()
            .map(|(_, s)| f(s))
            .filter(|x| x.is_finite())
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    print!("{:<22} {:>7}", "mean, single-face", "");
    for (g, _) in eval::LANDMARK_GROUPS.iter() {
        print!(
            " {:>10.4}",
            avg(&|s| s.nme.get(*g).copied().unwrap_or(f64::NAN))
        );
    }
    println!(
        " {:>7.4} {:>7.2} {:>8.4} {:>7.2}",
        avg(&|s| s.nme_all),
        avg(&|s| s.px_all),
        avg(&|s| s.nme_reported),
        avg(&|s| s.jitter / s.jitter_ref.max(1e-12))
    );
}

/// `input`, or the sample clip with a line saying so.
fn input_or_sample(input: Option<String>, what: &str) -> anyhow::Result<String> {
    if let Some(i) = input {
        return Ok(i);
    }
    let sample = capture::sample_clip()?;
    eprintln!("{what} the sample clip {}", sample.display());
    Ok(sample.to_string_lossy().into_owned())
}

fn parse_reference(s: &str) -> anyhow::Result<bool> {
    match s {
        "typical" => Ok(true),
        "first" => Ok(false),
        _ => anyhow::bail!("--reference {s}: expected typical or first"),
    }
}

fn parse_motion_basis(s: &str) -> anyhow::Result<facecall::codec::motion::MotionBasis> {
    match s {
        "au" => Ok(facecall::codec::motion::MotionBasis::ActionUnits),
        "pca" => Ok(facecall::codec::motion::MotionBasis::Pca),
        m => anyhow::bail!("--motion-basis {m}: expected au or pca"),
    }
}

fn parse_thresholds(t: &[f32]) -> anyhow::Result<Option<[f32; 9]>> {
    match t.len() {
        0 => Ok(None),
        1 => Ok(Some([t[0]; 9])),
        9 => {
            let mut a = [0.0; 9];
            a.copy_from_slice(t);
            Ok(Some(a))
        }
        n => anyhow::bail!("--thresholds takes one value or nine, not {n}"),
    }
}

fn load_model(spec: &str) -> anyhow::Result<facecall::model::FaceModel> {
    if spec == "generic" {
        return Ok(facecall::model::FaceModel::generic());
    }
    facecall::model::FaceModel::load(std::path::Path::new(spec))
}

fn renderer(b: Backend) -> Option<std::sync::Arc<facecall::render::MeshRenderer>> {
    b.choice().renderer()
}

fn open_clip(video: Option<String>) -> anyhow::Result<Box<dyn capture::FrameSource>> {
    let input = match video {
        Some(v) => v,
        None => capture::sample_clip()?.to_string_lossy().into_owned(),
    };
    Ok(capture::open_source(&input)?)
}

fn eom_order(eom: Option<&str>, k: &dyn Kernels) -> anyhow::Result<EomOrder> {
    match eom {
        Some("sequential") => Ok(EomOrder::Sequential),
        Some("coloured") | Some("colored") => Ok(EomOrder::Coloured),
        Some(o) => anyhow::bail!("--eom: expected sequential or coloured, not {o:?}"),
        None if k.name() == "cpu" => Ok(EomOrder::Sequential),
        None => Ok(EomOrder::Coloured),
    }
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

fn enroll(
    video: Option<String>,
    (front, side, points): (Option<PathBuf>, Option<PathBuf>, FrontPoints),
    frames: usize,
    output: &std::path::Path,
    overlay: Option<PathBuf>,
    backend: Backend,
) -> anyhow::Result<()> {
    let k = kernels(backend)?;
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
            let e = facecall::model::enroll::video::enroll_video(k.as_ref(), src.as_mut(), frames)?;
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
    model.save(output)?;
    eprintln!(
        "enroll: wrote {} ({} vertices, texture {}x{})",
        output.display(),
        model.positions.len(),
        model.texture.width(),
        model.texture.height()
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn synth(
    video: Option<String>,
    frames: usize,
    out: Option<PathBuf>,
    eom: Option<String>,
    scale: u32,
    dm_threshold: Option<f32>,
    (anchor, nose_anchor): (Option<f32>, Option<f32>),
    templates: bool,
    backend: Backend,
) -> anyhow::Result<()> {
    use facecall::model::adapt::Adapter;
    use facecall::model::synth::{evaluate, Synthesizer};
    use std::io::Write;
    let k = kernels(backend)?;
    let order = eom_order(eom.as_deref(), k.as_ref())?;
    let mut src = open_clip(video)?;
    let e = facecall::model::enroll::video::enroll_video(k.as_ref(), src.as_mut(), 10)?;
    let renderer = renderer(backend);
    if !(1..=4).contains(&scale) {
        anyhow::bail!("--scale: 1 to 4");
    }
    // The base pose maps the normalised model onto the enrollment frame.
    let mut base = {
        let a = Adapter::new(e.model.clone(), order);
        a.adapt(
            k.as_ref(),
            &facecall::model::synth::luma(&e.frame),
            facecall::model::adapt::Targets::Points(&e.points),
        )
        .context("the enrolled model does not fit its own frame")?
        .pose
    };
    let s = scale as f32;
    // Pixel centres at integers: x' = s x + (s - 1) / 2.
    let off = 0.5 * (s - 1.0);
    base.tx = base.tx * s + off;
    base.ty = base.ty * s + off;
    base.sx *= s;
    base.sy *= s;
    base.sz *= s;
    let background = image::imageops::resize(
        &e.frame,
        e.frame.width() * scale,
        e.frame.height() * scale,
        image::imageops::FilterType::Triangle,
    );
    let synth = Synthesizer {
        model: &e.model,
        base,
        background,
        frames,
        renderer: renderer.as_deref(),
    };
    let mut adapter = Adapter::new(e.model.clone(), order);
    if let Some(t) = dm_threshold {
        adapter.dm.v_threshold = t;
        adapter.dm.a_threshold = t;
    }
    if let Some(a) = anchor {
        adapter.anchor = a;
    }
    if let Some(a) = nose_anchor {
        adapter.nose_anchor = a;
    }
    let mut writers = match &out {
        Some(dir) => {
            std::fs::create_dir_all(dir)?;
            let (w, h) = synth.background.dimensions();
            Some((
                capture::Y4mWriter::create(dir.join("synthetic.y4m"), w, h, 25, 1)?,
                std::io::BufWriter::new(std::fs::File::create(dir.join("truth.jsonl"))?),
                std::io::BufWriter::new(std::fs::File::create(dir.join("adapted.jsonl"))?),
            ))
        }
        None => None,
    };
    let (errors, stats) = evaluate(k.as_ref(), &synth, &adapter, |t, f, a| {
        if let Some((y4m, truth, adapted)) = writers.as_mut() {
            y4m.write_frame(&capture::Frame {
                width: f.image.width(),
                height: f.image.height(),
                pts: t as u64,
                rgba: f.image.as_raw().clone(),
            })?;
            let v: Vec<[f32; 3]> = f.truth.iter().map(|p| p.to_array()).collect();
            serde_json::to_writer(&mut *truth, &serde_json::json!({"frame": t, "vertices": v}))?;
            truth.write_all(b"\n")?;
            if let Some(a) = a {
                let v: Vec<[f32; 3]> = a.vertices.iter().map(|p| p.to_array()).collect();
                serde_json::to_writer(
                    &mut *adapted,
                    &serde_json::json!({"frame": t, "pose": a.pose, "vertices": v, "stats": a.stats}),
                )?;
                adapted.write_all(b"\n")?;
            }
        }
        Ok(())
    })?;
    if let Some((y4m, mut truth, mut adapted)) = writers {
        y4m.finish()?;
        truth.flush()?;
        adapted.flush()?;
    }
    println!(
        "synthetic sequence: {frames} frames of {} (model from frame {}), {} on {}",
        src.info().description,
        e.frame_index,
        match order {
            EomOrder::Sequential => "EOM sequential (thesis order)",
            EomOrder::Coloured => "EOM graph-coloured",
        },
        k.name()
    );
    println!(
        "{:<14} {:>10} {:>10} {:>10}",
        "region", "coarse px", "fine px", "vertex-frames"
    );
    for (label, c, f, n) in errors.table() {
        println!("{label:<14} {c:>10.4} {f:>10.4} {n:>10}");
    }
    let n = stats.len().max(1) as f32;
    let mean = |f: &dyn Fn(&facecall::model::adapt::AdaptStats) -> f32| {
        stats.iter().map(f).sum::<f32>() / n
    };
    println!(
        "per frame: DM {:.0} steps {:.1} ms, EOM {:.0} rounds {:.0} moves {:.1} ms; energy global {:.0} -> coarse {:.0} -> fine {:.0}",
        mean(&|s| s.dm_steps as f32),
        mean(&|s| s.dm_ms),
        mean(&|s| s.eom_rounds as f32),
        mean(&|s| s.eom_moves as f32),
        mean(&|s| s.eom_ms),
        mean(&|s| s.energy[0]),
        mean(&|s| s.energy[1]),
        mean(&|s| s.energy[2]),
    );
    if templates {
        let (errors, found) =
            facecall::model::synth::evaluate_with_templates(k.as_ref(), &synth, &adapter);
        println!(
            "\nwhole pipeline (templates on the rendered frames, nothing known): {found} of {frames} frames adapted; error over every vertex"
        );
        println!(
            "{:<14} {:>10} {:>10} {:>10}",
            "region", "coarse px", "fine px", "vertex-frames"
        );
        for (label, c, f, n) in errors.table() {
            println!("{label:<14} {c:>10.4} {f:>10.4} {n:>10}");
        }
    }
    Ok(())
}

#[derive(Args)]
struct CallArgs {
    /// The listener's CODE@HOST:PORT (omit with --listen).
    target: Option<String>,
    /// Wait for a caller on [ADDR:]PORT (port 0: any free port).
    #[arg(long, conflicts_with = "target")]
    listen: Option<String>,
    /// No window: the input clip plays as the camera and the other side is recorded (without
    /// it, the call opens in the app's window when there is a display).
    #[arg(long)]
    headless: bool,
    /// A .y4m clip to send as the camera (default: the sample clip in assets/), or a
    /// stream from `encode` (.fcv) to send as coded, at its own frame rate.
    #[arg(long)]
    input: Option<String>,
    /// Record every frame shown of the other person to this .y4m.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Target rate of the frame packets, kbit/s (lowered when the path carries less).
    #[arg(long, default_value_t = 8.0)]
    kbps: f32,
    /// Hang up after this many captured frames.
    #[arg(long)]
    frames: Option<u64>,
    /// A simulated bad network under QUIC, e.g. loss=0.2,reorder=0.05,jitter=100ms,
    /// delay=80ms,dup=0.01,blackout=10s+3s,rate=3kbit@20s,queue=300ms.
    #[arg(long)]
    impair: Option<String>,
    /// Replay the clip slower than its own rate (0.01..1), so a machine too slow for
    /// real time codes every frame; the coder still codes at the clip's rate.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Start the clip over at its end (a short clip for a long call).
    #[arg(long = "loop")]
    looped: bool,
    /// Face frames the coder trains its bases on before the call starts.
    #[arg(long, default_value_t = 40)]
    train_frames: usize,
    /// The face model: a .fcm from `enroll`, "generic", or "auto" (enrolled from the
    /// input's first frames; the default).
    #[arg(long)]
    model: Option<String>,
    /// Seed of the simulated network.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Frames a datagram may carry: 2 (the default) halves QUIC's per-packet cost at
    /// the price of up to a frame period of waiting; 1 sends each frame at once.
    #[arg(long, default_value_t = facecall::net::headless::DEFAULT_BUNDLE)]
    bundle: usize,
    #[command(flatten)]
    backend: Backend,
}

/// `[ADDR:]PORT` -> a socket address (all interfaces when only a port is given).
fn call(a: CallArgs) -> anyhow::Result<()> {
    use facecall::net::headless::{dial, listen, Side};
    if !(a.kbps.is_finite() && a.kbps > 0.0) {
        anyhow::bail!("--kbps must be a positive number");
    }
    let display = has_display();
    if !a.headless && !display {
        eprintln!("call: no display; running headless (the other side is recorded with --record)");
    }
    if !a.headless && display {
        if a.input
            .as_deref()
            .is_some_and(|i| i.to_ascii_lowercase().ends_with(".fcv"))
        {
            anyhow::bail!("call: a coded stream (.fcv) is sent with --headless; the window sends a camera or a clip");
        }
        let link = facecall::net::link::LinkConfig {
            impair: match &a.impair {
                Some(s) => facecall::net::impair::Impairment::parse(s)?,
                None => Default::default(),
            },
            seed: a.seed,
            ..Default::default()
        };
        let opts = facecall::ui::AppOptions {
            start: facecall::ui::Start::Home,
            input: a.input.map(PathBuf::from),
            model_path: a
                .model
                .filter(|m| m != "generic" && m != "auto")
                .map(PathBuf::from),
            listen: a.listen,
            dial: a.target,
            train_frames: Some(a.train_frames.max(1)),
            kbps: Some(a.kbps),
            gpu_compute: a.backend.cpu.then_some(false),
            link,
            launched: LAUNCHED.get().copied(),
            ..Default::default()
        };
        return facecall::ui::run(opts, a.backend.software_adapter, None);
    }
    let input = input_or_sample(a.input, "call: no --input given, sending")?;
    let mut side = Side::new(input.clone());
    side.record = a.record;
    side.kbps = a.kbps;
    side.frames = a.frames;
    side.speed = a.speed;
    side.looped = a.looped;
    side.train_frames = a.train_frames.max(1);
    side.compute = a.backend.choice();
    side.link.seed = a.seed;
    side.bundle = a.bundle.clamp(1, 8);
    if let Some(spec) = &a.impair {
        side.link.impair = facecall::net::impair::Impairment::parse(spec)?;
    }
    side.model = match a.model.as_deref().unwrap_or(if input.ends_with(".fcv") {
        "generic"
    } else {
        "auto"
    }) {
        "auto" => {
            let k = kernels(a.backend)?;
            let mut src = capture::open_source(&input)?;
            match facecall::model::enroll::video::enroll_video(k.as_ref(), src.as_mut(), 10) {
                Ok(e) => e.model,
                Err(e) => {
                    eprintln!("call: {e:#}; adapting the generic model instead");
                    facecall::model::FaceModel::generic()
                }
            }
        }
        m => load_model(m)?,
    };
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let report = rt.block_on(async {
        let s2 = stop.clone();
        tokio::spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                eprintln!("call: hanging up");
                s2.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        });
        match (&a.listen, &a.target) {
            (Some(l), _) => {
                let addr = facecall::net::link::parse_listen(l)?;
                listen(&side, addr, None, Some(stop.clone()), |bound, code| {
                    println!(
                        "{}",
                        serde_json::json!({"listening": bound.to_string(), "code": code.to_string()})
                    );
                    let host = if bound.ip().is_unspecified() {
                        facecall::net::link::outward_ip().unwrap_or(bound.ip())
                    } else {
                        bound.ip()
                    };
                    eprintln!(
                        "call: waiting for the other person. Give them: facecall call {code}@{}",
                        std::net::SocketAddr::new(host, bound.port())
                    );
                })
                .await
            }
            (None, Some(t)) => {
                let (code, addr) = facecall::net::link::parse_peer(t)?;
                eprintln!("call: calling {addr}");
                dial(&side, &code, addr, None, Some(stop.clone())).await
            }
            (None, None) => anyhow::bail!("call: give CODE@HOST:PORT to call, or --listen PORT"),
        }
    })?;
    eprintln!(
        "call: {} after {:.1} s: sent {} frames, received {} ({} concealed, {:.1} % lost), \
         {:.2} kbit/s media, {:.2} kbit/s on the wire, RTT {:.1} ms",
        report.ended,
        report.seconds,
        report.sent_frames,
        report.received_frames,
        report.concealed_frames,
        100.0 * report.loss,
        report.kbps_media,
        report.kbps_wire,
        report.rtt_ms
    );
    println!("{}", report.json_line());
    match report.ended.exit_code() {
        0 => Ok(()),
        code => Err(Exit(code).into()),
    }
}

/// A command that has said why it failed and ends with this exit code (a failed call: its
/// report is already out).
#[derive(Debug)]
struct Exit(i32);

impl std::fmt::Display for Exit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "exit code {}", self.0)
    }
}

impl std::error::Error for Exit {}

/// When the process started (the app counts its start-up from here).
static LAUNCHED: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();

fn main() {
    LAUNCHED.get_or_init(std::time::Instant::now);
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    if let Err(e) = run() {
        if let Some(Exit(code)) = e.downcast_ref::<Exit>() {
            std::process::exit(*code);
        }
        eprintln!("facecall: {e:#}");
        std::process::exit(1);
    }
}
