//! Haar-cascade face detector on real stills and clips (`../shared/data`), plus the negative and
//! error cases. Data-driven tests skip, with a printed reason, where the data is absent.

mod require;

use facecall::analysis::detect::{detect_faces, Cascade, DetectParams, Detection};
use std::path::{Path, PathBuf};
use std::time::Instant;

fn data_dir() -> Option<PathBuf> {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    if d.is_dir() {
        Some(d)
    } else {
        require::missing(&format!("{} is absent", d.display()));
        None
    }
}

/// Luma (BT.601 weights, as OpenCV's `cvtColor(…, BGR2GRAY)`) of interleaved RGB bytes.
fn luma_of_rgb(rgb: &[u8]) -> Vec<f32> {
    rgb.chunks_exact(3)
        .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
        .collect()
}

/// Binary PPM (P6, maxval 255): the crate's `image` build has no PNM decoder.
fn read_ppm(bytes: &[u8]) -> (Vec<f32>, u32, u32) {
    let mut fields = Vec::new();
    let mut i = 0;
    while fields.len() < 4 {
        while bytes[i].is_ascii_whitespace() {
            i += 1;
        }
        if bytes[i] == b'#' {
            while bytes[i] != b'\n' {
                i += 1;
            }
            continue;
        }
        let start = i;
        while !bytes[i].is_ascii_whitespace() {
            i += 1;
        }
        fields.push(std::str::from_utf8(&bytes[start..i]).unwrap().to_string());
    }
    assert_eq!(fields[0], "P6");
    assert_eq!(fields[3], "255");
    let (w, h): (u32, u32) = (fields[1].parse().unwrap(), fields[2].parse().unwrap());
    let px = &bytes[i + 1..][..(w * h * 3) as usize];
    (luma_of_rgb(px), w, h)
}

fn load_still(path: &Path) -> (Vec<f32>, u32, u32) {
    if path.extension().is_some_and(|e| e == "ppm") {
        return read_ppm(&std::fs::read(path).unwrap());
    }
    let img = image::open(path).unwrap().to_rgb8();
    let (w, h) = img.dimensions();
    (luma_of_rgb(img.as_raw()), w, h)
}

/// iBUG `.pts`: `version: 1`, `n_points: 68`, `{`, 68 lines `x y`, `}`.
fn read_pts(path: &Path) -> Vec<[f32; 2]> {
    let text = std::fs::read_to_string(path).unwrap();
    let body = text.split('{').nth(1).unwrap().split('}').next().unwrap();
    let pts: Vec<[f32; 2]> = body
        .lines()
        .filter_map(|l| {
            let mut it = l.split_whitespace().map(|t| t.parse::<f32>().unwrap());
            Some([it.next()?, it.next()?])
        })
        .collect();
    assert_eq!(pts.len(), 68, "{}", path.display());
    pts
}

/// Luma plane of frame `index` of a YUV4MPEG2 4:2:0 clip.
fn y4m_luma(path: &Path, index: usize) -> (Vec<f32>, u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    let nl = bytes.iter().position(|&b| b == b'\n').unwrap();
    let header = std::str::from_utf8(&bytes[..nl]).unwrap();
    let dim = |tag: char| -> u32 {
        header
            .split(' ')
            .find_map(|t| t.strip_prefix(tag))
            .unwrap()
            .parse()
            .unwrap()
    };
    let (w, h) = (dim('W'), dim('H'));
    let plane = (w * h) as usize;
    let frame = plane + 2 * (w.div_ceil(2) * h.div_ceil(2)) as usize;
    let mut at = nl + 1;
    for _ in 0..index {
        at += bytes[at..].iter().position(|&b| b == b'\n').unwrap() + 1 + frame;
    }
    assert!(bytes[at..].starts_with(b"FRAME"));
    at += bytes[at..].iter().position(|&b| b == b'\n').unwrap() + 1;
    let luma = bytes[at..at + plane].iter().map(|&b| b as f32).collect();
    (luma, w, h)
}

/// Reference landmark `point` of `frame` from `landmarks/<clip>.ref.jsonl`.
fn ref_point(data: &Path, clip: &str, frame: u64, point: usize) -> Option<[f32; 2]> {
    let text = std::fs::read_to_string(data.join(format!("landmarks/{clip}.ref.jsonl"))).ok()?;
    text.lines().find_map(|l| {
        let v: serde_json::Value = serde_json::from_str(l).ok()?;
        if v["frame"].as_u64()? != frame {
            return None;
        }
        let p = &v["points"][point.to_string()];
        Some([p[0].as_f64()? as f32, p[1].as_f64()? as f32])
    })
}

