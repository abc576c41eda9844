//! The face-mesh network (`analysis::landmark_net`): our interpreter against TensorFlow Lite's
//! on a fixed input, and the network on a real frame.

use facecall::analysis::landmark_net::{crop, FaceMeshNet, MeshTracker, Roi, INPUT, VERTICES};
use facecall::capture::open_source;
use facecall::gpu::cpu::CpuKernels;

/// The input `tests/data/face_landmark_pattern.json` was made from (with ai-edge-litert 2.4.1 on
/// the original .tflite): a smooth pattern of x, y and the channel.
fn pattern() -> Vec<f32> {
    let mut v = Vec::with_capacity(INPUT * INPUT * 3);
    for y in 0..INPUT {
        for x in 0..INPUT {
            for c in 0..3 {
                let (xf, yf, cf) = (x as f64, y as f64, c as f64);
                let a = 0.05 * xf * (cf + 1.0) + 0.031 * yf * (3.0 - cf) + 0.7 * cf;
                v.push((0.5 + 0.5 * a.sin()) as f32);
            }
        }
    }
    v
}

#[test]
fn interpreter_matches_tensorflow_lite() {
    let net = FaceMeshNet::embedded().expect("the shipped network loads");
    let expected: serde_json::Value =
        serde_json::from_str(include_str!("data/face_landmark_pattern.json"))
            .expect("fixture parses");
    let want: Vec<f32> = expected["landmarks"]
        .as_array()
        .expect("landmarks")
        .iter()
        .map(|v| v.as_f64().expect("number") as f32)
        .collect();
    let (got, logit) = net.infer(&CpuKernels, &pattern()).expect("runs");
    assert_eq!(got.len(), 3 * VERTICES);
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    // Crop pixels (0..192); only the order of the float sums differs.
    assert!(worst < 0.01, "largest difference {worst} px");
    let want_logit = expected["presence_logit"].as_f64().expect("logit") as f32;
    assert!(
        (logit - want_logit).abs() < 0.01,
        "logit {logit} vs {want_logit}"
    );
}

#[test]
fn finds_the_face_of_the_sample_clip_and_tracks_it() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/sample_cap12.y4m");
    let mut src = open_source(path).expect("sample opens");
    let net = FaceMeshNet::embedded().expect("loads");
    let mut tracker = MeshTracker::default();
    // Viola-Jones's box of frame 0 of this clip, roughly; the tracker then follows the points.
    let head = facecall::gpu::Rect::new(170, 110, 260, 210);
    let mut eyes = Vec::new();
    for i in 0..8 {
        let f = src.next_frame().expect("reads").expect("a frame");
        let fit = tracker
            .step(
                &CpuKernels,
                net,
                &f.rgba,
                f.width,
                f.height,
                (i == 0).then_some((&head, 0.0)),
            )
            .expect("runs")
            .expect("a face");
        assert!(fit.presence > 0.9, "frame {i}: presence {}", fit.presence);
        eyes.push((fit.vertices[33], fit.vertices[263]));
    }
    // The reference (dlib) has the outer eye corners of frame 0 at (178, 155) and (243, 156).
    let (r, l) = eyes[0];
    assert!(
        (r[0] - 178.0).abs() < 4.0 && (r[1] - 155.0).abs() < 4.0,
        "{r:?}"
    );
    assert!(
        (l[0] - 243.0).abs() < 4.0 && (l[1] - 156.0).abs() < 4.0,
        "{l:?}"
    );
    // A still talker: the eye corners move a few pixels at most over 8 frames.
    for (a, b) in &eyes {
        assert!((a[0] - r[0]).abs() < 5.0 && (b[0] - l[0]).abs() < 5.0);
    }
}

#[test]
fn no_face_and_odd_crops_are_handled() {
    let net = FaceMeshNet::embedded().expect("loads");
    // A flat grey frame: no face.
    let (w, h) = (64u32, 48u32);
    let grey = vec![128u8; (w * h * 4) as usize];
    let roi = Roi {
        cx: 32.0,
        cy: 24.0,
        size: 60.0,
        angle: 0.3,
    };
    let fit = net.fit(&CpuKernels, &grey, w, h, &roi).expect("runs");
    assert!(
        fit.presence < 0.5,
        "presence {} on a grey frame",
        fit.presence
    );
    let mut t = MeshTracker::default();
    let r = facecall::gpu::Rect::new(10, 10, 40, 40);
    assert!(t
        .step(&CpuKernels, net, &grey, w, h, Some((&r, 0.0)))
        .expect("runs")
        .is_none());
    // A crop far outside the frame samples the border, it does not fail.
    let far = Roi {
        cx: -500.0,
        cy: 900.0,
        size: 10.0,
        angle: 2.0,
    };
    assert_eq!(crop(&grey, w, h, &far).len(), INPUT * INPUT * 3);
    // A damaged network file is refused with a reason.
    let bytes = include_bytes!("../assets/face_landmark/face_landmark.fcnet");
    let cut = &bytes[..bytes.len() / 2];
    assert!(FaceMeshNet::parse(cut).is_err());
}
