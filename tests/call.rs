//! Calls over QUIC on 127.0.0.1, in this process: two headless sides that see each other,
//! the same through a bad network, and the listener's door (wrong codes, a second caller, a
//! flood of junk datagrams).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use facecall::capture::{FrameSource, Replay, Y4mReader};
use facecall::codec::quality::frame_scores;
use facecall::codec::score::luma;
use facecall::net::call::CallReport;
use facecall::net::headless::{pair_on_loopback, Side};
use facecall::net::impair::Impairment;
use facecall::net::link::{self, LinkConfig, Listener};
use facecall::net::pairing::PairingCode;

fn sample() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("assets/sample_cap12.y4m")
        .to_string_lossy()
        .into_owned()
}

fn side(input: &str, record: &Path) -> Side {
    let mut s = Side::new(input);
    s.record = Some(record.to_path_buf());
    s.frames = Some(36);
    s.train_frames = 8;
    // Slow enough that a loaded 2-core machine codes most frames; skipped ones are held.
    s.speed = 0.25;
    s.looped = true;
    s
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("facecall-call-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Mean whole-frame SSIM-Y of a recording against the input it shows (from the first sent
/// frame on, the input looped), and the number of frames recorded.
fn ssim_against(recording: &Path, input: &str, first: u64) -> (f64, usize) {
    let mut rec = Y4mReader::open(recording).unwrap();
    let mut orig = Replay::open(input, true, 1.0).unwrap();
    for _ in 0..first {
        orig.next_frame().unwrap().unwrap();
    }
    let (mut sum, mut n) = (0.0, 0);
    while let Some(r) = rec.next_frame().unwrap() {
        let o = orig.next_frame().unwrap().unwrap();
        let s = frame_scores(&luma(&o.rgba), &luma(&r.rgba), o.width, o.height, None).unwrap();
        sum += s.ssim;
        n += 1;
    }
    (sum / n.max(1) as f64, n)
}

fn check_side(name: &str, me: &CallReport, peer: &CallReport, recording: &Path, peer_input: &str) {
    eprintln!("{name}: {}", me.json_line());
    assert!(
        peer.sent_frames >= 3,
        "{name}: the peer sent {}",
        peer.sent_frames
    );
    let shown = me.received_frames + me.concealed_frames;
    assert_eq!(shown, peer.sent_frames, "{name}: one output per frame sent");
    assert!(me.first_index >= peer.training_frames);
    let (ssim, n) = ssim_against(recording, peer_input, me.first_index);
    assert_eq!(
        n as u64,
        shown + me.peer_skipped,
        "{name}: the recording holds every frame shown"
    );
    assert!(
        ssim > 0.6,
        "{name}: recording SSIM {ssim:.3} against the peer's input"
    );
    let line: serde_json::Value = serde_json::from_str(&me.json_line()).unwrap();
    for k in [
        "sent_frames",
        "received_frames",
        "concealed_frames",
        "kbps_media",
        "kbps_wire",
        "rtt_ms",
        "loss",
    ] {
        assert!(line.get(k).is_some(), "{name}: stats line lacks {k}");
    }
}

#[test]
fn two_sides_see_each_other() {
    let d = tmp("clean");
    let a = side(&sample(), &d.join("a.y4m"));
    // The other person: the same clip a second in, so each recording is told apart.
    let b = side(&sample(), &d.join("b.y4m"));
    let (ra, rb) = pair_on_loopback(&a, &b).unwrap();
    check_side("listener", &ra, &rb, &d.join("a.y4m"), &sample());
    check_side("caller", &rb, &ra, &d.join("b.y4m"), &sample());
    for r in [&ra, &rb] {
        let shown = r.received_frames + r.concealed_frames;
        assert!(
            r.received_frames as f64 >= 0.98 * shown as f64,
            "{} of {shown} frames concealed on a clean loopback",
            r.concealed_frames
        );
        assert!(r.kbps_media > 0.0 && r.kbps_wire > r.kbps_media * 0.5);
        assert!(r.setup_bytes_sent > 1000 && r.setup_bytes_received > 1000);
    }
    // Glass to glass is measured for every frame shown.
    let stages = facecall::net::headless::latency_stages(&ra, &rb);
    let g2g = stages.iter().find(|s| s.0 == "glass to glass").unwrap();
    assert!(g2g.1.is_finite() && g2g.1 > 0.0, "{stages:?}");
}

#[test]
fn a_bad_network_conceals_losses_and_every_frame_is_output() {
    let d = tmp("impaired");
    let mut a = side(&sample(), &d.join("a.y4m"));
    let mut b = side(&sample(), &d.join("b.y4m"));
    // The setup takes a few round trips through the loss: a longer call.
    a.frames = Some(60);
    b.frames = Some(60);
    let bad = Impairment::parse("loss=0.2,reorder=0.05,jitter=100ms").unwrap();
    a.link.impair = bad.clone();
    a.link.seed = 11;
    b.link.impair = bad;
    b.link.seed = 12;
    let (ra, rb) = pair_on_loopback(&a, &b).unwrap();
    check_side("listener", &ra, &rb, &d.join("a.y4m"), &sample());
    check_side("caller", &rb, &ra, &d.join("b.y4m"), &sample());
    let concealed = ra.concealed_frames + rb.concealed_frames;
    let shown = concealed + ra.received_frames + rb.received_frames;
    let share = concealed as f64 / shown as f64;
    // 20 % of datagrams lost each way; frames are single datagrams at these rates.
    assert!((0.05..0.4).contains(&share), "concealed share {share:.3}");
}

/// The sample's first 16 frames coded at 8 kbit/s with the generic model (once), and the
/// frame size.
fn coded_sample() -> &'static (PathBuf, (u32, u32)) {
    use facecall::codec::{encoder, fcv};
    use facecall::gpu::cpu::CpuKernels;
    static S: std::sync::OnceLock<(PathBuf, (u32, u32))> = std::sync::OnceLock::new();
    S.get_or_init(|| {
        let mut src = facecall::capture::open_source(&sample()).unwrap();
        let an = facecall::pipeline::clip::analyse(
            &CpuKernels,
            src.as_mut(),
            facecall::model::FaceModel::generic(),
            Some(16),
            0,
            false,
        )
        .unwrap();
        let mut src = facecall::capture::open_source(&sample()).unwrap();
        let enc = facecall::pipeline::clip::encode(
            &CpuKernels,
            &an,
            src.as_mut(),
            &encoder::EncoderConfig::new(8.0),
            false,
        )
        .unwrap();
        let path = tmp("coded-sample").join("sample.fcv");
        let mut file = Vec::new();
        fcv::write(&mut file, &enc.setup, &enc.frames).unwrap();
        std::fs::write(&path, &file).unwrap();
        (path, (an.info.width, an.info.height))
    })
}

/// Pairing survives what the media survives: both sides on a path that loses a fifth of the
/// datagrams each way, reorders a tenth and jitters them by up to 200 ms. Each seed pairs and
/// both sides show frames (seeds 1-10 are in issue 19's note).
#[test]
fn calls_pair_and_exchange_frames_through_a_bad_network() {
    let coded = coded_sample().0.to_string_lossy().into_owned();
    let bad = Impairment::parse("loss=0.2,reorder=0.1,jitter=200").unwrap();
    for seed in [1, 2, 3] {
        let mut a = Side::new(coded.clone());
        a.link.impair = bad.clone();
        a.link.seed = seed;
        // Ten seconds: each 15 kB setup takes seconds through this loss (QUIC's congestion
        // window stays small), and a side hangs up when its own frames are done.
        a.looped = true;
        a.frames = Some(250);
        let b = a.clone();
        let (ra, rb) = pair_on_loopback(&a, &b).unwrap();
        for (name, r) in [("listener", &ra), ("caller", &rb)] {
            eprintln!("seed {seed} {name}: {}", r.json_line());
            assert!(!r.ended.failed(), "seed {seed} {name}: {}", r.ended);
            assert!(
                r.received_frames > 0,
                "seed {seed} {name}: no frame arrived"
            );
        }
    }
}

/// A stream from `encode` sent through the call arrives as the local decode has it, picture for
/// picture: the network adds nothing and takes nothing on a clean link.
#[test]
fn a_coded_stream_arrives_as_decoded_locally() {
    use facecall::codec::{fcv, stream::decode_stream};
    use facecall::gpu::cpu::CpuKernels;
    let d = tmp("coded");
    let (path, (w, h)) = coded_sample();
    let (w, h) = (*w, *h);
    // The local decode, through a .y4m as the recordings are.
    let stream = fcv::read_file(path).unwrap();
    let mut out = facecall::capture::Y4mWriter::create(d.join("local.y4m"), w, h, 25, 1).unwrap();
    decode_stream(&CpuKernels, None, &stream, &mut |img| {
        out.write_frame(&facecall::capture::Frame {
            width: w,
            height: h,
            pts: 0,
            rgba: img.into_raw(),
        })?;
        Ok(())
    })
    .unwrap();
    out.finish().unwrap();

    let coded = path.to_string_lossy().into_owned();
    let mut a = Side::new(coded.clone());
    a.record = Some(d.join("a.y4m"));
    let mut b = Side::new(coded);
    b.record = Some(d.join("b.y4m"));
    let (ra, rb) = pair_on_loopback(&a, &b).unwrap();
    for (r, rec) in [(&ra, "a.y4m"), (&rb, "b.y4m")] {
        assert_eq!(r.sent_frames, 16, "{}", r.json_line());
        assert_eq!(
            (r.received_frames, r.concealed_frames),
            (16, 0),
            "{}",
            r.json_line()
        );
        let mut y = Y4mReader::open(d.join(rec)).unwrap();
        let mut l = Y4mReader::open(d.join("local.y4m")).unwrap();
        let mut i = 0;
        while let Some(f) = l.next_frame().unwrap() {
            let g = y.next_frame().unwrap().unwrap();
            assert!(
                f.rgba == g.rgba,
                "{rec}: frame {i} differs from the local decode"
            );
            i += 1;
        }
        assert_eq!(i, 16);
        assert!(y.next_frame().unwrap().is_none());
    }
}

/// Speech both ways beside a coded stream on a clean loopback: nearly every voice frame
/// plays first-hand, the recording holds the peer's words where its input has them (Opus's
/// 6.5-ms delay aside), and the pictures are shown in step with the sound.
#[test]
fn a_call_carries_speech_both_ways_in_sync_with_the_face() {
    let d = tmp("voice");
    let (path, _) = coded_sample();
    let speech = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/sample_cap12.wav");
    let coded = path.to_string_lossy().into_owned();
    let make = |name: &str| {
        let mut s = Side::new(coded.clone());
        s.looped = true;
        s.frames = Some(150);
        s.audio_input = Some(speech.clone());
        s.record_audio = Some(d.join(format!("{name}.wav")));
        s
    };
    let (ra, rb) = pair_on_loopback(&make("a"), &make("b")).unwrap();
    let sent = facecall::audio::wav::read_speech(&speech).unwrap();
    for (name, me, peer) in [("a", &ra, &rb), ("b", &rb, &ra)] {
        let line: serde_json::Value = serde_json::from_str(&me.json_line()).unwrap();
        for k in [
            "kbps_audio",
            "audio_sent_frames",
            "audio_received_frames",
            "audio_concealed_ms",
            "av_offset_ms",
        ] {
            assert!(line.get(k).is_some(), "{name}: stats line lacks {k}");
        }
        assert!(peer.audio_sent_frames > 200, "{}", peer.json_line());
        assert!(
            me.audio_received_frames as f64 >= 0.98 * peer.audio_sent_frames as f64 - 5.0,
            "{name}: {} of {} voice frames",
            me.audio_received_frames,
            peer.audio_sent_frames
        );
        assert!(
            me.kbps_audio > 4.0 && me.kbps_audio < 16.0,
            "{}",
            me.json_line()
        );
        let av = me.av_offset_ms;
        assert!(av.frames > 50, "{av:?}");
        assert!(
            av.median.abs() <= 40.0 && av.p95_abs <= 80.0,
            "{name}: lip sync {av:?}"
        );
        let got = facecall::audio::wav::read_speech(&d.join(format!("{name}.wav"))).unwrap();
        // One sample per sample the peer captured (its last frames may not have played).
        let n = peer.audio_sent_frames as usize * facecall::audio::FRAME_SAMPLES;
        assert!(
            got.len() <= n && got.len() + 20 * 960 >= n,
            "{} of {n}",
            got.len()
        );
        // The words line up with the input (looped), behind by the codec's delay only.
        let lag = 312;
        let (mut xy, mut xx, mut yy) = (0.0f64, 0.0f64, 0.0f64);
        for i in 0..(3 * 48_000).min(got.len() - lag) {
            let (x, y) = (sent[i % sent.len()] as f64, got[i + lag] as f64);
            xy += x * y;
            xx += x * x;
            yy += y * y;
        }
        let r = xy / (xx * yy).sqrt().max(1e-12);
        assert!(
            r > 0.7,
            "{name}: the recording correlates {r:.3} with the peer's speech"
        );
    }
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

#[test]
fn wrong_codes_and_a_second_caller_are_refused_before_any_media() {
    rt().block_on(async {
        let cfg = LinkConfig::default();
        let l = Listener::bind("127.0.0.1:0".parse().unwrap(), &cfg).unwrap();
        let (addr, code) = (l.addr, l.code);
        let accepted = tokio::spawn(l.accept());

        // The right certificate, the wrong secret: the listener says no.
        let mut wrong = code;
        wrong.secret[0] ^= 0x5a;
        let e = link::connect(&wrong, addr, &cfg).await.err().unwrap();
        assert!(e.to_string().contains("wrong pairing code"), "{e}");

        // Another listener's fingerprint: the caller itself refuses the certificate.
        let mut forged = code;
        forged.fingerprint[3] ^= 1;
        let e = link::connect(&forged, addr, &cfg).await.err().unwrap();
        assert!(e.to_string().contains("certificate"), "{e}");

        // The right code gets in.
        let me = link::connect(&code, addr, &cfg).await.unwrap();
        let them = accepted.await.unwrap().unwrap();
        assert!(them.is_listener && !me.is_listener);

        // The slot is taken: the right code again is turned away.
        let e = link::connect(&code, addr, &cfg).await.err().unwrap();
        assert!(e.to_string().contains("someone else"), "{e}");
        // The paired connection is untouched.
        assert!(me.conn.close_reason().is_none());
    });
}

fn rss_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0)
}