fn contains(d: &Detection, p: [f32; 2]) -> bool {
    p[0] >= d.x && p[0] <= d.x + d.w && p[1] >= d.y && p[1] <= d.y + d.h
}

fn fmt(d: &Detection) -> String {
    format!(
        "[{:.0},{:.0} {:.0}x{:.0} n={}]",
        d.x, d.y, d.w, d.h, d.neighbours
    )
}

/// Intersection over union of a detection and an `[x, y, w, h]` box.
fn iou(d: &Detection, r: [f32; 4]) -> f32 {
    let ix = (d.x + d.w).min(r[0] + r[2]) - d.x.max(r[0]);
    let iy = (d.y + d.h).min(r[1] + r[3]) - d.y.max(r[1]);
    let inter = ix.max(0.0) * iy.max(0.0);
    inter / (d.w * d.h + r[2] * r[3] - inter)
}

/// What OpenCV 4.14 (`opencv-python-headless`) gives for the same cascade, the same grey image
/// and the same settings (`detectMultiScale(gray, 1.1, 3, 0, (24, 24))`), `[x, y, w, h]`, for
/// the face containing the reference nose tip. OpenCV 3+ resizes the image instead of scaling
/// the features and steps 2 resized pixels while the scale is ≤ 2, so boxes agree to a few
/// pixels rather than exactly.
const OPENCV_BOXES: &[(&str, [f32; 4])] = &[
    ("takeo.ppm", [32.0, 59.0, 103.0, 103.0]),
    ("breakingbad.jpg", [605.0, 172.0, 265.0, 265.0]),
    ("akiyo_cif", [128.0, 78.0, 96.0, 96.0]),
    ("foreman_cif", [105.0, 74.0, 175.0, 175.0]),
    ("cap12_400x300", [145.0, 100.0, 130.0, 130.0]),
    ("franck_360x288", [116.0, 57.0, 168.0, 168.0]),
    ("single_face_640x360", [195.0, 90.0, 198.0, 198.0]),
    ("face5_524x524", [100.0, 156.0, 306.0, 306.0]),
    ("d9_512x480", [102.0, 88.0, 293.0, 293.0]),
    ("carphone_qcif", [61.0, 34.0, 60.0, 60.0]),
    ("claire_qcif", [67.0, 46.0, 40.0, 40.0]),
    ("mother_daughter_cif", [82.0, 158.0, 84.0, 84.0]),
    ("men_whisper_640x320", [169.0, 161.0, 150.0, 150.0]),
];

fn opencv_box(name: &str) -> Option<[f32; 4]> {
    OPENCV_BOXES
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, b)| *b)
}

/// Checks that some detection matches OpenCV's box for `name` (IoU ≥ 0.8).
fn assert_matches_opencv(name: &str, dets: &[Detection]) {
    let Some(b) = opencv_box(name) else { return };
    let best = dets.iter().map(|d| iou(d, b)).fold(0.0f32, f32::max);
    assert!(
        best >= 0.8,
        "{name}: best IoU with OpenCV's {b:?} is {best:.2}"
    );
}

#[test]
fn stills_find_the_annotated_face() {
    let Some(data) = data_dir() else { return };
    let cascade = Cascade::frontal_face();
    for name in ["einstein.jpg", "breakingbad.jpg", "takeo.ppm"] {
        let path = data.join("stills").join(name);
        let (luma, w, h) = load_still(&path);
        let pts = read_pts(&path.with_extension("pts"));
        let nose = pts[30];
        let eyes = ((pts[45][0] - pts[36][0]).powi(2) + (pts[45][1] - pts[36][1]).powi(2)).sqrt();
        let expect = 2.5 * eyes;
        let t = Instant::now();
        let dets = detect_faces(&luma, w, h, cascade, &DetectParams::default());
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let all: Vec<String> = dets.iter().map(fmt).collect();
        let hit = dets
            .iter()
            .find(|d| contains(d, nose) && d.w >= 0.5 * expect && d.w <= 2.0 * expect);
        println!(
            "{name} {w}x{h}: nose ({:.0},{:.0}), expected width ~{expect:.0}; {ms:.0} ms; \
             annotated face {}; all: {}",
            nose[0],
            nose[1],
            hit.map(fmt).unwrap_or_else(|| "MISSED".into()),
            all.join(" ")
        );
        assert_matches_opencv(name, &dets);
        if name == "breakingbad.jpg" {
            // The annotated face (the man on the right) is turned about 40° away from the
            // camera: beyond what the frontal cascade was trained on. OpenCV's own
            // detectMultiScale misses it too (one raw window there, so no group at
            // min_neighbours 3); the frontal face beside it is found, as checked above.
            assert!(
                hit.is_none(),
                "{name}: the turned face is now found: update this test"
            );
            continue;
        }
        assert!(hit.is_some(), "{name}: no detection around the nose tip");
    }
}

