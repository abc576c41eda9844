//! H.264 and AV1 baselines for `bench-codec`, run through the `ffmpeg` command line.
//!
//! Each baseline encodes the first `frames` frames of a y4m clip at the same byte budget as
//! the model-based codec, into a raw elementary stream (H.264 Annex-B via `-f h264`, AV1
//! low-overhead OBUs via `-f obu`): no container, so the file size is the coded bitstream
//! size. The stream is then decoded back to y4m for the quality measurements.
//!
//! Settings (chosen for a video call: no frame reordering, one key frame for the whole clip,
//! and fast enough for 750 CIF-sized frames in well under a minute per codec on 2 cores):
//!
//! * **x264**: two-pass ABR, `-preset slow`, no B-frames (`-bf 0`), `keyint` = the clip,
//!   scene-cut detection off. (`-tune zerolatency` is avoided: it disables the lookahead and
//!   MB-tree that two-pass relies on and wastes bits at tiny rates; `veryslow` gained nothing
//!   at 10 kbit/s and overshot more.)
//! * **av1-aom** (libaom): two-pass ABR, `-cpu-used 6` (libaom's fast "good quality" speed),
//!   `-lag-in-frames 0` (no alt-ref / hidden frames, so no reordering delay), row
//!   multithreading, one key frame. (`-cpu-used 4` took 60 % longer for the same PSNR.)
//! * **av1-svt** (SVT-AV1): `-preset 8`, low-delay prediction structure (`pred-struct=1`,
//!   which SVT-AV1 runs with its CBR rate control), one key frame. ffmpeg's libsvtav1 wrapper
//!   (5.x) ignores `-pass`, so the second pass is done here by measurement: when the first
//!   encode misses the budget by more than [`SVT_RETRY_MISS`], it is re-encoded once with
//!   the bitrate scaled by target/achieved, and the encode closer to the target is kept.
//!   SVT-AV1 1.4 calls its low-delay mode experimental; its random-access mode (VBR,
//!   hierarchical mini-GOPs, i.e. frame reordering) scored ~3 dB higher on the same clip
//!   (with 7 % more bytes), but a call cannot afford the reordering delay.
//!
//! Measured on the 2-core machine, 750 frames of 360x288 at 10 kbit/s, both passes: x264
//! 2 s, av1-aom 13 s, av1-svt 5 s (one encode; 10 s when it is redone). All three landed
//! within 5 % of the budget there.
//!
//! libx264 and libaom take the bitrate in whole kbit/s, so the requested rate is rounded to
//! the nearest 1000 bit/s (at least 1000). At very low rates the codecs cannot always reach
//! the budget (their largest quantiser still spends more); the run is kept anyway and
//! [`BaselineRun::kbps`] reports what was achieved.

use std::ffi::OsString;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{bail, Context, Result};

use crate::capture::FrameSource;
use crate::capture::Y4mReader;

/// Relative miss of the first SVT-AV1 encode above which it is re-encoded once.
pub const SVT_RETRY_MISS: f64 = 0.05;
/// How many trailing lines of ffmpeg's stderr an error message carries.
const STDERR_TAIL_LINES: usize = 12;

/// A conventional codec to compare against.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Baseline {
    /// H.264 by libx264.
    X264,
    /// AV1 by libaom.
    Aom,
    /// AV1 by SVT-AV1.
    SvtAv1,
}

impl Baseline {
    /// Every baseline, in report order.
    pub const ALL: [Baseline; 3] = [Baseline::X264, Baseline::Aom, Baseline::SvtAv1];

    /// Short name for reports and file names.
    pub fn name(self) -> &'static str {
        match self {
            Baseline::X264 => "x264",
            Baseline::Aom => "av1-aom",
            Baseline::SvtAv1 => "av1-svt",
        }
    }

    /// The ffmpeg encoder (`-c:v`) name.
    pub fn ffmpeg_encoder(self) -> &'static str {
        match self {
            Baseline::X264 => "libx264",
            Baseline::Aom => "libaom-av1",
            Baseline::SvtAv1 => "libsvtav1",
        }
    }

    /// ffmpeg muxer / demuxer of the raw elementary stream.
    fn stream_format(self) -> &'static str {
        match self {
            Baseline::X264 => "h264",
            Baseline::Aom | Baseline::SvtAv1 => "obu",
        }
    }

    /// Encoder options after `-c:v` (rate control excluded) for a clip of `frames` frames.
    fn encoder_args(self, frames: usize) -> Vec<String> {
        let gop = frames.max(1).to_string();
        let mut a: Vec<&str> = match self {
            Baseline::X264 => vec!["-preset", "slow", "-bf", "0", "-sc_threshold", "0"],
            Baseline::Aom => vec!["-cpu-used", "6", "-lag-in-frames", "0", "-row-mt", "1"],
            Baseline::SvtAv1 => vec!["-preset", "8", "-svtav1-params", "pred-struct=1"],
        };
        a.extend(["-g", &gop]);
        if self != Baseline::SvtAv1 {
            a.extend(["-keyint_min", &gop]);
        }
        a.into_iter().map(String::from).collect()
    }
}

