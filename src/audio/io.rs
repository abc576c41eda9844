//! Where a call's sound comes from and goes to, behind two small traits the call loop polls:
//! a microphone or a speech file replayed as one, a loudspeaker or a recording. The files
//! keep time by the caller's clock (µs), so a headless call hears and records in real time.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::{FRAME_MS, FRAME_SAMPLES, SAMPLE_RATE};

const FRAME_US: u64 = FRAME_MS as u64 * 1000;

/// Captured sound, 20 ms at a time.
pub trait VoiceSource: Send {
    /// The next whole frame captured by `now_us` (call again until None).
    fn next_frame(&mut self, now_us: u64) -> Option<Vec<f32>>;
    /// The source has ended (a file played through without `--loop`).
    fn ended(&self) -> bool {
        false
    }
}

/// Sound to be heard, 20 ms at a time.
pub trait VoiceSink: Send {
    /// Whether the device wants its next frame by `now_us`.
    fn wants(&mut self, now_us: u64) -> bool;
    /// How long from now until a frame handed over now is heard.
    fn latency_us(&self) -> u64 {
        0
    }
    /// One frame: `seq` the sender's frame it stands for (None: silence the player added to
    /// grow its buffer, which a recording leaves out to stay in line with the sender's).
    fn play(&mut self, seq: Option<u64>, samples: &[f32]) -> Result<()>;
    /// The call is over: what was handed over is written out.
    fn finish(&mut self) -> Result<()> {
        Ok(())
    }
}

/// A device's 20-ms clock kept from the caller's: due once per frame period from the first
/// look (a loudspeaker that is not there still keeps the call's time).
#[derive(Default)]
pub struct FrameClock {
    next_us: Option<u64>,
}

impl FrameClock {
    /// Whether a frame is due by `now` (one per call: ask again until false).
    pub fn due(&mut self, now_us: u64) -> bool {
        let next = *self.next_us.get_or_insert(now_us);
        if now_us >= next {
            self.next_us = Some(next + FRAME_US);
            true
        } else {
            false
        }
    }

    /// Start again from the next look (a real device took over the timing meanwhile).
    pub fn reset(&mut self) {
        self.next_us = None;
    }
}

/// A speech file replayed as a microphone: frame `n` is captured once `n + 1` frame periods
/// have passed since the first call.
pub struct SpeechFile {
    x: Vec<f32>,
    looped: bool,
    start: Option<u64>,
    n: u64,
}

impl SpeechFile {
    pub fn open(path: &Path, looped: bool) -> Result<Self> {
        let x = super::wav::read_speech(path)?;
        if x.len() < FRAME_SAMPLES {
            anyhow::bail!("{}: less than 20 ms of sound", path.display());
        }
        Ok(Self::new(x, looped))
    }

    pub fn new(x: Vec<f32>, looped: bool) -> Self {
        Self {
            x,
            looped,
            start: None,
            n: 0,
        }
    }
}

impl VoiceSource for SpeechFile {
    fn next_frame(&mut self, now_us: u64) -> Option<Vec<f32>> {
        let start = *self.start.get_or_insert(now_us);
        if now_us < start + (self.n + 1) * FRAME_US || self.ended() {
            return None;
        }
        let len = self.x.len();
        let from = self.n as usize * FRAME_SAMPLES;
        let f: Vec<f32> = if self.looped {
            (from..from + FRAME_SAMPLES)
                .map(|i| self.x[i % len])
                .collect()
        } else {
            let mut f = self.x[from.min(len)..(from + FRAME_SAMPLES).min(len)].to_vec();
            f.resize(FRAME_SAMPLES, 0.0);
            f
        };
        self.n += 1;
        Some(f)
    }

    fn ended(&self) -> bool {
        !self.looped && self.n as usize * FRAME_SAMPLES >= self.x.len()
    }
}

/// What the peer said, as a 48-kHz mono WAV: one sample per sample the peer captured from
/// its first frame on (`seq × 20 ms`), concealment included; frames skipped to shrink the
/// play-out buffer are silence there and the ones added to grow it are left out, so the
/// recording lines up with the peer's input. Pulled on the caller's clock every 20 ms.
pub struct SpeechRecorder {
    path: PathBuf,
    w: hound::WavWriter<std::io::BufWriter<std::fs::File>>,
    written: u64,
    clock: FrameClock,
}