/// The memory bar needs a process of its own: the other tests' calls share this one's.
#[test]
fn a_flood_of_junk_datagrams_neither_ends_the_call_nor_grows_memory() {
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "flood_alone", "--ignored", "--nocapture"])
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    eprintln!("{text}");
    assert!(
        out.status.success() && text.contains("flood:"),
        "the flood run failed"
    );
}

#[test]
#[ignore = "run by a_flood_of_junk_datagrams_neither_ends_the_call_nor_grows_memory in its own process"]
fn flood_alone() {
    rt().block_on(async {
        let cfg = LinkConfig::default();
        let l = Listener::bind("127.0.0.1:0".parse().unwrap(), &cfg).unwrap();
        let (addr, code): (SocketAddr, PairingCode) = (l.addr, l.code);
        let accepted = tokio::spawn(l.accept());
        let me = link::connect(&code, addr, &cfg).await.unwrap();
        let them = accepted.await.unwrap().unwrap();
        // A steady trickle of media-sized datagrams on the paired connection, while junk
        // pours in from another socket.
        let before = rss_kb();
        let junk = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let start = Instant::now();
        let mut s = 0x1234_5678u64;
        let mut sent = 0u64;
        let mut got = 0u64;
        let mut junk_sent = 0u64;
        while start.elapsed() < Duration::from_secs(10) {
            for _ in 0..200 {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let len = 1 + (s >> 54) as usize;
                let bytes: Vec<u8> = (0..len).map(|i| (s >> (i % 56)) as u8).collect();
                if junk.send_to(&bytes, addr).is_ok() {
                    junk_sent += 1;
                }
            }
            me.conn
                .send_datagram(bytes::Bytes::from_static(b"media"))
                .unwrap();
            sent += 1;
            if let Ok(Ok(_)) =
                tokio::time::timeout(Duration::from_millis(40), them.conn.read_datagram()).await
            {
                got += 1;
            }
        }
        while let Ok(Ok(_)) =
            tokio::time::timeout(Duration::from_millis(200), them.conn.read_datagram()).await
        {
            got += 1;
        }
        let grown = rss_kb().saturating_sub(before);
        eprintln!(
            "flood: {junk_sent} junk datagrams in {:.1} s; {got} of {sent} media datagrams through, memory +{grown} kB",
            start.elapsed().as_secs_f64()
        );
        assert!(them.conn.close_reason().is_none(), "the call survived");
        assert!(
            got * 10 >= sent * 8,
            "{got} of {sent} media datagrams through the flood"
        );
        assert!(grown < 10_000, "memory grew by {grown} kB");
    });
}
