//! The desktop app driven through egui_kittest on lavapipe: panels render, buttons drive the
//! sessions, two app instances call each other by code and meet in a room on a relay, and the
//! failure modes (a source that dies, a peer that vanishes, a corrupt model) show a message
//! without stopping the window.
//! Snapshots of the still screens are in tests/snapshots (`UPDATE_SNAPSHOTS=1` rewrites them).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use egui_kittest::kittest::Queryable;
use egui_kittest::Harness;
use facecall::analysis::overlay::Seen;
use facecall::capture::FrameSource;
use facecall::gpu::cpu::CpuKernels;
use facecall::live::Source;
use facecall::model::FaceModel;
use facecall::pipeline::sender::Tracker;
use facecall::ui::{AppOptions, FacecallApp, Start};

/// The tests that run live pipelines take turns: two at once on a 2-core machine starve
/// each other's analysis.
static LIVE: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn live() -> std::sync::MutexGuard<'static, ()> {
    LIVE.lock().unwrap_or_else(|e| e.into_inner())
}

fn tmp(name: &str) -> PathBuf {
    // No process id in the name: the paths show in the snapshots.
    let d = std::env::temp_dir().join(format!("facecall-ui-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

fn options(dir: &std::path::Path) -> AppOptions {
    AppOptions {
        start: Start::Home,
        input: Some(facecall::capture::sample_clip().expect("the sample clip")),
        model_path: Some(dir.join("person.fcm")),
        fresh: true,
        train_frames: Some(8),
        gpu_compute: Some(false),
        ..Default::default()
    }
}

fn harness(opts: AppOptions) -> Harness<'static, FacecallApp> {
    Harness::builder()
        .with_size([1280.0, 800.0])
        .wgpu()
        .build_eframe(move |cc| FacecallApp::new(cc, opts))
}

/// Steps `h` (its sessions run on their own threads) until `done` or `limit` passes.
fn step_until(
    h: &mut Harness<'_, FacecallApp>,
    limit: Duration,
    done: impl Fn(&FacecallApp) -> bool,
) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        h.step();
        if done(h.state()) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

/// Frame 12 of the sample clip with its analysis, tracked from the first frame.
fn analysed_frame() -> Seen {
    let path = facecall::capture::sample_clip().expect("the sample clip");
    let mut src = facecall::capture::open_source(&path.to_string_lossy()).expect("open");
    let info = src.info().clone();
    let mut t = Tracker::new(&CpuKernels, &info, FaceModel::generic()).expect("tracker");
    t.keep = false;
    let mut last = None;
    for i in 0..12u64 {
        let f = src.next_frame().expect("frame").expect("12 frames");
        let mesh = t.track(&CpuKernels, &f.rgba).expect("track");
        last = Some(Seen {
            index: i,
            image: Arc::new(image::RgbaImage::from_raw(f.width, f.height, f.rgba).expect("size")),
            marks: t.marks().clone(),
            mesh,
        });
    }
    last.expect("a frame")
}

#[test]
fn still_screens_match_their_snapshots() {
    let dir = tmp("snap");
    let mut o = options(&dir);
    o.autostart = false;
    let mut h = harness(o);
    h.run_steps(2);
    // The panels a person needs are there.
    for label in [
        "Session", "Camera", "Overlays", "Calls", "Call", "Listen", "Bitrate",
    ] {
        assert!(
            !h.query_all_by_label(label).collect::<Vec<_>>().is_empty(),
            "no '{label}' on the home screen"
        );
    }
    let seen = analysed_frame();
    assert!(seen.marks.head.is_some(), "frame 12 has a head box");
    assert!(
        !seen.marks.curves.is_empty(),
        "frame 12 has fitted templates"
    );
    let ctx = h.ctx.clone();
    h.state_mut().show_seen(&ctx, seen.clone());
    h.state_mut().settings.overlays.mesh = true;
    h.run_steps(2);
    h.snapshot("home_self_view_overlays");

    // The overlays toggle off through the menu.
    h.get_by_label("Overlays").click();
    h.run_steps(2);
    h.get_by_label("Feature contours").click();
    h.run_steps(2);
    assert!(
        !h.state().settings.overlays.templates,
        "the toggle turned templates off"
    );
    h.snapshot("home_templates_off");
}

#[test]
fn corrupt_model_is_reported_and_the_generic_one_used() {
    let dir = tmp("corrupt");
    std::fs::write(dir.join("person.fcm"), b"FCMODEL\x01 this is not a model").expect("write");
    let mut o = options(&dir);
    o.autostart = false;
    let mut h = harness(o);
    h.run_steps(2);
    let alert = h
        .state()
        .alert
        .clone()
        .expect("an alert for the corrupt model");
    assert!(alert.contains("unusable"), "{alert}");
    assert!(!h.state().has_personal_model());
    assert!(h
        .query_by_label_contains("Your face model is unusable")
        .is_some());
    h.snapshot("corrupt_model_alert");
    h.get_by_label("Dismiss").click();
    h.run_steps(2);
    assert!(h.state().alert.is_none());
}

#[test]
fn preview_shows_both_views_and_plots() {
    let _turn = live();
    let dir = tmp("preview");
    let mut o = options(&dir);
    o.start = Start::Preview;
    let mut h = harness(o);
    assert_eq!(h.state().session_name(), "preview");
    let t0 = Instant::now();
    assert!(
        step_until(&mut h, Duration::from_secs(120), |a| {
            let (s, r) = a.frames_shown();
            s > 3 && r > 3
        }),
        "the preview showed {:?} frames (self, loopback); status {:?}",
        h.state().frames_shown(),
        h.state().status
    );
    let first = h.state().first_frame_s.expect("a first frame");
    assert!(first < t0.elapsed().as_secs_f64());
    // The loopback is scored.
    let s = h.state().summary();
    assert!(s["pipeline_fps"].as_f64().is_some_and(|f| f > 0.0), "{s}");
    assert!(h.query_by_label("face PSNR / SSIM").is_some());

    // A lossy network: frames go missing, the held pictures are counted and scored.
    h.state_mut().set_network(facecall::ui::settings::Network {
        loss: 0.3,
        delay_ms: 50.0,
        jitter_ms: 20.0,
    });
    assert!(
        step_until(&mut h, Duration::from_secs(60), |a| a
            .last_sample()
            .is_some_and(|s| s.concealed >= 3 && s.loss > 0.0)),
        "no losses through a 30 % lossy network: {:?}",
        h.state().last_sample()
    );
    assert!(h.query_by_label("lost / concealed").is_some());
}

#[test]
fn a_source_that_dies_falls_back_to_the_sample_with_a_message() {
    let _turn = live();
    let dir = tmp("dies");
    // A clip cut off in its third frame: the read fails as an unplugged camera's does.
    let sample = std::fs::read(facecall::capture::sample_clip().expect("sample")).expect("read");
    let header = sample.iter().position(|&b| b == b'\n').expect("header") + 1;
    let frame = 6 + 400 * 300 * 3 / 2;
    let cut = dir.join("cut.y4m");
    std::fs::write(&cut, &sample[..header + 2 * frame + frame / 2]).expect("write");
    let mut o = options(&dir);
    o.input = Some(cut);
    let mut h = harness(o);
    assert!(
        step_until(&mut h, Duration::from_secs(60), |a| a.warning.is_some()),
        "no fallback message; status {:?}",
        h.state().status
    );
    let w = h.state().warning.clone().unwrap_or_default();
    assert!(w.contains("showing the sample clip instead"), "{w}");
    assert!(h
        .query_by_label_contains("showing the sample clip instead")
        .is_some());
    let before = h.state().frames_shown().0;
    assert!(
        step_until(&mut h, Duration::from_secs(60), |a| a.frames_shown().0
            > before + 3),
        "the self view did not go on with the sample clip"
    );

    // A camera that is not there: the same, from the start.
    let mut o = options(&dir);
    o.input = None;
    let mut h = harness(o);
    h.state_mut().settings.source = Source::Camera(97);
    h.state_mut().start_preview(false);
    assert!(
        step_until(&mut h, Duration::from_secs(60), |a| a
            .warning
            .as_ref()
            .is_some_and(|w| w.starts_with("camera 97"))),
        "no message for a missing camera; warning {:?}",
        h.state().warning
    );
}

/// Listens in `a`, calls from `b` by the code `a` shows.
fn connect(a: &mut Harness<'_, FacecallApp>, b: &mut Harness<'_, FacecallApp>) {
    a.state_mut().settings.listen = "127.0.0.1:0".into();
    a.get_by_label("Listen").click();
    assert!(
        step_until(a, Duration::from_secs(20), |s| s.listening_code().is_some()),
        "no pairing code shown"
    );
    let code = a.state().listening_code().expect("code");
    assert!(a.query_by_label(&code).is_some(), "the code is on screen");
    b.state_mut().set_peer(&code);
    b.run_steps(2);
    b.get_by_label("Call").click();
    b.run_steps(1);
    assert_eq!(b.state().session_name(), "call");
}

#[test]
fn two_apps_call_each_other_by_code_and_hang_up() {
    let _turn = live();
    let (da, db) = (tmp("call-a"), tmp("call-b"));
    let mut a = harness(options(&da));
    let mut b = harness(options(&db));
    connect(&mut a, &mut b);
    let t0 = Instant::now();
    let mut both = false;
    while t0.elapsed() < Duration::from_secs(240) && !both {
        a.step();
        b.step();
        both = a.state().frames_shown().1 > 2 && b.state().frames_shown().1 > 2;
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        both,
        "remote frames shown: a {:?}, b {:?}; a says {:?}, b says {:?}",
        a.state().frames_shown(),
        b.state().frames_shown(),
        a.state().call_state(),
        b.state().call_state()
    );
    for h in [&a, &b] {
        let (s, _) = h.state().call_state().expect("in a call");
        assert!(
            s.starts_with("connected") || s.starts_with("network") || s.starts_with("no picture"),
            "{s}"
        );
    }
    // The voice's controls: mute from the button (and back with the M key); with no sound
    // card here the panel says the other side does not hear you.
    assert!(!a.state().muted());
    a.get_by_label("Mute (M)").click();
    a.run_steps(2);
    assert!(a.state().muted());
    assert!(a.query_by_label("Unmute (M)").is_some());
    a.key_press(egui::Key::M);
    a.run_steps(2);
    assert!(!a.state().muted());
    if let Ok(img) = a.render() {
        let _ = img.save(da.join("in_call.png"));
    }
    a.get_by_label("Hang up").click();
    let ended = |h: &FacecallApp| h.session_name() != "call";
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(30) && !(ended(a.state()) && ended(b.state())) {
        a.step();
        b.step();
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        ended(a.state()) && ended(b.state()),
        "the hang-up did not end both"
    );
    let last = b.state().last_call.clone().unwrap_or_default();
    assert!(last.contains("the other side hung up"), "{last}");
    assert!(a
        .state()
        .last_call
        .as_deref()
        .is_some_and(|l| l.starts_with("hung up")));
}

#[test]
fn a_peer_that_vanishes_ends_the_call_with_a_message() {
    let _turn = live();
    use facecall::net::link::LinkConfig;
    let da = tmp("vanish-a");
    let mut o = options(&da);
    o.link = LinkConfig {
        idle_timeout: Duration::from_secs(3),
        keep_alive: Duration::from_millis(500),
        ..Default::default()
    };
    let mut a = harness(o);
    a.state_mut().settings.listen = "127.0.0.1:0".into();
    a.get_by_label("Listen").click();
    assert!(step_until(&mut a, Duration::from_secs(20), |s| s
        .listening_code()
        .is_some()));
    let (code, addr) =
        facecall::net::link::parse_peer(&a.state().listening_code().expect("code")).expect("ok");
    // The other side: a headless caller whose network goes dark for good after 4 s.
    let mut side = facecall::net::headless::Side::new(
        facecall::capture::sample_clip()
            .expect("sample")
            .to_string_lossy()
            .into_owned(),
    );
    side.looped = true;
    side.train_frames = 8;
    side.link = LinkConfig {
        impair: facecall::net::impair::Impairment::parse("blackout=4s+1000s").expect("spec"),
        idle_timeout: Duration::from_secs(3),
        keep_alive: Duration::from_millis(500),
        ..Default::default()
    };
    let peer = std::thread::spawn(move || {
        let rt = tokio::runtime::Runtime::new().expect("runtime");
        rt.block_on(facecall::net::headless::dial(
            &side, &code, addr, None, None,
        ))
    });
    let ok = step_until(&mut a, Duration::from_secs(90), |s| {
        s.session_name() != "call"
    });
    assert!(
        ok,
        "the call did not end; state {:?}",
        a.state().call_state()
    );
    let last = a.state().last_call.clone().unwrap_or_default();
    assert!(last.contains("link dropped"), "{last}");
    // The window goes on: back to the self view.
    assert!(step_until(&mut a, Duration::from_secs(30), |s| s
        .session_name()
        == "self view"));
    let _ = peer.join();
}

/// Mean absolute difference of two same-size screenshots, and the share of channels more
/// than 24 apart.
fn differ(a: &image::RgbaImage, b: &image::RgbaImage) -> (f64, f64) {
    assert_eq!(a.dimensions(), b.dimensions());
    let (mut sum, mut far, mut n) = (0f64, 0usize, 0usize);
    for (p, q) in a.pixels().zip(b.pixels()) {
        for c in 0..3 {
            let d = (p.0[c] as i32 - q.0[c] as i32).unsigned_abs();
            sum += d as f64;
            far += (d > 24) as usize;
            n += 1;
        }
    }
    (sum / n as f64, far as f64 / n as f64)
}

#[test]
fn the_paint_callback_shows_what_the_decoder_renders() {
    use facecall::render::FaceScene;
    use glam::{Vec2, Vec3};
    let path = facecall::capture::sample_clip().expect("the sample clip");
    let mut src = facecall::capture::open_source(&path.to_string_lossy()).expect("open");
    let mut frames = (0..11).map(|_| {
        let f = src.next_frame().expect("frame").expect("11 frames");
        image::RgbaImage::from_raw(f.width, f.height, f.rgba).expect("size")
    });
    let background = Arc::new(frames.next().expect("frame 0"));
    let texture = Arc::new(frames.last().expect("frame 10"));
    // A quad over the middle, tilted in depth, textured with another frame upside down.
    let scene = Arc::new(FaceScene {
        positions: vec![
            Vec3::new(90.0, 60.0, 1.0),
            Vec3::new(310.0, 80.0, 2.0),
            Vec3::new(300.0, 240.0, 1.0),
            Vec3::new(100.0, 220.0, 0.0),
        ],
        uvs: Arc::new(vec![
            Vec2::new(0.0, 1.0),
            Vec2::new(1.0, 1.0),
            Vec2::new(1.0, 0.0),
            Vec2::new(0.0, 0.0),
        ]),
        triangles: Arc::new(vec![[0, 1, 2], [0, 2, 3]]),
        texture,
        background: background.clone(),
    });
    let cpu = facecall::render::rasterize(&scene.draw(), &scene.texture, &scene.background).image;

    let dir = tmp("paint");
    let mut o = options(&dir);
    o.autostart = false;
    let mut h = harness(o);
    assert!(
        h.state().paint_faces,
        "the paint callback is installed on lavapipe"
    );
    h.state_mut().show_remote_scene(scene.clone());
    h.run_steps(2);
    let painted = h.render().expect("render");
    let ctx = h.ctx.clone();
    h.state_mut().paint_faces = false;
    h.state_mut().show_remote(&ctx, &cpu);
    h.run_steps(2);
    let textured = h.render().expect("render");
    h.state_mut().show_remote(&ctx, &background);
    h.run_steps(2);
    let bare = h.render().expect("render");

    let (mean, far) = differ(&painted, &textured);
    assert!(
        mean < 1.5 && far < 0.005,
        "callback vs CPU picture: mean |d| {mean:.3}, {:.3} % far apart",
        100.0 * far
    );
    // And it drew the quad: without it the view differs plainly.
    let (mean_bare, _) = differ(&painted, &bare);
    println!(
        "callback vs CPU picture: mean |d| {mean:.3}, far {far:.5}; vs no quad {mean_bare:.3}"
    );
    assert!(
        mean_bare > 3.0 * mean.max(0.1),
        "the quad is not there: {mean_bare:.3}"
    );
}

#[test]
fn enrollment_from_the_menu_writes_the_model_and_uses_it() {
    let _turn = live();
    let dir = tmp("enroll");
    let mut o = options(&dir);
    o.autostart = false;
    let mut h = harness(o);
    assert!(!h.state().has_personal_model());
    h.get_by_label("Session").click();
    h.run_steps(2);
    h.get_by_label("Enroll again").click();
    h.run_steps(1);
    assert_eq!(h.state().session_name(), "enroll");
    assert!(
        step_until(&mut h, Duration::from_secs(120), |a| a.has_personal_model()),
        "no model after enrolling; status {:?}, alert {:?}",
        h.state().status,
        h.state().alert
    );
    let path = dir.join("person.fcm");
    let model = FaceModel::load(&path).expect("the enrolled model reads back");
    assert_eq!(model.source, "video");
    assert!(
        h.state().status.0.starts_with("enrolled"),
        "{:?}",
        h.state().status
    );
    // Back to the self view, with the person's model.
    assert!(step_until(&mut h, Duration::from_secs(10), |a| a
        .session_name()
        == "self view"));
}

#[test]
fn two_apps_meet_in_a_room_on_a_relay_and_one_leaves() {
    let _turn = live();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("runtime");
    let relay = rt
        .block_on(facecall::net::room::relay::Relay::start(
            "127.0.0.1:0".parse().expect("addr"),
            None,
        ))
        .expect("relay");
    let (da, db) = (tmp("room-a"), tmp("room-b"));
    let mut a = harness(options(&da));
    let mut b = harness(options(&db));
    for (h, name) in [(&mut a, "Ann"), (&mut b, "Ben")] {
        h.state_mut().settings.relay = relay.addr.to_string();
        h.state_mut().settings.name = name.into();
        h.run_steps(2);
    }
    a.get_by_label("Make a room").click();
    assert!(
        step_until(&mut a, Duration::from_secs(20), |s| s.room_code().is_some()),
        "no room made"
    );
    let code = a.state().room_code().expect("code");
    a.run_steps(2);
    assert!(
        a.query_by_label_contains(&code[..11]).is_some(),
        "the code is on screen"
    );
    b.state_mut().settings.room_code = code.clone();
    b.run_steps(2);
    b.get_by_label("Join").click();
    b.run_steps(1);
    assert_eq!(b.state().session_name(), "room");
    // Each sees the other by name, with frames coming.
    let sees = |h: &FacecallApp, name: &str| {
        h.room_members()
            .iter()
            .any(|m| m.name.as_deref() == Some(name) && m.received_frames > 2)
    };
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(240)
        && !(sees(a.state(), "Ben") && sees(b.state(), "Ann"))
    {
        a.step();
        b.step();
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        sees(a.state(), "Ben") && sees(b.state(), "Ann"),
        "members: a {:?}, b {:?}",
        a.state().room_members(),
        b.state().room_members()
    );
    a.run_steps(2);
    b.run_steps(2);
    // Named on the tile and in the members' list.
    assert!(a.query_all_by_label_contains("Ben").count() >= 2);
    assert!(b.query_all_by_label_contains("Ann").count() >= 2);
    if let Ok(img) = b.render() {
        let _ = img.save(db.join("in_room.png"));
    }
    // Ann leaves: her session ends at once, Ben's stays.
    a.get_by_label("Leave").click();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(30) && a.state().session_name() == "room" {
        a.step();
        b.step();
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_ne!(
        a.state().session_name(),
        "room",
        "leaving did not end Ann's room"
    );
    b.run_steps(5);
    assert_eq!(b.state().session_name(), "room");
    b.get_by_label("Leave").click();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(30) && b.state().session_name() == "room" {
        b.step();
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_ne!(b.state().session_name(), "room");
    relay.stop();
}