#[test]
fn clips_first_frame_find_the_reference_face() {
    let Some(data) = data_dir() else { return };
    let cascade = Cascade::frontal_face();
    for clip in [
        "akiyo_cif",
        "foreman_cif",
        "cap12_400x300",
        "franck_360x288",
        "single_face_640x360",
        "face5_524x524",
        "d9_512x480",
        // QCIF faces are about 40–60 px: the 24-px minimum window must find them.
        "carphone_qcif",
        "claire_qcif",
        "mother_daughter_cif",
        "men_whisper_640x320",
    ] {
        let (luma, w, h) = y4m_luma(&data.join(format!("clips/{clip}.y4m")), 0);
        let nose = ref_point(&data, clip, 0, 30).expect("reference nose tip for frame 0");
        let t = Instant::now();
        let dets = detect_faces(&luma, w, h, cascade, &DetectParams::default());
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let all: Vec<String> = dets.iter().map(fmt).collect();
        println!(
            "{clip} {w}x{h}: nose ({:.0},{:.0}); {ms:.0} ms; {}",
            nose[0],
            nose[1],
            all.join(" ")
        );
        assert!(
            dets.iter().any(|d| contains(d, nose)),
            "{clip}: no detection contains the reference nose tip"
        );
        assert_matches_opencv(clip, &dets);
    }
}

#[test]
fn empty_room_gives_no_face() {
    let Some(data) = data_dir() else { return };
    let (luma, w, h) = y4m_luma(&data.join("clips/bowing_qcif.y4m"), 10);
    let dets = detect_faces(
        &luma,
        w,
        h,
        Cascade::frontal_face(),
        &DetectParams::default(),
    );
    let all: Vec<String> = dets.iter().map(fmt).collect();
    assert!(dets.is_empty(), "bowing_qcif frame 10: {}", all.join(" "));
}

#[test]
fn flat_and_tiny_images_give_nothing() {
    let c = Cascade::frontal_face();
    let p = DetectParams::default();
    for v in [0.0, 128.0, 255.0] {
        assert!(detect_faces(&vec![v; 320 * 240], 320, 240, c, &p).is_empty());
    }
    // Smaller than the 24×24 window, zero-sized, or a buffer shorter than claimed.
    assert!(detect_faces(&[100.0; 23 * 40], 23, 40, c, &p).is_empty());
    assert!(detect_faces(&[], 0, 0, c, &p).is_empty());
    assert!(detect_faces(&[1.0; 10], 64, 64, c, &p).is_empty());
    // Out-of-range values and NaN must not panic.
    let odd: Vec<f32> = (0..97 * 61)
        .map(|i| match i % 5 {
            0 => f32::NAN,
            1 => -50.0,
            2 => 900.0,
            _ => (i % 256) as f32,
        })
        .collect();
    let _ = detect_faces(&odd, 97, 61, c, &p);
}

#[test]
fn roi_outside_or_degenerate_is_harmless() {
    let c = Cascade::frontal_face();
    let img: Vec<f32> = (0..160 * 120).map(|i| ((i * 7919) % 256) as f32).collect();
    for roi in [
        [-500, -500, -100, -100],
        [1000, 1000, 2000, 2000],
        [50, 50, 40, 40],
        [i32::MIN, i32::MIN, i32::MAX, i32::MAX],
        [10, 10, 20, 20],
    ] {
        let p = DetectParams {
            roi: Some(roi),
            ..Default::default()
        };
        let _ = detect_faces(&img, 160, 120, c, &p);
    }
}

#[test]
fn roi_search_keeps_the_face_and_stays_inside() {
    let Some(data) = data_dir() else { return };
    let cascade = Cascade::frontal_face();
    let (luma, w, h) = y4m_luma(&data.join("clips/single_face_640x360.y4m"), 0);
    let full = detect_faces(&luma, w, h, cascade, &DetectParams::default());
    let face = *full.first().expect("a face in single_face_640x360 frame 0");
    // A tracking window: the previous box grown by half its size on each side.
    let roi = [
        (face.x - 0.5 * face.w) as i32,
        (face.y - 0.5 * face.h) as i32,
        (face.x + 1.5 * face.w) as i32,
        (face.y + 1.5 * face.h) as i32,
    ];
    let p = DetectParams {
        roi: Some(roi),
        ..Default::default()
    };
    let dets = detect_faces(&luma, w, h, cascade, &p);
    let best = dets.first().expect("face found again inside the roi");
    assert!((best.x - face.x).abs() < 0.2 * face.w && (best.y - face.y).abs() < 0.2 * face.h);
    for d in &dets {
        assert!(d.x >= roi[0] as f32 && d.y >= roi[1] as f32);
        assert!(d.x + d.w <= roi[2] as f32 + 1.0 && d.y + d.h <= roi[3] as f32 + 1.0);
    }
}

