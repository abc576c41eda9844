//! The command line under bad input and at the ends of calls, as a hostile user or a poor
//! network would bring them: each gets a one-line reason and an exit code that says what
//! happened, never a panic, a hang or a write without end.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use facecall::capture::{open_source, FrameSource, Y4mWriter};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_facecall"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

fn sample() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("assets/sample_cap12.y4m")
        .to_string_lossy()
        .into_owned()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("facecall-hard-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(c: &mut Command) -> Output {
    c.stdin(Stdio::null()).output().expect("running facecall")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The sample's first `n` frames as a clip of their own.
fn first_frames(n: usize, path: &Path) {
    let mut src = open_source(&sample()).unwrap();
    let info = src.info().clone();
    let mut w =
        Y4mWriter::create(path, info.width, info.height, info.fps_num, info.fps_den).unwrap();
    for _ in 0..n {
        w.write_frame(&src.next_frame().unwrap().unwrap()).unwrap();
    }
    w.finish().unwrap();
}

/// The sample's first 12 frames coded by `encode` (generic model: no enrollment), once.
fn coded() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let p = tmp("coded").join("sample12.fcv");
        let o = run(bin()
            .args(["encode", &sample(), "-o"])
            .arg(&p)
            .args(["--frames", "12", "--model", "generic", "--cpu"]));
        assert!(o.status.success(), "encode: {}", stderr(&o));
        p
    })
}

/// The stream with its setup's frame count replaced and re-sealed.
fn resealed(frames: u32, out: &Path) {
    use facecall::codec::{fcv, packet};
    let s = fcv::read_file(coded()).unwrap();
    let mut body = packet::open_setup(&s.setup).unwrap();
    body[12..16].copy_from_slice(&frames.to_le_bytes());
    let mut file = Vec::new();
    fcv::write(&mut file, &packet::seal_setup(&body), &s.frames).unwrap();
    std::fs::write(out, file).unwrap();
}

fn y4m_frames(path: &Path) -> usize {
    let mut r = facecall::capture::Y4mReader::open(path).unwrap();
    let mut n = 0;
    while r.next_frame().unwrap().is_some() {
        n += 1;
    }
    n
}

#[test]
fn a_resealed_frame_count_decodes_to_the_packets_and_a_bounded_tail() {
    let d = tmp("reseal");
    let info = open_source(&sample()).unwrap().info().clone();
    let fps = info.fps_num as f64 / info.fps_den as f64;
    let tail = (facecall::codec::stream::TAIL_SECONDS * fps).ceil() as usize;
    resealed(2000, &d.join("2000.fcv"));
    let o = run(bin()
        .args(["decode", "--cpu"])
        .arg(d.join("2000.fcv"))
        .arg("-o")
        .arg(d.join("2000.y4m")));
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(y4m_frames(&d.join("2000.y4m")), 12 + tail);
    assert!(stderr(&o).contains("counts 2000 frames"), "{}", stderr(&o));

    resealed(u32::MAX, &d.join("max.fcv"));
    let o = run(bin()
        .args(["decode", "--cpu"])
        .arg(d.join("max.fcv"))
        .arg("-o")
        .arg(d.join("max.y4m")));
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert_eq!(e.trim().lines().count(), 1, "one line: {e}");
    assert!(e.contains("4294967295 frames"), "{e}");
    assert!(
        !d.join("max.y4m").exists(),
        "nothing written for a refused stream"
    );
}

#[test]
fn bytes_appended_to_a_stream_are_reported_as_appended() {
    let d = tmp("appended");
    let mut file = std::fs::read(coded()).unwrap();
    file.extend_from_slice(&[0xff; 7]);
    std::fs::write(d.join("long.fcv"), &file).unwrap();
    let o = run(bin()
        .args(["decode", "--cpu"])
        .arg(d.join("long.fcv"))
        .arg("-o")
        .arg(d.join("long.y4m")));
    assert!(o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("7 bytes after its last packet are not part of the stream")
            && !e.contains("cut short"),
        "{e}"
    );
    assert_eq!(y4m_frames(&d.join("long.y4m")), 12);
}