/// One finished baseline encode.
#[derive(Clone, Debug)]
pub struct BaselineRun {
    pub codec: Baseline,
    /// Size of the raw elementary stream (the coded bitstream).
    pub bytes: u64,
    /// Achieved bitrate, kbit/s, over `frames / fps` seconds.
    pub kbps: f64,
    /// The decoded clip, `workdir/<name>.y4m`.
    pub decoded: PathBuf,
}

/// True when `ffmpeg` runs and lists the baseline's encoder.
pub fn available(b: Baseline) -> bool {
    let out = Command::new("ffmpeg")
        .args(["-hide_banner", "-nostdin", "-encoders"])
        .stdin(Stdio::null())
        .stderr(Stdio::null())
        .output();
    match out {
        Ok(o) if o.status.success() => {
            encoder_listed(&String::from_utf8_lossy(&o.stdout), b.ffmpeg_encoder())
        }
        _ => false,
    }
}

/// Whether `ffmpeg -encoders` output (lines like ` V....D libx264  description`) lists `name`.
fn encoder_listed(list: &str, name: &str) -> bool {
    // The legend (` V..... = Video`, ...) ends at a ` ------` line; the encoders follow.
    list.lines()
        .skip_while(|l| !l.trim_start().starts_with("---"))
        .skip(1)
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            let flags = w.next()?;
            let enc = w.next()?;
            (flags.len() == 6 && flags.starts_with(['V', 'A', 'S'])).then_some(enc)
        })
        .any(|enc| enc == name)
}

/// Bitrate (bit/s) that spends `target_bytes` on `frames` frames at `fps`, rounded to whole
/// kbit/s (libx264 and libaom take kbit/s), at least 1 kbit/s.
fn target_bitrate(target_bytes: u64, frames: usize, fps: f64) -> u64 {
    let seconds = frames as f64 / fps;
    let bps = target_bytes as f64 * 8.0 / seconds;
    ((bps / 1000.0).round().max(1.0) as u64) * 1000
}

/// Frame rate as ffmpeg parses it: integral rates exactly, others as a decimal.
fn fps_arg(fps: f64) -> String {
    if (fps - fps.round()).abs() < 1e-9 {
        format!("{}", fps.round() as u64)
    } else {
        format!("{fps}")
    }
}

/// Runs ffmpeg with `args`, failing with the tail of its stderr when it does not succeed.
fn ffmpeg(args: &[OsString], what: &str) -> Result<()> {
    let out = Command::new("ffmpeg")
        .args([
            "-hide_banner",
            "-nostdin",
            "-nostats",
            "-loglevel",
            "warning",
            "-y",
        ])
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .with_context(|| format!("{what}: cannot run ffmpeg (is it installed and on PATH?)"))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
        let tail = lines[lines.len().saturating_sub(STDERR_TAIL_LINES)..].join("\n  ");
        bail!("{what}: ffmpeg failed ({}):\n  {tail}", out.status);
    }
    Ok(())
}

fn os(args: &[&str]) -> Vec<OsString> {
    args.iter().map(OsString::from).collect()
}

