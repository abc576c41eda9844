//! The command line: one file a command, each an `Args` struct with `run()`; this module
//! parses and dispatches.

mod analyze;
mod app;
mod bench_codec;
mod call;
mod common;
mod compare;
mod decode;
mod echo;
mod encode;
mod enroll;
mod eval;
mod info;
mod relay;
mod score;
mod synth;
mod voice;

use clap::{Parser, Subcommand};

pub use common::{Exit, LAUNCHED};

#[derive(Parser)]
#[command(
    name = "facecall",
    version,
    about = "Model-based face videophone (Yin 2000): with no command, the desktop app"
)]
pub struct Cli {
    #[command(subcommand)]
    cmd: Option<Command>,
    /// Where the face's points come from: "net" (the learned face-mesh regressor, default) or
    /// "templates" (the thesis's deformable templates, §3.4).
    #[arg(long, global = true, default_value = "net")]
    tracker: facecall::analysis::LandmarkSource,
}

#[derive(Subcommand)]
enum Command {
    /// Track the head and locate the facial organs, one JSON object a frame.
    Analyze(analyze::AnalyzeArgs),
    /// Build a person's face model (.fcm): from the first frames of a frontal clip
    /// (`--video`), or from a front and a profile photo (`--front`, `--side`, thesis ch. 2).
    Enroll(enroll::EnrollArgs),
    /// The synthetic sequence of thesis Experiment II: a real face's texture on its model,
    /// deformed by known expressions and head motion, rendered, adapted; prints Table 4.1.
    Synth(synth::SynthArgs),
    /// Code a clip as facecall packets (.fcv): the setup (reference frame, face model,
    /// bases) and one packet a frame. Prints a final JSON line with the sizes and rates.
    Encode(encode::EncodeArgs),
    /// Decode an .fcv stream to a .y4m of the original's size and frame count.
    Decode(decode::DecodeArgs),
    /// A call: `--listen [ADDR:]PORT` waits for one caller and prints the pairing code;
    /// `CODE@HOST:PORT` calls. Each side sends its own face and shows the other's.
    Call(call::CallArgs),
    /// The desktop app: self view, loopback preview, enrollment, calls, live stats.
    App(app::AppArgs),
    /// The desktop app, opened into the loopback preview: your face encoded and decoded side
    /// by side at the chosen bitrate.
    Preview(app::AppArgs),
    /// Scores a recording (a call's, a decode's) against the clip it shows: PSNR-Y, SSIM-Y
    /// and the thesis SNR over the whole frame and, with reference landmarks, the face.
    Compare(compare::CompareArgs),
    /// facecall against H.264 and AV1 (ffmpeg) at the same total bytes: PSNR-Y, SSIM-Y and
    /// the thesis's SNR over the face and the whole frame.
    BenchCodec(bench_codec::BenchCodecArgs),
    /// A Media over QUIC relay (moq-relay, in this process) for room calls: prints
    /// {"relay": "ADDR:PORT"} first. `--cluster-root` joins another relay's cluster.
    Relay(relay::RelayArgs),
    /// Print the GPU adapter in use, its backend and limits, and the kernel routing.
    Info(info::InfoArgs),
    /// Score `analyze` output against reference landmarks, or compare two runs.
    Score(score::ScoreArgs),
    /// Run `analyze` on every clip in DATA/clips and score it against DATA/landmarks.
    Eval(eval::EvalArgs),
    /// Speech through the voice path alone (Opus, a simulated network, the play-out buffer)
    /// into a WAV: what the other side of a call would hear.
    Voice(voice::VoiceArgs),
    /// The echo canceller on a simulated laptop call: the near talker plus the far talker
    /// through a room into the microphone; writes the cleaned capture, prints the ERLE.
    Echo(echo::EchoArgs),
}

impl Cli {
    pub fn run(self) -> anyhow::Result<()> {
        facecall::analysis::set_default_landmarks(self.tracker);
        let Some(cmd) = self.cmd else {
            return app::AppArgs::defaults().run(facecall::ui::Start::Home);
        };
        match cmd {
            Command::Analyze(a) => a.run(),
            Command::Enroll(a) => a.run(),
            Command::Synth(a) => a.run(),
            Command::Encode(a) => a.run(),
            Command::Decode(a) => a.run(),
            Command::Call(a) => a.run(),
            Command::App(a) => a.run(facecall::ui::Start::Home),
            Command::Preview(a) => a.run(facecall::ui::Start::Preview),
            Command::Compare(a) => a.run(),
            Command::BenchCodec(a) => a.run(),
            Command::Relay(a) => a.run(),
            Command::Info(a) => a.run(),
            Command::Score(a) => a.run(),
            Command::Eval(a) => a.run(),
            Command::Voice(a) => a.run(),
            Command::Echo(a) => a.run(),
        }
    }
}
