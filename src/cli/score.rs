//! `facecall score`: `analyze` output against reference landmarks, or two runs compared.

use std::path::PathBuf;

use clap::Args;
use facecall::analysis::eval;

use super::eval::{print_score, print_score_header};

#[derive(Args)]
pub struct ScoreArgs {
    /// Our JSON lines.
    ours: PathBuf,
    /// Reference landmarks (`<clip>.ref.jsonl`).
    #[arg(long, conflicts_with = "against")]
    reference: Option<PathBuf>,
    /// Another run of `analyze` to compare boxes with (e.g. GPU vs CPU).
    #[arg(long)]
    against: Option<PathBuf>,
}

impl ScoreArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let a = eval::read_jsonl(&self.ours)?;
        if let Some(r) = self.reference {
            let s = eval::score(&a, &eval::read_jsonl(&r)?);
            print_score_header();
            print_score(&self.ours.display().to_string(), &s);
        } else if let Some(b) = self.against {
            let (d, f) = eval::compare(&a, &eval::read_jsonl(&b)?);
            println!(
                "max box / point difference {d:.2} px; frames whose face decision differs: {f}"
            );
        } else {
            anyhow::bail!("score: give --reference REF.jsonl or --against OTHER.jsonl");
        }
        Ok(())
    }
}