#[test]
fn compare_wraps_a_huge_offset_on_a_looped_clip_and_refuses_nothing_to_score() {
    let d = tmp("compare");
    let rec = d.join("rec.y4m");
    first_frames(3, &rec);
    let n = open_source(&sample()).unwrap().info().frames.unwrap();
    let score = |from: u64, looped: bool| {
        let mut c = bin();
        c.args(["compare"]).arg(&rec).arg(sample());
        c.args(["--from", &from.to_string()]);
        if looped {
            c.arg("--loop");
        }
        run(&mut c)
    };
    // u64::MAX frames in is u64::MAX mod n on a looped clip: the same scores, at once.
    let huge = score(u64::MAX, true);
    assert!(huge.status.success(), "{}", stderr(&huge));
    let same = score(u64::MAX % n, true);
    assert_eq!(huge.stdout, same.stdout);
    // Without --loop the offset is past the clip: refused.
    let o = score(u64::MAX, false);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("fewer than --from"), "{}", stderr(&o));
    // A recording with no frames, or a --skip past its end, has nothing to score.
    let empty = d.join("empty.y4m");
    first_frames(0, &empty);
    let o = run(bin().arg("compare").arg(&empty).arg(sample()));
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("nothing to score"), "{}", stderr(&o));
    let o = run(bin()
        .arg("compare")
        .arg(&rec)
        .arg(sample())
        .args(["--skip", "5"]));
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--skip 5 leaves none"),
        "{}",
        stderr(&o)
    );
}

/// The generic model's file with its header edited.
fn model_with(edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let d = tmp("models");
    let p = d.join("generic.fcm");
    facecall::model::FaceModel::generic().save(&p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let jl = u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[12..12 + jl]).unwrap();
    edit(&mut header);
    let json = serde_json::to_vec(&header).unwrap();
    let mut out = bytes[..8].to_vec();
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&bytes[12 + jl..]);
    out
}