/// Timing of a full 640×480 search and of a tracking-roi search (printed; the bound is loose so
/// that a loaded CI machine does not fail it).
#[test]
fn timing_640x480() {
    let Some(data) = data_dir() else { return };
    let cascade = Cascade::frontal_face();
    // The best of a few runs: other processes on a shared machine only ever add time.
    let best_of = |f: &dyn Fn() -> Vec<Detection>| {
        let mut best = f64::INFINITY;
        let mut out = Vec::new();
        for _ in 0..5 {
            let t = Instant::now();
            out = f();
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
        }
        (out, best)
    };
    // Real 640-wide frames (a webcam scene, and a busier one with two people), padded to 480
    // rows by repeating their last row.
    for clip in ["single_face_640x360", "men_whisper_640x320"] {
        let (mut luma, w, h) = y4m_luma(&data.join(format!("clips/{clip}.y4m")), 0);
        assert_eq!(w, 640);
        let last = luma[((h - 1) * w) as usize..].to_vec();
        for _ in h..480 {
            luma.extend_from_slice(&last);
        }
        let p = DetectParams::default();
        let (dets, full_ms) = best_of(&|| detect_faces(&luma, 640, 480, cascade, &p));
        let face = dets.first().copied().expect("face in the padded frame");
        // Tracking: the previous box grown by 30 % each side, sizes within 0.7–1.4×.
        let roi = [
            (face.x - 0.3 * face.w) as i32,
            (face.y - 0.3 * face.h) as i32,
            (face.x + 1.3 * face.w) as i32,
            (face.y + 1.3 * face.h) as i32,
        ];
        let pr = DetectParams {
            roi: Some(roi),
            min_size: (0.7 * face.w) as u32,
            max_size: Some((1.4 * face.w) as u32),
            ..Default::default()
        };
        let (found, roi_ms) = best_of(&|| detect_faces(&luma, 640, 480, cascade, &pr));
        let pr_any = DetectParams {
            roi: Some(roi),
            ..Default::default()
        };
        let (_, roi_any_ms) = best_of(&|| detect_faces(&luma, 640, 480, cascade, &pr_any));
        println!(
            "{clip} padded to 640x480: full search {full_ms:.1} ms ({}); roi {roi:?}: \
             {roi_ms:.2} ms with sizes 0.7-1.4x ({}), {roi_any_ms:.2} ms with any size",
            fmt(&face),
            found.first().map(fmt).unwrap_or_default()
        );
        assert!(found
            .first()
            .is_some_and(|d| iou(d, [face.x, face.y, face.w, face.h]) > 0.7));
        assert!(full_ms < 2000.0 && roi_ms < full_ms);
    }
}

#[test]
fn malformed_cascades_are_errors() {
    assert!(Cascade::from_xml("<opencv_storage><cascade>").is_err());
    assert!(Cascade::from_xml("not xml at all").is_err());
    assert!(Cascade::from_xml("<opencv_storage></opencv_storage>").is_err());
    let lbp = "<opencv_storage><cascade><stageType>BOOST</stageType>\
               <featureType>LBP</featureType><height>24</height><width>24</width>\
               </cascade></opencv_storage>";
    let e = Cascade::from_xml(lbp).unwrap_err();
    assert!(e.to_string().contains("LBP"), "{e}");
    // A well-formed one-stage cascade parses; a broken feature index does not.
    let tiny = |feat: u32| {
        format!(
            "<opencv_storage><cascade><stageType>BOOST</stageType><featureType>HAAR</featureType>\
             <height>24</height><width>24</width><stages><_><maxWeakCount>1</maxWeakCount>\
             <stageThreshold>0.5</stageThreshold><weakClassifiers><_>\
             <internalNodes>0 -1 {feat} 0.1</internalNodes><leafValues>-1. 1.</leafValues></_>\
             </weakClassifiers></_></stages><features><_><rects><_>0 0 24 24 -1.</_>\
             <_>0 0 12 24 2.</_></rects><tilted>0</tilted></_></features></cascade></opencv_storage>"
        )
    };
    assert!(Cascade::from_xml(&tiny(0)).is_ok());
    assert!(Cascade::from_xml(&tiny(1)).is_err());
    let tilted = tiny(0).replace("<tilted>0</tilted>", "<tilted>1</tilted>");
    assert!(Cascade::from_xml(&tilted).is_err());
}
