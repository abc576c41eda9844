//! Speech files: read any PCM or float WAV to mono at [`SAMPLE_RATE`] (channels averaged,
//! resampled by rubato's FFT resampler), and write mono 16-bit WAV.

use std::path::Path;

use anyhow::{bail, Context, Result};
use rubato::audioadapter_buffers::direct::SequentialSliceOfVecs;
use rubato::{Fft, FixedSync, Resampler};

use super::SAMPLE_RATE;

/// `path`'s samples, mono, at [`SAMPLE_RATE`], in -1..1.
pub fn read_speech(path: &Path) -> Result<Vec<f32>> {
    let what = path.display();
    let mut r = hound::WavReader::open(path).with_context(|| format!("{what}: not a WAV file"))?;
    let spec = r.spec();
    if spec.channels == 0 {
        bail!("{what}: a WAV of 0 channels");
    }
    if spec.sample_rate < 8000 || spec.sample_rate > 384_000 {
        bail!("{what}: {} Hz is not a speech rate", spec.sample_rate);
    }
    let interleaved: Vec<f32> = match (spec.sample_format, spec.bits_per_sample) {
        (hound::SampleFormat::Float, 32) => r
            .samples::<f32>()
            .collect::<Result<_, _>>()
            .with_context(|| format!("{what}: cut off or damaged"))?,
        (hound::SampleFormat::Int, b @ (16 | 24 | 32)) => {
            let scale = 1.0 / (1u64 << (b - 1)) as f32;
            r.samples::<i32>()
                .map(|s| s.map(|v| v as f32 * scale))
                .collect::<Result<_, _>>()
                .with_context(|| format!("{what}: cut off or damaged"))?
        }
        (f, b) => {
            bail!("{what}: {b}-bit {f:?} samples; give 16-, 24- or 32-bit PCM or 32-bit float")
        }
    };
    let ch = spec.channels as usize;
    let mono: Vec<f32> = interleaved
        .chunks_exact(ch)
        .map(|c| c.iter().sum::<f32>() / ch as f32)
        .collect();
    resample(&mono, spec.sample_rate, SAMPLE_RATE)
}

/// The speech that goes with a clip: a WAV of the same name beside it (the sample clip's is
/// `assets/sample_cap12.wav`).
pub fn speech_track_for(clip: &Path) -> Option<std::path::PathBuf> {
    let w = clip.with_extension("wav");
    (w != clip && w.is_file()).then_some(w)
}

/// `x` from rate `from` to rate `to` (the whole signal, delay trimmed).
pub fn resample(x: &[f32], from: u32, to: u32) -> Result<Vec<f32>> {
    if from == to || x.is_empty() {
        return Ok(x.to_vec());
    }
    let mut rs = Fft::<f32>::new(from as usize, to as usize, 1024, 1, FixedSync::Input)
        .context("resampler")?;
    let data = [x.to_vec()];
    let input = SequentialSliceOfVecs::new(&data, 1, x.len()).context("resampler input")?;
    let out = rs
        .process_all(&input, x.len(), None)
        .context("resampling")?;
    Ok(out.take_data())
}

/// Writes mono samples (-1..1, clipped) as 16-bit PCM at `rate`.
pub fn write_speech(path: &Path, x: &[f32], rate: u32) -> Result<()> {
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("{}", d.display()))?;
    }
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate: rate,
        bits_per_sample: 16,
        sample_format: hound::SampleFormat::Int,
    };
    let mut w =
        hound::WavWriter::create(path, spec).with_context(|| format!("{}", path.display()))?;
    for &s in x {
        w.write_sample((s.clamp(-1.0, 1.0) * 32767.0).round() as i16)?;
    }
    w.finalize()
        .with_context(|| format!("{}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tone(rate: u32, hz: f32, seconds: f32) -> Vec<f32> {
        (0..(rate as f32 * seconds) as usize)
            .map(|i| 0.5 * (std::f32::consts::TAU * hz * i as f32 / rate as f32).sin())
            .collect()
    }

    #[test]
    fn a_stereo_22k_file_comes_back_mono_at_48k_with_its_tone() {
        let dir = std::env::temp_dir().join(format!("facecall-wav-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("st.wav");
        let spec = hound::WavSpec {
            channels: 2,
            sample_rate: 22_050,
            bits_per_sample: 16,
            sample_format: hound::SampleFormat::Int,
        };
        let t = tone(22_050, 440.0, 1.0);
        let mut w = hound::WavWriter::create(&p, spec).unwrap();
        for &s in &t {
            // Left carries the tone, right silence: the mono mix is half of it.
            w.write_sample((s * 32767.0) as i16).unwrap();
            w.write_sample(0i16).unwrap();
        }
        w.finalize().unwrap();
        let x = read_speech(&p).unwrap();
        assert!((x.len() as i64 - 48_000).abs() < 100, "{} samples", x.len());
        // Zero crossings count the tone: 440 Hz over the middle half second.
        let mid = &x[12_000..36_000];
        let crossings = mid.windows(2).filter(|w| w[0] < 0.0 && w[1] >= 0.0).count();
        assert!((crossings as i64 - 220).abs() <= 2, "{crossings} crossings");
        let peak = mid.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!((peak - 0.25).abs() < 0.02, "peak {peak}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn what_is_not_speech_is_refused_in_one_line() {
        let dir = std::env::temp_dir().join(format!("facecall-badwav-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let text = dir.join("text.wav");
        std::fs::write(&text, b"hello, not a wav").unwrap();
        let e = read_speech(&text).unwrap_err();
        assert!(format!("{e:#}").contains("not a WAV"), "{e:#}");
        let eight = dir.join("eight.wav");
        let spec = hound::WavSpec {
            channels: 1,
            sample_rate: 8000,
            bits_per_sample: 8,
            sample_format: hound::SampleFormat::Int,
        };
        let mut w = hound::WavWriter::create(&eight, spec).unwrap();
        for i in 0..800 {
            w.write_sample((i % 100) as i8).unwrap();
        }
        w.finalize().unwrap();
        let e = read_speech(&eight).unwrap_err();
        assert!(format!("{e:#}").contains("8-bit"), "{e:#}");
        // A good file cut off in its data.
        let good = dir.join("good.wav");
        write_speech(&good, &tone(48_000, 300.0, 0.5), 48_000).unwrap();
        let bytes = std::fs::read(&good).unwrap();
        let cut = dir.join("cut.wav");
        std::fs::write(&cut, &bytes[..30]).unwrap();
        let e = read_speech(&cut).unwrap_err();
        assert!(!format!("{e:#}").contains('\n'), "{e:#}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
