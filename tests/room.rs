//! Rooms through a real relay (moq-relay's library, started here on 127.0.0.1): three people
//! who see and hear each other, what the relay itself sees of them (sealed objects only),
//! a forger in the room and a joiner with the wrong code.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use facecall::capture::{FrameSource, Y4mReader};
use facecall::net::headless::Side;
use facecall::net::room::call::{self, RoomReport};
use facecall::net::room::link::{eavesdrop, RoomLink};
use facecall::net::room::relay::Relay;
use facecall::net::room::seal::{Opener, Sealer, Track};
use facecall::net::room::state::RoomEvent;
use facecall::net::room::RoomCode;

fn asset(name: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("assets")
        .join(name)
        .to_string_lossy()
        .into_owned()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("facecall-room-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn side(frames: u64) -> Side {
    let mut s = Side::new(asset("sample_cap12.y4m"));
    s.frames = Some(frames);
    s.train_frames = 8;
    // Three coders and six decoders on a loaded 2-core machine.
    s.speed = 0.25;
    s.looped = true;
    s.audio_input = Some(asset("sample_cap12.wav").into());
    s
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

async fn person(
    relay: std::net::SocketAddr,
    code: &RoomCode,
    name: &str,
    dir: PathBuf,
    frames: u64,
    linger: bool,
) -> RoomReport {
    let link = RoomLink::join(relay, code, Instant::now(), &Default::default(), 0)
        .await
        .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    call::run_headless(
        link,
        &side(frames),
        name.into(),
        Some(dir),
        None,
        stop,
        linger,
    )
    .await
    .unwrap()
}

#[test]
fn three_people_through_a_relay_see_and_hear_each_other_and_the_relay_sees_only_sealed_bytes() {
    let rt = runtime();
    let dir = tmp("three");
    let code = RoomCode::generate().unwrap();
    let (reports, overheard) = rt.block_on(async {
        let relay = Relay::start("127.0.0.1:0".parse().unwrap(), None)
            .await
            .unwrap();
        // The relay's view: a subscriber that knows the room's name, not its code.
        let (_tap, mut tapped) = eavesdrop(relay.addr, &code.room(), Instant::now())
            .await
            .unwrap();
        // Xavier leaves halfway (his source ends and he does not stay): the two others
        // rekey. The others stay to the end of everyone's.
        let names = [
            ("Zebediah", 56, true),
            ("Yolanda", 56, true),
            ("Xavier", 32, false),
        ];
        let runs = names.map(|(n, frames, linger)| {
            let (code, dir) = (code.clone(), dir.join(n));
            tokio::spawn(async move { person(relay.addr, &code, n, dir, frames, linger).await })
        });
        let mut reports = Vec::new();
        for r in runs {
            reports.push(r.await.unwrap());
        }
        let mut overheard = Vec::new();
        while let Ok((ev, _)) = tapped.try_recv() {
            if let RoomEvent::PeerObject {
                peer,
                track,
                payload,
                ..
            } = ev
            {
                overheard.push((peer, track, payload));
            }
        }
        relay.stop();
        (reports, overheard)
    });
    for (r, name) in reports.iter().zip(["Zebediah", "Yolanda", "Xavier"]) {
        eprintln!("{}", r.json_line());
        assert_eq!(r.peers.len(), 2, "{}: saw {} others", r.id, r.peers.len());
        assert_eq!(r.unverified, 0);
        for p in &r.peers {
            let sender = reports.iter().find(|s| s.id == p.id).unwrap();
            if name == "Xavier" {
                // He left: he saw no more of the others.
                assert!(
                    p.received_frames < sender.sent_frames,
                    "Xavier saw all of {}'s frames",
                    p.id
                );
                continue;
            }
            // A live coder skips what it cannot keep up with, the more on a loaded machine:
            // the bar is what arrived of what was sent, and that enough was sent to weigh.
            let shown = p.received_frames as f64;
            assert!(
                shown >= 0.98 * sender.sent_frames as f64 && sender.sent_frames >= 8,
                "{} saw {} of {}'s {} frames",
                r.id,
                p.received_frames,
                p.id,
                sender.sent_frames
            );
            assert!(
                p.audio_received_frames as f64 >= 0.98 * sender.audio_sent_frames as f64 - 10.0,
                "{} heard {} of {}'s {} voice frames",
                r.id,
                p.audio_received_frames,
                p.id,
                sender.audio_sent_frames
            );
            assert_eq!(p.damaged, 0);
            let y4m = dir.join(name).join(format!("{}.y4m", p.id));
            let n = Y4mReader::open(&y4m).unwrap().info().frames.unwrap();
            assert_eq!(
                n as u64,
                p.received_frames + p.concealed_frames + p.skipped_frames,
                "{}",
                y4m.display()
            );
        }
    }
    // Every object the relay forwarded: sealed, and no 12 bytes of any plaintext (the names,
    // the setups, the frames, the voice) in the clear. The room code opens everything until
    // Xavier left; after, the two who stayed seal their media with keys only they have.
    assert!(
        overheard.len() > 100,
        "overheard {} objects",
        overheard.len()
    );
    let xavier = &reports[2].id;
    let mut openers: std::collections::HashMap<u32, Opener> = Default::default();
    let mut tracks = std::collections::HashSet::new();
    let (mut marker_seen, mut closed_after) = (false, 0);
    for (peer, track, raw) in &overheard {
        assert!(
            !raw.windows(8).any(|w| w == b"Zebediah"),
            "a name in the clear"
        );
        let wrong = RoomCode::generate().unwrap();
        assert!(Opener::new(&wrong.media_secret(), *peer)
            .open(*track, raw)
            .is_err());
        let o = openers
            .entry(*peer)
            .or_insert_with(|| Opener::new(&code.media_secret(), *peer));
        let plain = match o.open(*track, raw) {
            Ok(p) => p,
            Err(e) => {
                assert_ne!(*track, Track::Control, "{e}");
                assert_ne!(&format!("{peer:08x}"), xavier, "{e}");
                closed_after += 1;
                continue;
            }
        };
        tracks.insert(*track);
        marker_seen |= plain.windows(8).any(|w| w == b"Zebediah");
        if plain.len() >= 12 {
            let mut windows: std::collections::HashSet<&[u8]> = plain.windows(12).collect();
            windows.retain(|w| w.iter().any(|&b| b != w[0]));
            assert!(
                !raw.windows(12).any(|w| windows.contains(w)),
                "plaintext of {peer:08x}'s {} in the clear",
                track.name()
            );
        }
    }
    assert!(marker_seen, "the hello was never overheard");
    assert_eq!(tracks.len(), 4, "{tracks:?}");
    assert!(reports[0].key_epoch >= 1 && reports[1].key_epoch >= 1);
    assert!(
        closed_after >= 20,
        "{closed_after} objects closed to the room code after the rekey"
    );
}

#[test]
fn a_forger_in_the_room_shows_nothing_and_a_wrong_code_finds_nobody() {
    let rt = runtime();
    let dir = tmp("forged");
    let code = RoomCode::generate().unwrap();
    rt.block_on(async {
        let relay = Relay::start("127.0.0.1:0".parse().unwrap(), None)
            .await
            .unwrap();
        // The forger knows the room's name (as the relay does) and publishes a participant
        // of its own, sealed with a key of its own, and junk.
        facecall::net::room::relay::install_crypto();
        let mut cfg = moq_tokio::connect::Config::default();
        cfg.tls.insecure = Some(true);
        cfg.bind = Some("127.0.0.1:0".parse().unwrap());
        let client = cfg.init(Default::default()).unwrap();
        let origin = moq_tokio::origin::spawn();
        let forged_id = 0x0BAD_F00Du32;
        let bc = origin
            .create_broadcast(format!("{forged_id:08x}").as_str())
            .unwrap();
        let mut tracks: Vec<_> = Track::ALL
            .iter()
            .map(|t| bc.create_track(t.name(), None).unwrap())
            .collect();
        bc.announce(Default::default()).unwrap();
        let url: url::Url = format!("https://{}/facecall/{}", relay.addr, code.room())
            .parse()
            .unwrap();
        let _conn = client
            .with_publisher(&origin)
            .with_reconnect(false)
            .connect(url)
            .established()
            .await
            .unwrap();
        let forger = tokio::spawn(async move {
            let mut sealer = Sealer::new(&[9u8; 32], forged_id, 0).unwrap();
            for i in 0..400u32 {
                let t = Track::ALL[i as usize % 4];
                let body = if i % 3 == 0 {
                    vec![i as u8; (i % 97) as usize]
                } else {
                    sealer.seal(t, &i.to_le_bytes().repeat(10)).unwrap()
                };
                let mut g = tracks[t as usize].append_group().unwrap();
                g.write_frame(moq_tokio::moq_net::Timestamp::now(), body)
                    .unwrap();
                g.finish().unwrap();
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            tracks.clear();
        });
        let stop = Arc::new(AtomicBool::new(false));
        let alice = {
            let (code, dir) = (code.clone(), dir.join("alice"));
            let stop = stop.clone();
            tokio::spawn(async move {
                let link =
                    RoomLink::join(relay.addr, &code, Instant::now(), &Default::default(), 0)
                        .await
                        .unwrap();
                call::run_headless(
                    link,
                    &side(24),
                    "Alice".into(),
                    Some(dir),
                    None,
                    stop,
                    false,
                )
                .await
                .unwrap()
            })
        };
        // Bob has a code, but not this room's: his room is empty.
        let bob = {
            let dir = dir.join("bob");
            tokio::spawn(async move {
                let wrong = RoomCode::generate().unwrap();
                let link =
                    RoomLink::join(relay.addr, &wrong, Instant::now(), &Default::default(), 0)
                        .await
                        .unwrap();
                let stop = Arc::new(AtomicBool::new(false));
                call::run_headless(
                    link,
                    &side(400),
                    "Bob".into(),
                    Some(dir),
                    Some(Duration::from_secs(4)),
                    stop,
                    true,
                )
                .await
                .unwrap()
            })
        };
        let alice = alice.await.unwrap();
        let bob = bob.await.unwrap();
        forger.abort();
        eprintln!("{}\n{}", alice.json_line(), bob.json_line());
        // The forger is no one to Alice: nothing of it opened, nothing recorded.
        assert!(alice.peers.is_empty(), "{:?}", alice.peers);
        assert_eq!(alice.unverified, 1);
        assert!(!dir
            .join("alice")
            .join(format!("{forged_id:08x}.y4m"))
            .exists());
        assert_eq!(bob.ended, "nobody");
        assert!(bob.peers.is_empty());
        relay.stop();
    });
}