fn refusal(bytes: &[u8]) -> String {
    match facecall::model::FaceModel::from_bytes(bytes) {
        Ok(_) => "accepted".into(),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn damaged_models_are_refused_with_the_reason() {
    let zeros = model_with(|h| {
        for p in h["positions"].as_array_mut().unwrap() {
            *p = serde_json::json!([0.0, 0.0, 0.0]);
        }
    });
    assert!(
        refusal(&zeros).contains("eye corners are 0.000 times"),
        "{}",
        refusal(&zeros)
    );
    let huge = model_with(|h| {
        for p in h["positions"].as_array_mut().unwrap() {
            for v in p.as_array_mut().unwrap() {
                *v = serde_json::json!(v.as_f64().unwrap() * 1e6);
            }
        }
    });
    assert!(refusal(&huge).contains("eye corners"), "{}", refusal(&huge));
    let scattered = model_with(|h| h["positions"][5] = serde_json::json!([1e6, 0.0, 0.0]));
    assert!(
        refusal(&scattered).contains("vertex 5 lies"),
        "{}",
        refusal(&scattered)
    );
    let uvs = model_with(|h| h["uvs"][7] = serde_json::json!([1e6, -1e6]));
    assert!(
        refusal(&uvs).contains("vertex 7's texture coordinates"),
        "{}",
        refusal(&uvs)
    );
    // The untouched file loads.
    assert_eq!(refusal(&model_with(|_| {})), "accepted");
}

/// A 4x4 PNG whose header claims `w` x `h` (its IHDR checksum fixed up, as a crafted file has).
fn png_claiming(w: u32, h: u32) -> Vec<u8> {
    let mut png = Vec::new();
    image::RgbaImage::new(4, 4)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    // Signature (8), IHDR length and type (8), then width and height.
    png[16..20].copy_from_slice(&w.to_be_bytes());
    png[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32fast::hash(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    png
}

#[test]
fn a_texture_declaring_a_huge_image_is_refused_before_it_is_decoded() {
    let model = model_with(|_| {});
    let jl = u32::from_le_bytes(model[8..12].try_into().unwrap()) as usize;
    let mut bytes = model[..12 + jl].to_vec();
    let png = png_claiming(60_000, 60_000);
    bytes.extend_from_slice(&(png.len() as u32).to_le_bytes());
    bytes.extend_from_slice(&png);
    let e = refusal(&bytes);
    assert!(e.contains("60000x60000 is too large"), "{e}");
    // Through the command line: one line, exit 1.
    let p = tmp("models").join("huge_texture.fcm");
    std::fs::write(&p, &bytes).unwrap();
    let o = run(bin()
        .arg("analyze")
        .arg(sample())
        .args(["--cpu", "--frames", "1", "--model"])
        .arg(&p));
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert_eq!(stderr(&o).trim().lines().count(), 1, "{}", stderr(&o));
}

/// A headless call side; the listener's first stdout line gives its address and code.
fn call_side(args: &[&str]) -> Child {
    bin()
        .args(["call", "--headless"])
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting a call side")
}

/// The listener's `CODE@ADDR`.
fn listening(l: &mut Child) -> String {
    let mut line = String::new();
    BufReader::new(l.stdout.as_mut().unwrap())
        .read_line(&mut line)
        .unwrap();
    let v: serde_json::Value =
        serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line}"));
    format!(
        "{}@{}",
        v["code"].as_str().unwrap(),
        v["listening"].as_str().unwrap()
    )
}

/// Waits for a side (killed after `limit`): its exit code and its final JSON line.
fn ended(mut c: Child, limit: Duration) -> (Option<i32>, serde_json::Value, String) {
    let start = Instant::now();
    while c.try_wait().unwrap().is_none() {
        if start.elapsed() > limit {
            let _ = c.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let status = c.wait().unwrap();
    let mut out = String::new();
    c.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    let mut err = String::new();
    c.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    let last = out
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .unwrap_or_default();
    (status.code(), last, err)
}

fn fcv_side(extra: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = vec![
        "--input".into(),
        coded().to_string_lossy().into_owned(),
        "--cpu".into(),
    ];
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(|s| s.as_str()).collect()
}

#[test]
fn a_call_that_ends_by_hang_up_exits_zero_on_both_sides() {
    let la = fcv_side(&["--listen", "127.0.0.1:0"]);
    let mut l = call_side(&strs(&la));
    let peer = listening(&mut l);
    let ca = fcv_side(&[&peer]);
    let c = call_side(&strs(&ca));
    let (lc, lj, le) = ended(l, Duration::from_secs(60));
    let (cc, cj, ce) = ended(c, Duration::from_secs(60));
    assert_eq!(lc, Some(0), "listener: {lj} {le}");
    assert_eq!(cc, Some(0), "caller: {cj} {ce}");
    for j in [&lj, &cj] {
        assert_eq!(j["failed"], false, "{j}");
        assert!(j["ended"].as_str().unwrap().contains("hung up"), "{j}");
        assert!(j["received_frames"].as_u64().unwrap() > 0, "{j}");
    }
}

#[test]
fn a_side_whose_camera_fails_exits_with_its_own_code() {
    // A clip that breaks off in its fourth frame, sent live: this side fails; the other sees
    // it hang up.
    let d = tmp("broken");
    let clip = d.join("broken.y4m");
    first_frames(4, &clip);
    let bytes = std::fs::read(&clip).unwrap();
    std::fs::write(&clip, &bytes[..bytes.len() - 1000]).unwrap();
    let clip = clip.to_string_lossy().into_owned();
    let mut l = call_side(&[
        "--listen",
        "127.0.0.1:0",
        "--input",
        &clip,
        "--model",
        "generic",
        "--train-frames",
        "2",
        "--cpu",
    ]);
    let peer = listening(&mut l);
    let ca = fcv_side(&["--loop", &peer]);
    let c = call_side(&strs(&ca));
    let (lc, lj, le) = ended(l, Duration::from_secs(60));
    let (cc, cj, _) = ended(c, Duration::from_secs(60));
    assert_eq!(lc, Some(5), "{lj} {le}");
    assert_eq!(lj["failed"], true);
    assert!(
        lj["ended"].as_str().unwrap().contains("this side failed"),
        "{lj}"
    );
    assert_eq!(cc, Some(0), "{cj}");
    assert_eq!(cj["ended"], "the other side hung up");
}

#[test]
fn a_call_that_never_pairs_exits_with_no_peer() {
    // The right address, a wrong secret: refused at once.
    let la = fcv_side(&["--listen", "127.0.0.1:0"]);
    let mut l = call_side(&strs(&la));
    let peer = listening(&mut l);
    let (code, addr) = peer.split_once('@').unwrap();
    let mut wrong = facecall::net::pairing::PairingCode::parse(code).unwrap();
    wrong.secret[0] ^= 0x5a;
    let ca = fcv_side(&[&format!("{wrong}@{addr}")]);
    let (cc, cj, ce) = ended(call_side(&strs(&ca)), Duration::from_secs(60));
    assert_eq!(cc, Some(3), "{cj} {ce}");
    assert!(
        cj["ended"].as_str().unwrap().contains("wrong pairing code"),
        "{cj}"
    );
    // The listener hung up (Ctrl-C) before anyone paired: no peer, and it says so.
    let pid = l.id().to_string();
    assert!(Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap()
        .success());
    let (lc, lj, le) = ended(l, Duration::from_secs(30));
    assert_eq!(lc, Some(3), "{lj} {le}");
    assert!(
        lj["ended"]
            .as_str()
            .unwrap()
            .contains("before anyone called"),
        "{lj}"
    );
}

#[test]
fn a_call_whose_link_drops_exits_with_link_dropped() {
    // The caller vanishes mid-call (killed: no hang-up, no close); the listener's QUIC idle
    // timeout ends the call.
    let la = fcv_side(&["--listen", "127.0.0.1:0", "--loop"]);
    let mut l = call_side(&strs(&la));
    let peer = listening(&mut l);
    let ca = fcv_side(&["--loop", &peer]);
    let mut c = call_side(&strs(&ca));
    std::thread::sleep(Duration::from_secs(4));
    c.kill().unwrap();
    let _ = c.wait();
    let (lc, lj, le) = ended(l, Duration::from_secs(60));
    assert_eq!(lc, Some(4), "{lj} {le}");
    assert!(
        lj["ended"].as_str().unwrap().contains("link dropped"),
        "{lj}"
    );
    assert!(lj["received_frames"].as_u64().unwrap() > 0, "{lj}");
}

/// Speech that is not speech, handed to the commands that take it: one line, exit 1, before
/// anything else runs (a call does not enrol a face first).
#[test]
fn speech_files_that_are_not_are_refused_in_one_line() {
    let d = tmp("speech");
    let not_wav = d.join("not.wav");
    std::fs::write(&not_wav, b"this is not a WAV file").unwrap();
    let cut = d.join("cut.wav");
    std::fs::write(&cut, b"RIFF\x10\x00\x00\x00WAVEfmt ").unwrap();
    let eight = d.join("eight.wav");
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
    for bad in [&not_wav, &cut, &eight] {
        let bad = bad.to_string_lossy().into_owned();
        let out = d.join("o.wav").to_string_lossy().into_owned();
        let cases: [Vec<&str>; 2] = [
            vec!["voice", &bad, "-o", &out],
            vec![
                "call",
                "--headless",
                "--listen",
                "127.0.0.1:0",
                "--audio-input",
                &bad,
            ],
        ];
        for args in cases {
            let t0 = std::time::Instant::now();
            let o = run(bin().args(&args));
            let e = stderr(&o);
            assert_eq!(o.status.code(), Some(1), "{args:?}: {e}");
            assert_eq!(e.trim().lines().count(), 1, "{args:?}: {e}");
            assert!(e.contains(&bad), "{args:?}: {e}");
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "{args:?} took {:?}",
                t0.elapsed()
            );
        }
    }
}
