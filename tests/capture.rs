//! Frame sources against the shared clips and against synthetic files with known answers.

mod require;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use facecall::capture::{
    open_source, spawn_capture, CameraSource, CaptureError, Frame, FrameSource, ImageSequence,
    SourceInfo, Y4mReader, Y4mWriter,
};

/// A fresh directory under the system temp dir; removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        static N: AtomicU64 = AtomicU64::new(0);
        let dir = std::env::temp_dir().join(format!(
            "facecall-capture-{tag}-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }

    fn file(&self, name: &str, bytes: &[u8]) -> PathBuf {
        let p = self.0.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn err_text(r: Result<impl Sized, CaptureError>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

fn open_err(path: &Path) -> String {
    err_text(Y4mReader::open(path))
}

// ---------------------------------------------------------------- shared clips

#[test]
fn every_clip_opens_and_its_frame_count_matches_the_file_size() {
    let clips = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/clips");
    let Ok(dir) = std::fs::read_dir(&clips) else {
        require::missing(&format!("{} is absent", clips.display()));
        return;
    };
    let mut paths: Vec<PathBuf> = dir
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "y4m"))
        .collect();
    paths.sort();
    assert!(!paths.is_empty(), "no clips in {}", clips.display());
    for path in paths {
        let bytes_total = std::fs::metadata(&path).unwrap().len();
        let head = std::fs::read(&path).unwrap();
        let line_end = head.iter().position(|&b| b == b'\n').unwrap();
        let line = std::str::from_utf8(&head[..line_end]).unwrap();
        let tag = |c: char| {
            line.split(' ')
                .find_map(|t| t.strip_prefix(c))
                .and_then(|v| v.parse::<u64>().ok())
                .unwrap()
        };
        let (w, h) = (tag('W'), tag('H'));
        // All shared clips are 4:2:0 with even sizes and plain FRAME headers.
        let per_frame = 6 + w * h * 3 / 2;
        let body = bytes_total - line_end as u64 - 1;
        assert_eq!(body % per_frame, 0, "{}", path.display());
        let expected = body / per_frame;

        let mut src = open_source(path.to_str().unwrap()).unwrap();
        let info = src.info().clone();
        assert_eq!((info.width as u64, info.height as u64), (w, h));
        assert_eq!(info.frames, Some(expected), "{}", info.description);
        assert!(info.fps_num > 0 && info.fps_den > 0);
        let mut n = 0u64;
        while let Some(f) = src.next_frame().unwrap() {
            assert_eq!(f.pts, n);
            assert_eq!((f.width, f.height), (info.width, info.height));
            assert_eq!(f.rgba.len() as u64, w * h * 4);
            if n == 0 {
                assert!(f.rgba.iter().skip(3).step_by(4).all(|&a| a == 255));
                // Real footage is not a flat colour: conversion must have produced variety.
                let first = &f.rgba[..3];
                assert!(f.rgba.chunks_exact(4).any(|p| &p[..3] != first));
            }
            n += 1;
        }
        assert_eq!(n, expected, "{}", path.display());
        eprintln!("{}: {n} frames ok", info.description);
    }
}

// ---------------------------------------------------------------- synthetic y4m

/// A 4x2 picture: left 2x2 block one YUV colour, right 2x2 block another.
struct TwoBlocks {
    left: [u8; 3],
    right: [u8; 3],
}

impl TwoBlocks {
    /// Planes for the chroma layout named by `c` ("420", "422", "444", "mono").
    fn planes(&self, c: &str) -> Vec<u8> {
        let px = |x: usize| if x < 2 { self.left } else { self.right };
        let mut out: Vec<u8> = (0..2).flat_map(|_| (0..4).map(move |x| px(x)[0])).collect();
        let (cw, ch) = match c {
            "420" => (2, 1),
            "422" => (2, 2),
            "444" => (4, 2),
            _ => return out,
        };
        for k in 1..3 {
            for _ in 0..ch {
                for cx in 0..cw {
                    out.push(px(cx * 4 / cw)[k]);
                }
            }
        }
        out
    }
}

fn y4m_bytes(header: &str, frames: &[Vec<u8>]) -> Vec<u8> {
    let mut v = format!("{header}\n").into_bytes();
    for f in frames {
        v.extend_from_slice(b"FRAME\n");
        v.extend_from_slice(f);
    }
    v
}

fn assert_close(got: &[u8], want: [u8; 3], tol: i32, what: &str) {
    for k in 0..3 {
        assert!(
            (got[k] as i32 - want[k] as i32).abs() <= tol,
            "{what}: got {:?}, want {:?}",
            &got[..4],
            want
        );
    }
    assert_eq!(got[3], 255, "{what}: alpha");
}

// BT.601 limited range: red, blue; full range: red, blue.
const RED_LIMITED: [u8; 3] = [81, 90, 240];
const BLUE_LIMITED: [u8; 3] = [41, 240, 110];
const RED_FULL: [u8; 3] = [76, 85, 255];
const BLUE_FULL: [u8; 3] = [29, 255, 107];

#[test]
fn header_variants_decode_to_the_expected_colours() {
    let dir = TempDir::new("variants");
    let colour = TwoBlocks {
        left: RED_LIMITED,
        right: BLUE_LIMITED,
    };
    let full = TwoBlocks {
        left: RED_FULL,
        right: BLUE_FULL,
    };
    let cases: &[(&str, &str, &TwoBlocks)] = &[
        (
            "YUV4MPEG2 W4 H2 F25:1 Ip A1:1 C420jpeg XYSCSS=420JPEG",
            "420",
            &colour,
        ),
        (
            "YUV4MPEG2 W4 H2 F25:1 Ip A1:1 C420mpeg2 XYSCSS=420MPEG2",
            "420",
            &colour,
        ),
        (
            "YUV4MPEG2 W4 H2 F25:1 It A10:11 C420paldv XYSCSS=420PALDV",
            "420",
            &colour,
        ),
        ("YUV4MPEG2 W4 H2 F30000:1001 C420", "420", &colour),
        ("YUV4MPEG2 W4 H2 F25:1", "420", &colour),
        (
            "YUV4MPEG2 C420jpeg A0:0 XCOLORRANGE=LIMITED Ip F24:1 H2 W4",
            "420",
            &colour,
        ),
        ("YUV4MPEG2 W4 H2 F25:1 Ip A1:1 C422", "422", &colour),
        ("YUV4MPEG2 W4 H2 F25:1 C444 XFOO=bar", "444", &colour),
        (
            "YUV4MPEG2 W4 H2 F25:1 C420mpeg2 XCOLORRANGE=FULL",
            "420",
            &full,
        ),
        (
            "YUV4MPEG2 W4 H2 F25:1 XCOLORRANGE=FULL C444 Ib",
            "444",
            &full,
        ),
    ];
    for (i, (header, layout, blocks)) in cases.iter().enumerate() {
        let p = dir.file(
            &format!("v{i}.y4m"),
            &y4m_bytes(header, &[blocks.planes(layout), blocks.planes(layout)]),
        );
        let mut r = Y4mReader::open(&p).unwrap();
        assert_eq!(r.info().frames, Some(2), "{header}");
        assert_eq!((r.info().width, r.info().height), (4, 2), "{header}");
        for pts in 0..2 {
            let f = r.next_frame().unwrap().unwrap();
            assert_eq!(f.pts, pts);
            for row in 0..2 {
                let at = |x: usize| &f.rgba[(row * 4 + x) * 4..];
                assert_close(at(0), [255, 0, 0], 2, header);
                assert_close(at(1), [255, 0, 0], 2, header);
                assert_close(at(2), [0, 0, 255], 2, header);
                assert_close(at(3), [0, 0, 255], 2, header);
            }
        }
        assert!(r.next_frame().unwrap().is_none(), "{header}: clean EOF");
        // A clean end stays a clean end.
        assert!(r.next_frame().unwrap().is_none(), "{header}");
    }
    let fps = Y4mReader::open(dir.0.join("v3.y4m")).unwrap();
    assert_eq!((fps.info().fps_num, fps.info().fps_den), (30000, 1001));
}

#[test]
fn mono_decodes_to_grey() {
    let dir = TempDir::new("mono");
    let planes = vec![16, 235, 126, 126, 16, 235, 126, 126];
    let p = dir.file(
        "m.y4m",
        &y4m_bytes("YUV4MPEG2 W4 H2 F25:1 Ip A1:1 Cmono", &[planes]),
    );
    let mut r = open_source(p.to_str().unwrap()).unwrap();
    let f = r.next_frame().unwrap().unwrap();
    for (x, want) in [0u8, 255, 128, 128].iter().enumerate() {
        assert_close(&f.rgba[x * 4..], [*want; 3], 1, "mono");
    }
    assert!(r.next_frame().unwrap().is_none());
}

#[test]
fn frame_headers_with_parameters_are_read() {
    let dir = TempDir::new("fparams");
    let b = TwoBlocks {
        left: RED_LIMITED,
        right: BLUE_LIMITED,
    };
    let mut bytes = b"YUV4MPEG2 W4 H2 F25:1 C420\n".to_vec();
    for hdr in ["FRAME Ip\n", "FRAME XFOO=1 A1:1\n"] {
        bytes.extend_from_slice(hdr.as_bytes());
        bytes.extend_from_slice(&b.planes("420"));
    }
    let p = dir.file("f.y4m", &bytes);
    let mut r = Y4mReader::open(&p).unwrap();
    assert!(r.next_frame().unwrap().is_some());
    assert!(r.next_frame().unwrap().is_some());
    assert!(r.next_frame().unwrap().is_none());
}

#[test]
fn bad_files_give_clear_errors() {
    let dir = TempDir::new("bad");
    let planes = TwoBlocks {
        left: RED_LIMITED,
        right: BLUE_LIMITED,
    }
    .planes("420");
    let frame_len = planes.len();

    // Truncated last frame: the full frame reads, the cut one is an error, not an EOF.
    let mut cut = y4m_bytes(
        "YUV4MPEG2 W4 H2 F25:1 C420jpeg",
        &[planes.clone(), planes.clone()],
    );
    cut.truncate(cut.len() - 5);
    let p = dir.file("cut.y4m", &cut);
    let mut r = Y4mReader::open(&p).unwrap();
    assert_eq!(r.info().frames, None);
    assert!(r.next_frame().unwrap().is_some());
    let e = err_text(r.next_frame());
    let want = format!(
        "truncated frame 1 (got {} of {frame_len} bytes)",
        frame_len - 5
    );
    assert!(e.contains(&want) && e.contains("cut.y4m"), "{e}");

    // Only the frame header survived.
    let mut cut = y4m_bytes("YUV4MPEG2 W4 H2 F25:1", std::slice::from_ref(&planes));
    cut.extend_from_slice(b"FRAME\n");
    let p = dir.file("cut2.y4m", &cut);
    let mut r = Y4mReader::open(&p).unwrap();
    assert!(r.next_frame().unwrap().is_some());
    let e = err_text(r.next_frame());
    assert!(
        e.contains(&format!("truncated frame 1 (got 0 of {frame_len} bytes)")),
        "{e}"
    );

    let e = open_err(&dir.file("garbage.y4m", b"\x89PNG\r\n\x1a\nthis is not a video"));
    assert!(e.contains("garbage.y4m") && e.contains("not a y4m"), "{e}");
    let e = open_err(&dir.file("empty.y4m", b""));
    assert!(e.contains("empty"), "{e}");
    let e = open_err(&dir.file("long.y4m", &vec![b'Y'; 100_000]));
    assert!(e.contains("not a y4m"), "{e}");

    let e = open_err(&dir.file("w0.y4m", b"YUV4MPEG2 W0 H2 F25:1\n"));
    assert!(e.contains("zero width W0"), "{e}");
    let e = open_err(&dir.file("noh.y4m", b"YUV4MPEG2 W4 F25:1\n"));
    assert!(e.contains("missing height"), "{e}");
    let e = open_err(&dir.file("now.y4m", b"YUV4MPEG2 H4 F25:1\n"));
    assert!(e.contains("missing width"), "{e}");
    let e = open_err(&dir.file("wx.y4m", b"YUV4MPEG2 Wfour H4 F25:1\n"));
    assert!(e.contains("bad width Wfour"), "{e}");
    let e = open_err(&dir.file("huge.y4m", b"YUV4MPEG2 W1000000 H2 F25:1\n"));
    assert!(e.contains("W1000000") && e.contains("16384"), "{e}");
    let e = open_err(&dir.file("huge2.y4m", b"YUV4MPEG2 W99999999999999999999 H2\n"));
    assert!(e.contains("bad width"), "{e}");
    let e = open_err(&dir.file("area.y4m", b"YUV4MPEG2 W16384 H16384 F25:1\n"));
    assert!(e.contains("pixels"), "{e}");
    let e = open_err(&dir.file("fps.y4m", b"YUV4MPEG2 W4 H2 F25:0\n"));
    assert!(e.contains("bad frame rate F25:0"), "{e}");
    let e = open_err(&dir.file("range.y4m", b"YUV4MPEG2 W4 H2 XCOLORRANGE=SOME\n"));
    assert!(e.contains("XCOLORRANGE=SOME"), "{e}");
    let e = open_err(&dir.file("nonl.y4m", b"YUV4MPEG2 W4 H2 F25:1"));
    assert!(e.contains("truncated stream header"), "{e}");

    let e = open_err(&dir.file("p10.y4m", b"YUV4MPEG2 W4 H2 F25:1 C420p10 XYSCSS=420P10\n"));
    assert!(
        e.contains("unsupported colour space C420p10 (only 8-bit 4:2:0, 4:2:2, 4:4:4 and mono)"),
        "{e}"
    );
    let e = open_err(&dir.file("a.y4m", b"YUV4MPEG2 W4 H2 C444alpha\n"));
    assert!(e.contains("unsupported colour space C444alpha"), "{e}");

    let mut bad = y4m_bytes("YUV4MPEG2 W4 H2 F25:1", std::slice::from_ref(&planes));
    bad.extend_from_slice(b"FRAMEX\n");
    bad.extend_from_slice(&planes);
    let p = dir.file("fh.y4m", &bad);
    let mut r = Y4mReader::open(&p).unwrap();
    assert!(r.next_frame().unwrap().is_some());
    let e = err_text(r.next_frame());
    assert!(e.contains("bad frame header at frame 1"), "{e}");

    let e = open_err(&dir.0.join("missing.y4m"));
    assert!(
        e.contains("missing.y4m") && e.contains("no such file"),
        "{e}"
    );
    let e = err_text(open_source(dir.0.join("missing.y4m").to_str().unwrap()));
    assert!(e.contains("no such file"), "{e}");
}

// ---------------------------------------------------------------- writer

fn gradient(w: u32, h: u32, pts: u64) -> Frame {
    let mut rgba = Vec::with_capacity((w * h * 4) as usize);
    for y in 0..h {
        for x in 0..w {
            rgba.extend_from_slice(&[
                // Gentle slopes (a few levels per pixel), like real footage: the 4:2:0
                // chroma then costs little, and a colour-matrix bug would stand out.
                (20 + x * 3 + pts as u32 * 3) as u8,
                (30 + y * 2) as u8,
                (200 - x - y) as u8,
                255,
            ]);
        }
    }
    Frame {
        width: w,
        height: h,
        pts,
        rgba,
    }
}

#[test]
fn writer_round_trips_within_tolerance() {
    let dir = TempDir::new("write");
    // Odd sizes exercise the partial 2x2 chroma blocks at the right and bottom edges.
    for (w, h) in [(64u32, 48u32), (33, 17)] {
        let p = dir.0.join(format!("rt{w}.y4m"));
        let mut wr = Y4mWriter::create(&p, w, h, 30000, 1001).unwrap();
        let frames: Vec<Frame> = (0..3).map(|i| gradient(w, h, i)).collect();
        for f in &frames {
            wr.write_frame(f).unwrap();
        }
        wr.finish().unwrap();

        let head = std::fs::read(&p).unwrap();
        assert!(head.starts_with(
            format!("YUV4MPEG2 W{w} H{h} F30000:1001 Ip A1:1 C420mpeg2 XCOLORRANGE=LIMITED\n")
                .as_bytes()
        ));
        let mut r = Y4mReader::open(&p).unwrap();
        assert_eq!(r.info().frames, Some(3));
        for want in &frames {
            let got = r.next_frame().unwrap().unwrap();
            assert_eq!((got.width, got.height, got.pts), (w, h, want.pts));
            let (mut max, mut sum) = (0i32, 0i64);
            for (a, b) in got.rgba.iter().zip(&want.rgba) {
                let d = (*a as i32 - *b as i32).abs();
                max = max.max(d);
                sum += d as i64;
            }
            let mean = sum as f64 / got.rgba.len() as f64;
            eprintln!(
                "round trip {w}x{h} frame {}: max {max}, mean {mean:.2}",
                want.pts
            );
            assert!(max <= 6 && mean < 1.2, "{w}x{h}: max {max}, mean {mean:.2}");
        }
        assert!(r.next_frame().unwrap().is_none());
    }
    // Flat colours survive exactly enough to be recognised.
    let p = dir.0.join("flat.y4m");
    let mut wr = Y4mWriter::create(&p, 4, 4, 25, 1).unwrap();
    let mut rgba = Vec::new();
    for _ in 0..16 {
        rgba.extend_from_slice(&[200, 30, 90, 255]);
    }
    wr.write_frame(&Frame {
        width: 4,
        height: 4,
        pts: 0,
        rgba,
    })
    .unwrap();
    wr.finish().unwrap();
    let f = Y4mReader::open(&p).unwrap().next_frame().unwrap().unwrap();
    for px in f.rgba.chunks_exact(4) {
        assert_close(px, [200, 30, 90], 2, "flat");
    }
}

#[test]
fn writer_rejects_frames_of_another_size() {
    let dir = TempDir::new("wsize");
    let mut wr = Y4mWriter::create(dir.0.join("x.y4m"), 8, 8, 25, 1).unwrap();
    let e = err_text(wr.write_frame(&gradient(4, 4, 0)));
    assert!(e.contains("4x4"), "{e}");
    let e = err_text(Y4mWriter::create(dir.0.join("y.y4m"), 8, 8, 0, 1));
    assert!(e.contains("frame rate"), "{e}");
}

// ---------------------------------------------------------------- image sequences

fn png(dir: &TempDir, name: &str, w: u32, h: u32, rgb: [u8; 3]) -> PathBuf {
    let img = image::RgbaImage::from_pixel(w, h, image::Rgba([rgb[0], rgb[1], rgb[2], 255]));
    let p = dir.0.join(name);
    img.save(&p).unwrap();
    p
}

#[test]
fn image_sequence_from_a_directory_and_a_glob() {
    let dir = TempDir::new("seq");
    // Written out of order: the sequence must come back sorted by name.
    png(&dir, "f_002.png", 16, 8, [0, 0, 200]);
    png(&dir, "f_000.png", 16, 8, [200, 0, 0]);
    png(&dir, "f_001.png", 16, 8, [0, 200, 0]);
    dir.file("notes.txt", b"not an image");
    let want = [[200, 0, 0], [0, 200, 0], [0, 0, 200]];

    let mut by_dir = open_source(dir.0.to_str().unwrap()).unwrap();
    let pattern = format!("{}/f_*.png", dir.0.display());
    let mut by_glob = open_source(&pattern).unwrap();
    let mut with_fps: Box<dyn FrameSource> = Box::new(ImageSequence::from_dir(&dir.0, 10).unwrap());
    assert_eq!(with_fps.info().fps_num, 10);
    for src in [&mut by_dir, &mut by_glob, &mut with_fps] {
        let info: SourceInfo = src.info().clone();
        assert_eq!((info.width, info.height, info.frames), (16, 8, Some(3)));
        for (i, rgb) in want.iter().enumerate() {
            let f = src.next_frame().unwrap().unwrap();
            assert_eq!((f.width, f.height, f.pts), (16, 8, i as u64));
            assert_eq!(f.rgba.len(), 16 * 8 * 4);
            assert_close(&f.rgba, *rgb, 0, &info.description);
        }
        assert!(src.next_frame().unwrap().is_none());
    }
    assert_eq!(by_dir.info().fps_num, 25);
}

#[test]
fn image_sequence_errors() {
    let dir = TempDir::new("seqbad");
    png(&dir, "a.png", 16, 8, [1, 2, 3]);
    png(&dir, "b.png", 8, 8, [1, 2, 3]);
    dir.file("c.jpg", b"this is no jpeg");
    let mut s = ImageSequence::from_dir(&dir.0, 25).unwrap();
    assert!(s.next_frame().unwrap().is_some());
    let e = err_text(s.next_frame());
    assert!(
        e.contains("b.png") && e.contains("8x8") && e.contains("16x8"),
        "{e}"
    );
    let e = err_text(s.next_frame());
    assert!(e.contains("c.jpg") && e.contains("cannot decode"), "{e}");
    assert!(s.next_frame().unwrap().is_none());

    let empty = TempDir::new("seqempty");
    let e = err_text(open_source(empty.0.to_str().unwrap()));
    assert!(e.contains("no .png/.jpg/.jpeg images"), "{e}");
    let e = err_text(open_source(&format!("{}/*.png", empty.0.display())));
    assert!(e.contains("no files match"), "{e}");
    let e = err_text(ImageSequence::from_glob("[", 25));
    assert!(e.contains("bad glob pattern"), "{e}");
}

// ---------------------------------------------------------------- camera

#[test]
fn camera_absent_is_a_clean_error() {
    if Path::new("/dev/video0").exists() {
        eprintln!("skipped: /dev/video0 exists, a camera may really be there");
        return;
    }
    let e = err_text(CameraSource::open(None));
    assert!(e.contains("no camera"), "{e}");
    let e = err_text(CameraSource::open(Some(3)));
    assert!(e.contains("no camera"), "{e}");
    let e = err_text(open_source("camera"));
    assert!(e.contains("no camera"), "{e}");
    let e = err_text(open_source("camera:1"));
    assert!(e.contains("no camera"), "{e}");
    assert!(facecall::capture::list_cameras().is_empty());
}

#[test]
fn bad_specs_are_rejected() {
    let e = err_text(open_source("camera:front"));
    assert!(e.contains("camera:front"), "{e}");
    let dir = TempDir::new("spec");
    let p = dir.file("clip.mp4", b"not supported");
    let e = err_text(open_source(p.to_str().unwrap()));
    assert!(e.contains("expected a .y4m file"), "{e}");
}

// ---------------------------------------------------------------- capture thread

/// Numbered 1x1 frames; `None` = endless.
struct Numbered {
    info: SourceInfo,
    limit: Option<u64>,
    next: u64,
}

impl Numbered {
    fn boxed(limit: Option<u64>) -> Box<dyn FrameSource> {
        Box::new(Numbered {
            info: SourceInfo {
                width: 1,
                height: 1,
                fps_num: 25,
                fps_den: 1,
                frames: limit,
                description: "numbered".into(),
            },
            limit,
            next: 0,
        })
    }
}

impl FrameSource for Numbered {
    fn info(&self) -> &SourceInfo {
        &self.info
    }
    fn next_frame(&mut self) -> Result<Option<Frame>, CaptureError> {
        if Some(self.next) == self.limit {
            return Ok(None);
        }
        self.next += 1;
        Ok(Some(Frame {
            width: 1,
            height: 1,
            pts: self.next - 1,
            rgba: vec![self.next as u8, 0, 0, 255],
        }))
    }
}

fn wait_finished(h: &facecall::capture::CaptureHandle) {
    let start = std::time::Instant::now();
    while !h.is_finished() {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "capture thread did not finish"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[test]
fn slow_consumer_gets_the_newest_frames() {
    let n = 50;
    let h = spawn_capture(Numbered::boxed(Some(n)), 2, false);
    wait_finished(&h);
    let got: Vec<u64> = h.frames.iter().map(|f| f.unwrap().pts).collect();
    assert_eq!(got, vec![n - 2, n - 1]);
    assert_eq!(h.dropped(), n - 2);
}

#[test]
fn fast_consumer_loses_nothing() {
    let h = spawn_capture(Numbered::boxed(Some(20)), 4, true);
    let got: Vec<u64> = h.frames.iter().map(|f| f.unwrap().pts).collect();
    assert_eq!(got, (0..20).collect::<Vec<_>>());
    assert_eq!(h.dropped(), 0);
}

#[test]
fn errors_end_the_stream() {
    let dir = TempDir::new("thread-err");
    let planes = TwoBlocks {
        left: RED_LIMITED,
        right: BLUE_LIMITED,
    }
    .planes("420");
    let mut cut = y4m_bytes("YUV4MPEG2 W4 H2 F25:1", &[planes.clone(), planes]);
    cut.truncate(cut.len() - 1);
    let p = dir.file("cut.y4m", &cut);
    let h = spawn_capture(open_source(p.to_str().unwrap()).unwrap(), 8, false);
    let items: Vec<_> = h.frames.iter().collect();
    assert_eq!(items.len(), 2);
    assert!(items[0].is_ok());
    let e = items[1]
        .as_ref()
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains("truncated frame 1"), "{e}");
}

#[test]
fn stopping_ends_an_endless_source_even_when_nobody_reads() {
    let (done_tx, done_rx) = crossbeam_channel::bounded(1);
    let dropped = Arc::new(AtomicU64::new(0));
    let seen = dropped.clone();
    std::thread::spawn(move || {
        let h = spawn_capture(Numbered::boxed(None), 2, false);
        std::thread::sleep(Duration::from_millis(30));
        seen.store(h.dropped(), Ordering::Relaxed);
        drop(h);
        let _ = done_tx.send(());
    });
    assert!(
        done_rx.recv_timeout(Duration::from_secs(10)).is_ok(),
        "dropping the handle hung"
    );
    assert!(dropped.load(Ordering::Relaxed) > 0);

    // stop() alone ends the stream for a reader too.
    let h = spawn_capture(Numbered::boxed(None), 2, true);
    assert!(h.frames.recv().is_ok());
    h.stop();
    let rest = h.frames.iter().count();
    assert!(rest <= 3, "{rest} frames after stop");
    wait_finished(&h);
}