impl SpeechRecorder {
    pub fn create(path: &Path) -> Result<Self> {
        if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(d).with_context(|| format!("{}", d.display()))?;
        }
        let spec = hound::WavSpec {
            channels: 1,
            sample_rate: SAMPLE_RATE,
            bits_per_sample: 16,
            sample_format: hound::SampleFormat::Int,
        };
        let w =
            hound::WavWriter::create(path, spec).with_context(|| format!("{}", path.display()))?;
        Ok(Self {
            path: path.to_path_buf(),
            w,
            written: 0,
            clock: FrameClock::default(),
        })
    }

    /// Samples written so far.
    pub fn samples(&self) -> u64 {
        self.written
    }
}

impl VoiceSink for SpeechRecorder {
    fn wants(&mut self, now_us: u64) -> bool {
        self.clock.due(now_us)
    }

    fn play(&mut self, seq: Option<u64>, samples: &[f32]) -> Result<()> {
        let Some(seq) = seq else {
            return Ok(());
        };
        let at = seq * FRAME_SAMPLES as u64;
        if at < self.written {
            return Ok(());
        }
        let what = || format!("{}", self.path.display());
        // A bounded gap (a skipped silent frame, a jump after a blackout) is silence.
        let gap = (at - self.written).min(SAMPLE_RATE as u64 * 3600);
        for _ in 0..gap {
            self.w.write_sample(0i16).with_context(what)?;
        }
        for &s in samples {
            self.w
                .write_sample((s.clamp(-1.0, 1.0) * 32767.0).round() as i16)
                .with_context(what)?;
        }
        self.written += gap + samples.len() as u64;
        Ok(())
    }

    fn finish(&mut self) -> Result<()> {
        self.w
            .flush()
            .with_context(|| format!("{}", self.path.display()))
    }
}

/// A loudspeaker nobody listens to: keeps the device's time so the play-out runs (a side that
/// sends sound but records none still plays the other's, for the figures).
#[derive(Default)]
pub struct Silent {
    clock: FrameClock,
}

impl VoiceSink for Silent {
    fn wants(&mut self, now_us: u64) -> bool {
        self.clock.due(now_us)
    }

    fn play(&mut self, _: Option<u64>, _: &[f32]) -> Result<()> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_gives_one_frame_per_period_and_loops_when_asked() {
        let x: Vec<f32> = (0..FRAME_SAMPLES * 2 + 10).map(|i| i as f32).collect();
        let mut f = SpeechFile::new(x.clone(), false);
        assert!(f.next_frame(0).is_none());
        assert!(f.next_frame(FRAME_US - 1).is_none());
        assert_eq!(f.next_frame(FRAME_US).unwrap()[0], 0.0);
        // Late: the frames that are due all come.
        assert!(f.next_frame(3 * FRAME_US).is_some());
        let last = f.next_frame(3 * FRAME_US).unwrap();
        assert_eq!(last[9], (2 * FRAME_SAMPLES + 9) as f32);
        assert_eq!(last[10], 0.0);
        assert!(f.ended() && f.next_frame(10 * FRAME_US).is_none());
        let mut g = SpeechFile::new(x, true);
        assert!(g.next_frame(0).is_none());
        for k in 1..=3 {
            g.next_frame(k * FRAME_US).unwrap();
        }
        assert_eq!(
            g.next_frame(4 * FRAME_US).unwrap()[0],
            (FRAME_SAMPLES - 10) as f32
        );
    }

    #[test]
    fn a_recording_keeps_the_senders_timeline() {
        let dir = std::env::temp_dir().join(format!("facecall-rec-{}", std::process::id()));
        let path = dir.join("r.wav");
        let mut r = SpeechRecorder::create(&path).unwrap();
        let f = vec![0.5f32; FRAME_SAMPLES];
        r.play(Some(0), &f).unwrap();
        // Added silence is left out; a skipped frame is silence in place.
        r.play(None, &f).unwrap();
        r.play(Some(2), &f).unwrap();
        r.finish().unwrap();
        assert_eq!(r.samples(), 3 * FRAME_SAMPLES as u64);
        drop(r);
        let y = super::super::wav::read_speech(&path).unwrap();
        assert_eq!(y.len(), 3 * FRAME_SAMPLES);
        assert!(y[FRAME_SAMPLES + 5].abs() < 1e-4 && (y[2 * FRAME_SAMPLES] - 0.5).abs() < 1e-3);
        let _ = std::fs::remove_dir_all(dir);
    }
}
