//! `facecall decode`: an .fcv stream back to a .y4m, as the receiver shows it.

use std::path::PathBuf;

use clap::Args;
use facecall::capture;
use facecall::codec::{fcv, packet, setup::Setup, stream};

use super::common::Backend;

#[derive(Args)]
pub struct DecodeArgs {
    input: PathBuf,
    #[arg(short, long)]
    output: PathBuf,
    /// Drop this share of the frame packets first (a loss test; fixed seed).
    #[arg(long)]
    drop: Option<f64>,
    #[command(flatten)]
    backend: Backend,
}

impl DecodeArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let k = self.backend.kernels()?;
        let mut s = fcv::read_file(&self.input)?;
        if let Some(p) = self.drop {
            if !(0.0..=1.0).contains(&p) {
                anyhow::bail!("--drop must be in 0..1");
            }
            s.frames = stream::drop_packets(&s.frames, p, 1);
        }
        let setup = Setup::from_bytes(&packet::open_setup(&s.setup)?)?;
        let (w, h, num, den) = (setup.width, setup.height, setup.fps_num, setup.fps_den);
        let mut out = capture::Y4mWriter::create(&self.output, w, h, num, den)?;
        let mut pts = 0u64;
        let stats = stream::decode_stream(k.as_ref(), self.backend.renderer(), &s, &mut |img| {
            let frame = capture::Frame {
                width: w,
                height: h,
                pts,
                rgba: img.into_raw(),
            };
            pts += 1;
            out.write_frame(&frame)?;
            Ok(())
        })?;
        out.finish()?;
        if let Some(end) = stream::describe_end(&s, &stats) {
            eprintln!("decode: {}: {end}", self.input.display());
        }
        eprintln!(
            "decode: {} frames ({} concealed, {} damaged packets) in {:.1} s ({:.1} fps) -> {}",
            stats.frames,
            stats.concealed,
            stats.damaged,
            stats.seconds,
            stats.frames as f64 / stats.seconds.max(1e-9),
            self.output.display()
        );
        Ok(())
    }
}
