//! `facecall compare`: a recording scored against the clip it shows.

use std::path::PathBuf;

use clap::Args;

#[derive(Args)]
pub struct CompareArgs {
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
}

impl CompareArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let q = facecall::codec::score::compare(
            &self.recording,
            &self.original,
            self.from,
            self.skip,
            self.looped,
            self.landmarks.as_deref(),
        )?;
        println!("{}", serde_json::to_string(&q)?);
        Ok(())
    }
}