/// Encodes the first `frames` frames of `input_y4m` with baseline `b` at the bitrate that
/// spends `target_bytes` over `frames / fps` seconds, decodes the stream to
/// `workdir/<name>.y4m`, and checks that the decoded clip has exactly `frames` frames of the
/// input's size. The stream (`<name>.h264` / `<name>.obu`) and pass logs stay in `workdir`.
pub fn run(
    b: Baseline,
    input_y4m: &Path,
    frames: usize,
    fps: f64,
    target_bytes: u64,
    workdir: &Path,
) -> Result<BaselineRun> {
    let name = b.name();
    if frames == 0 {
        bail!("{name}: no frames to encode");
    }
    if !(fps.is_finite() && fps > 0.0) {
        bail!("{name}: bad frame rate {fps}");
    }
    let (width, height) = {
        let reader = Y4mReader::open(input_y4m)?;
        let info = reader.info();
        if let Some(n) = info.frames {
            if n < frames as u64 {
                bail!(
                    "{name}: {} has {n} frames, {frames} were asked for",
                    input_y4m.display()
                );
            }
        }
        (info.width, info.height)
    };
    fs::create_dir_all(workdir)
        .with_context(|| format!("{name}: cannot create {}", workdir.display()))?;
    let stream = workdir.join(format!("{name}.{}", b.stream_format()));
    let decoded = workdir.join(format!("{name}.y4m"));
    let passlog = workdir.join(format!("{name}-pass"));
    let seconds = frames as f64 / fps;
    let bitrate = target_bitrate(target_bytes, frames, fps);

    let encode = |bitrate: u64, pass: Option<u32>, out: &Path| -> Result<()> {
        let mut args = os(&["-r", &fps_arg(fps), "-i"]);
        args.push(input_y4m.into());
        args.extend(os(&["-an", "-frames:v", &frames.to_string()]));
        args.extend(os(&["-pix_fmt", "yuv420p", "-c:v", b.ffmpeg_encoder()]));
        args.extend(b.encoder_args(frames).into_iter().map(OsString::from));
        args.extend(os(&["-b:v", &bitrate.to_string()]));
        if let Some(p) = pass {
            args.extend(os(&["-pass", &p.to_string(), "-passlogfile"]));
            args.push(passlog.clone().into());
        }
        args.extend(os(&["-f", b.stream_format()]));
        args.push(out.into());
        let what = match pass {
            Some(p) => format!("{name}: encoding pass {p} at {bitrate} bit/s"),
            None => format!("{name}: encoding at {bitrate} bit/s"),
        };
        ffmpeg(&args, &what)
    };
    let size = |p: &Path| -> Result<u64> {
        Ok(fs::metadata(p)
            .with_context(|| format!("{name}: cannot read {}", p.display()))?
            .len())
    };

    let bytes = match b {
        Baseline::X264 | Baseline::Aom => {
            let null = if cfg!(windows) { "NUL" } else { "/dev/null" };
            encode(bitrate, Some(1), Path::new(null))?;
            encode(bitrate, Some(2), &stream)?;
            size(&stream)?
        }
        Baseline::SvtAv1 => {
            encode(bitrate, None, &stream)?;
            let first = size(&stream)?;
            let miss = |bytes: u64| (bytes as f64 - target_bytes as f64).abs();
            if first > 0 && miss(first) > SVT_RETRY_MISS * target_bytes as f64 {
                let scale = (target_bytes as f64 / first as f64).clamp(0.25, 4.0);
                let retry_rate = ((bitrate as f64 * scale / 1000.0).round().max(1.0) as u64) * 1000;
                let retry = workdir.join(format!("{name}.retry.{}", b.stream_format()));
                encode(retry_rate, None, &retry)?;
                let second = size(&retry)?;
                if miss(second) < miss(first) {
                    fs::rename(&retry, &stream).with_context(|| {
                        format!("{name}: cannot move {} into place", retry.display())
                    })?;
                    second
                } else {
                    // Best effort: a stale retry file is harmless.
                    let _ = fs::remove_file(&retry);
                    first
                }
            } else {
                first
            }
        }
    };

    let mut args = os(&["-framerate", &fps_arg(fps), "-f", b.stream_format(), "-i"]);
    args.push(stream.clone().into());
    args.extend(os(&[
        "-an",
        "-pix_fmt",
        "yuv420p",
        "-fps_mode",
        "passthrough",
    ]));
    args.extend(os(&["-f", "yuv4mpegpipe"]));
    args.push(decoded.clone().into());
    ffmpeg(&args, &format!("{name}: decoding {}", stream.display()))?;

    let mut reader = Y4mReader::open(&decoded)?;
    let info = reader.info();
    if (info.width, info.height) != (width, height) {
        bail!(
            "{name}: decoded {}x{}, the input is {width}x{height}",
            info.width,
            info.height
        );
    }
    let mut count = 0usize;
    while reader.next_yuv()?.is_some() {
        count += 1;
    }
    if count != frames {
        bail!(
            "{name}: {} has {count} frames, expected {frames}",
            decoded.display()
        );
    }
    Ok(BaselineRun {
        codec: b,
        bytes,
        kbps: bytes as f64 * 8.0 / seconds / 1000.0,
        decoded,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    /// A y4m clip with a moving gradient and moving texture, 4:2:0, written by hand.
    fn synthetic_y4m(path: &Path, w: usize, h: usize, frames: usize) {
        let mut out = Vec::new();
        out.extend_from_slice(format!("YUV4MPEG2 W{w} H{h} F25:1 Ip A1:1 C420jpeg\n").as_bytes());
        for f in 0..frames {
            out.extend_from_slice(b"FRAME\n");
            for y in 0..h {
                for x in 0..w {
                    let xs = x + 2 * f;
                    let grad = 40 + (xs * 3 + y * 2) % 120;
                    let hash = (xs.wrapping_mul(2_654_435_761) ^ (y + f).wrapping_mul(40_503)) >> 7;
                    out.push((grad + hash % 48) as u8);
                }
            }
            let c = w.div_ceil(2) * h.div_ceil(2);
            out.extend((0..c).map(|i| (110 + (i + f) % 20) as u8));
            out.extend((0..c).map(|i| (140 - (i + 3 * f) % 20) as u8));
        }
        let mut file = fs::File::create(path).expect("create test clip");
        file.write_all(&out).expect("write test clip");
    }

    fn scratch(tag: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("facecall-baseline-{tag}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).expect("create scratch dir");
        d
    }

    #[test]
    fn names_and_encoders() {
        let names: Vec<_> = Baseline::ALL.iter().map(|b| b.name()).collect();
        assert_eq!(names, ["x264", "av1-aom", "av1-svt"]);
        assert_eq!(Baseline::X264.ffmpeg_encoder(), "libx264");
        assert_eq!(Baseline::Aom.ffmpeg_encoder(), "libaom-av1");
        assert_eq!(Baseline::SvtAv1.ffmpeg_encoder(), "libsvtav1");
    }

    #[test]
    fn parses_encoder_list() {
        let list =
            "Encoders:\n V..... = Video\n ------\n V....D libx264              libx264 H.264\n \
                    V..... libsvtav1            SVT-AV1\n A....D aac                  AAC\n";
        assert!(encoder_listed(list, "libx264"));
        assert!(encoder_listed(list, "libsvtav1"));
        assert!(!encoder_listed(list, "libaom-av1"));
        assert!(!encoder_listed(list, "="));
    }

    #[test]
    fn bitrate_from_budget() {
        // 5000 bytes over 20 frames at 25 fps = 0.8 s -> 50 kbit/s.
        assert_eq!(target_bitrate(5000, 20, 25.0), 50_000);
        // 10 kbit/s for 30 s at 25 fps = 37 500 bytes.
        assert_eq!(target_bitrate(37_500, 750, 25.0), 10_000);
        assert_eq!(target_bitrate(1, 750, 25.0), 1000);
        assert_eq!(fps_arg(25.0), "25");
        assert_eq!(fps_arg(12.5), "12.5");
    }

    #[test]
    fn x264_hits_small_target() {
        if !available(Baseline::X264) {
            // .ci/run installs ffmpeg and sets this: there a skip would hide the test.
            assert!(
                std::env::var_os("FACECALL_REQUIRE_ALL").is_none_or(|v| v == "0"),
                "ffmpeg with libx264 is not available, and FACECALL_REQUIRE_ALL is set"
            );
            eprintln!("skipping x264_hits_small_target: ffmpeg with libx264 not available");
            return;
        }
        let dir = scratch("x264");
        let clip = dir.join("in.y4m");
        synthetic_y4m(&clip, 64, 48, 25);
        let target = 5000; // 50 kbit/s over 20 frames at 25 fps
        let r = run(Baseline::X264, &clip, 20, 25.0, target, &dir).expect("x264 baseline");
        assert_eq!(r.codec, Baseline::X264);
        let mut reader = Y4mReader::open(&r.decoded).expect("decoded clip");
        let mut n = 0;
        while reader.next_yuv().expect("decoded frame").is_some() {
            n += 1;
        }
        assert_eq!(n, 20);
        let miss = (r.bytes as f64 - target as f64).abs() / target as f64;
        assert!(miss < 0.5, "{} bytes for a {target}-byte target", r.bytes);
        assert!((r.kbps - r.bytes as f64 * 8.0 / 0.8 / 1000.0).abs() < 1e-9);
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn av1_baselines_decode_every_frame() {
        for b in [Baseline::Aom, Baseline::SvtAv1] {
            if !available(b) {
                eprintln!(
                    "skipping {}: ffmpeg with {} not available",
                    b.name(),
                    b.ffmpeg_encoder()
                );
                continue;
            }
            let dir = scratch(b.name());
            let clip = dir.join("in.y4m");
            synthetic_y4m(&clip, 64, 64, 12);
            let r = run(b, &clip, 10, 25.0, 4000, &dir).expect("AV1 baseline");
            assert!(r.bytes > 0 && r.decoded.exists());
            let _ = fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn too_few_frames_is_an_error() {
        let dir = scratch("short");
        let clip = dir.join("in.y4m");
        synthetic_y4m(&clip, 16, 16, 3);
        let err = run(Baseline::X264, &clip, 5, 25.0, 1000, &dir).unwrap_err();
        assert!(err.to_string().contains("has 3 frames"), "{err}");
        let _ = fs::remove_dir_all(&dir);
    }
}
