//! A room from the app: the same `net::room::call::run` as `facecall call --relay`, on a
//! tokio runtime of its own thread, with the camera and the microphone, each other
//! participant's decoded frames in a tile of the grid, their voices mixed into the
//! loudspeaker, and the room's members and figures for the call panel.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::Result;
use crossbeam_channel as cb;
use image::RgbaImage;

use super::call::CallConfig;
use super::{Event, Events, Latest};
use crate::analysis::overlay::Seen;
use crate::codec::encoder::EncoderConfig;
use crate::net::call::{Screen, Shown};
use crate::net::room::call::{self, Outputs, RoomIo, RoomOptions, Roster};
use crate::net::room::link::RoomLink;
use crate::net::room::RoomCode;
use crate::net::watch::Watch;

/// Each other participant's newest picture, by participant id.
pub type Tiles = Arc<Mutex<BTreeMap<u32, Latest<Arc<RgbaImage>>>>>;

/// A running room; dropping it leaves.
pub struct AppRoom {
    /// The code to give the others.
    pub code: String,
    pub relay: SocketAddr,
    pub tiles: Tiles,
    pub roster: Arc<Mutex<Roster>>,
    seen: cb::Receiver<Seen>,
    pub events: cb::Receiver<Event>,
    watch: Arc<Watch>,
    stop: Arc<AtomicBool>,
    started: Instant,
    thread: Option<std::thread::JoinHandle<()>>,
}

struct Tile(Latest<Arc<RgbaImage>>);

impl Screen for Tile {
    fn show(&mut self, img: &RgbaImage, _: Shown) -> Result<()> {
        self.0.put(Arc::new(img.clone()));
        Ok(())
    }
}

impl AppRoom {
    /// Makes a room on `relay` (`join` None) or joins the room of that code.
    pub fn start(
        relay: SocketAddr,
        join: Option<RoomCode>,
        name: String,
        cfg: CallConfig,
    ) -> Result<Self> {
        let joining = join.is_some();
        let code = match join {
            Some(c) => c,
            None => RoomCode::generate()?,
        };
        let (events, rx) = Events::channel();
        let (self_tx, seen) = cb::bounded::<Seen>(1);
        let watch = Arc::new(Watch::new(cfg.side.kbps, Some(self_tx)));
        let stop = Arc::new(AtomicBool::new(false));
        let tiles: Tiles = Default::default();
        let roster: Arc<Mutex<Roster>> = Default::default();
        let thread = {
            let (watch, stop, tiles, roster, code) = (
                watch.clone(),
                stop.clone(),
                tiles.clone(),
                roster.clone(),
                code.clone(),
            );
            super::spawn("room", events, move |ev| {
                let rt = tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(2)
                    .enable_all()
                    .build()?;
                rt.block_on(run(
                    relay, code, joining, name, cfg, tiles, roster, watch, stop, ev,
                ))
            })?
        };
        Ok(Self {
            code: code.to_string(),
            relay,
            tiles,
            roster,
            seen,
            events: rx,
            watch,
            stop,
            started: Instant::now(),
            thread: Some(thread),
        })
    }

    pub fn set_kbps(&self, kbps: f32) {
        self.watch.set_kbps(kbps);
    }

    pub fn take_seen(&self) -> Option<Seen> {
        self.seen.try_iter().last()
    }

    pub fn elapsed(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    pub fn leave(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

impl Drop for AppRoom {
    fn drop(&mut self) {
        self.leave();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[allow(clippy::too_many_arguments)]
async fn run(
    relay: SocketAddr,
    code: RoomCode,
    joining: bool,
    name: String,
    cfg: CallConfig,
    tiles: Tiles,
    roster: Arc<Mutex<Roster>>,
    watch: Arc<Watch>,
    stop: Arc<AtomicBool>,
    ev: &Events,
) -> Result<()> {
    ev.send(Event::Note(format!("connecting to the relay {relay}")));
    let link = RoomLink::join(relay, &code, Instant::now(), &Default::default(), 0).await?;
    ev.send(Event::Note(if joining {
        "in the room: learning your face".into()
    } else {
        "room made: give the others its code".into()
    }));
    let (media, voice_source, speaker) = super::call::live_ends(&cfg, ev)?;
    let outputs = move |id: u32| -> Result<Outputs> {
        let slot = Latest::default();
        if let Ok(mut t) = tiles.lock() {
            t.insert(id, slot.clone());
        }
        Ok((Box::new(Tile(slot)), None))
    };
    let io = RoomIo {
        media,
        voice_source: Some(voice_source),
        kernels: {
            let c = cfg.side.compute.clone();
            Box::new(move || c.kernels())
        },
        // Tiles show pictures: the others' frames are drawn on the CPU, small.
        renderer: None,
        outputs: Box::new(outputs),
        speaker: Some(Box::new(speaker)),
        roster: Some(roster),
    };
    let opts = RoomOptions {
        name,
        coder: EncoderConfig::new(cfg.side.kbps),
        voice_kbps: crate::audio::voice::DEFAULT_KBPS,
        train_frames: cfg.side.train_frames,
        max_frames: None,
        join_wait: joining.then_some(call::JOIN_WAIT),
        stop,
        watch: Some(watch),
        linger: false,
    };
    let r = call::run(link, io, opts).await?;
    let who = r.peers.len();
    ev.send(Event::Ended(if r.ended == "nobody" {
        "no one is in that room (is the code right?)".into()
    } else {
        format!(
            "left the room after {:.0} s: {} frames sent, {who} other{} seen, {:.1} kbit/s on the wire",
            r.seconds,
            r.sent_frames,
            if who == 1 { "" } else { "s" },
            r.kbps_wire
        )
    }));
    Ok(())
}
