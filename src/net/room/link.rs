//! The participant's MoQ shell: one connection to the relay, scoped to the room's path; our
//! broadcast (`<participant id>`, four tracks) published on it, everyone else's announced
//! broadcasts subscribed, their objects opened here and handed on as the state's events.
//! Each group is read on its own task: a frame whose packets are being resent holds up no
//! newer frame behind it.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use moq_tokio::moq_net;
use tokio::sync::mpsc;

use super::code::RoomCode;
use super::seal::{Opener, Sealer, Track};
use super::state::RoomEvent;
use crate::net::impair::Impairment;

/// An opened event with its arrival time (µs on the call's clock).
pub type Arrival = (RoomEvent, u64);

/// Each other participant's opener, shared by its four tracks' readers and by the call,
/// which gives it the participant's new keys.
type Openers = Arc<Mutex<HashMap<u32, Arc<Mutex<Opener>>>>>;

pub struct RoomLink {
    pub me: u32,
    /// The clock the events' arrival times count from (joining the room).
    pub epoch: Instant,
    pub relay: SocketAddr,
    connection: moq_tokio::Connection,
    _client: moq_tokio::Client,
    _origin: moq_net::origin::Producer,
    _broadcast: moq_net::broadcast::Producer,
    tracks: Vec<moq_net::track::Producer>,
    /// The control track stays on the room code's keys (a joiner must read it first); the
    /// media tracks move to each new epoch's.
    control: Sealer,
    media: Sealer,
    openers: Openers,
    pub events: mpsc::Receiver<Arrival>,
    watcher: tokio::task::JoinHandle<()>,
    /// Sealed bytes and objects published per track.
    pub sent_bytes: [u64; 4],
    pub sent_objects: [u64; 4],
}

fn moq<E: std::fmt::Display>(what: &'static str) -> impl FnOnce(E) -> anyhow::Error {
    move |e| anyhow!("{what}: {e}")
}

/// How the relay serves each track to a subscriber that cannot take everything: the newest
/// group of a track first, and, across tracks, the higher priority first — who is who and
/// the voices before a face can be drawn, the setup before the frames that need it. A frame
/// or voice datagram that has fallen two seconds (one) behind its track's newest is dropped at
/// the relay: it would come too late to play. (Tighter, and a slow path's queue alone ages
/// most of what is on its way out before it lands.)
fn track_info(t: Track) -> moq_net::track::Info {
    let (priority, max_age) = match t {
        Track::Control => (255, moq_net::track::DEFAULT_MAX_AGE),
        Track::Audio => (200, Duration::from_secs(1)),
        Track::Setup => (160, moq_net::track::DEFAULT_MAX_AGE),
        Track::Video => (127, Duration::from_secs(2)),
    };
    let mut info = moq_net::track::Info::default();
    info.priority = priority;
    info.max_age = max_age;
    info
}

/// The room's path on the relay.
pub fn room_path(code: &RoomCode) -> String {
    format!("facecall/{}", code.room())
}

pub fn participant_name(id: u32) -> String {
    format!("{id:08x}")
}

fn participant_id(name: &str) -> Option<u32> {
    (name.len() == 8)
        .then(|| u32::from_str_radix(name, 16).ok())
        .flatten()
}

impl RoomLink {
    /// Connects to the relay (over an impaired path when `path` says so), publishes our
    /// broadcast and starts watching the room's.
    pub async fn join(
        relay: SocketAddr,
        code: &RoomCode,
        epoch: Instant,
        path: &Impairment,
        seed: u64,
    ) -> Result<Self> {
        super::relay::install_crypto();
        let mut me = [0u8; 4];
        ring::rand::SecureRandom::fill(&ring::rand::SystemRandom::new(), &mut me)
            .map_err(|_| anyhow!("no randomness for the participant id"))?;
        let me = u32::from_le_bytes(me).max(1);
        let secret = code.media_secret();

        let mut cfg = moq_tokio::connect::Config::default();
        // The relay's certificate is its own making; what matters is sealed end to end.
        cfg.tls.insecure = Some(true);
        cfg.bind = Some(if relay.is_ipv4() {
            "0.0.0.0:0".parse()?
        } else {
            "[::]:0".parse()?
        });
        let client = cfg.init(Default::default()).map_err(moq("relay client"))?;
        let via = if path.is_clean() {
            relay
        } else {
            super::path::start(relay, path, seed)
                .await
                .context("the impaired path to the relay")?
        };
        let url: url::Url = format!("https://{via}/{}", room_path(code)).parse()?;

        let origin = moq_tokio::origin::spawn();
        let broadcast = origin
            .create_broadcast(participant_name(me).as_str())
            .map_err(moq("publishing"))?;
        let tracks = Track::ALL
            .iter()
            .map(|&t| broadcast.create_track(t.name(), track_info(t)))
            .collect::<Result<Vec<_>, _>>()
            .map_err(moq("publishing"))?;
        broadcast
            .announce(Default::default())
            .map_err(moq("announcing"))?;

        let sub_origin = moq_tokio::origin::spawn();
        let consumer = sub_origin.consume();
        let announced = consumer.announced();
        let connection = tokio::time::timeout(
            Duration::from_secs(10),
            client
                .clone()
                .with_publisher(&origin)
                .with_subscriber(sub_origin)
                .with_reconnect(false)
                .connect(url)
                .established(),
        )
        .await
        .map_err(|_| anyhow!("relay {relay}: no answer in 10 s"))?
        .with_context(|| format!("relay {relay}"))?;

        let (tx, events) = mpsc::channel(1024);
        let openers: Openers = Default::default();
        let watcher = tokio::spawn(watch(
            consumer,
            announced,
            me,
            Some((secret.to_vec(), openers.clone())),
            tx,
            epoch,
        ));
        Ok(Self {
            me,
            epoch,
            relay,
            connection,
            _client: client,
            _origin: origin,
            _broadcast: broadcast,
            tracks,
            control: Sealer::new(&secret, me, 0)?,
            media: Sealer::new(&secret, me, 0)?,
            openers,
            events,
            watcher,
            sent_bytes: [0; 4],
            sent_objects: [0; 4],
        })
    }

    /// Seals `payload` and publishes it as a group of its own on `track`.
    pub fn publish(&mut self, track: Track, payload: &[u8]) -> Result<()> {
        let sealer = match track {
            Track::Control => &mut self.control,
            _ => &mut self.media,
        };
        let sealed = sealer.seal(track, payload)?;
        self.sent_bytes[track as usize] += sealed.len() as u64;
        self.sent_objects[track as usize] += 1;
        let t = &mut self.tracks[track as usize];
        let mut g = t.append_group().map_err(moq("publishing"))?;
        g.write_frame(moq_net::Timestamp::now(), sealed)
            .map_err(moq("publishing"))?;
        g.finish().map_err(moq("publishing"))?;
        Ok(())
    }

    /// Seals our media with `key` from now on (a new epoch, after someone left).
    pub fn rekey(&mut self, epoch: u16, key: &[u8; 32]) -> Result<()> {
        self.media = Sealer::new(key, self.me, epoch)?;
        Ok(())
    }

    /// Opens `peer`'s objects of `epoch` with `key` from now on.
    pub fn add_peer_key(&self, peer: u32, epoch: u16, key: &[u8; 32]) {
        if let Ok(map) = self.openers.lock() {
            if let Some(o) = map.get(&peer) {
                if let Ok(mut o) = o.lock() {
                    o.add_epoch(epoch, key);
                }
            }
        }
    }

    /// The connection's own figures: (RTT, bytes sent, bytes received) where known.
    pub fn stats(&self) -> (Option<Duration>, Option<u64>, Option<u64>) {
        match self.connection.monitor().stats() {
            Some(s) => (s.rtt, s.bytes_sent, s.bytes_received),
            None => (None, None, None),
        }
    }

    pub fn connected(&self) -> bool {
        self.connection.connected()
    }

    /// Ends our broadcast (the others see us leave) and the connection.
    pub async fn leave(self) {
        for t in &self.tracks {
            let _ = t.finish();
        }
        self.watcher.abort();
        let _ = tokio::time::timeout(Duration::from_secs(1), self.connection.close()).await;
    }
}

fn us(epoch: Instant) -> u64 {
    epoch.elapsed().as_micros() as u64
}

/// Follows the room's announcements: a broadcast that appears is subscribed track by track,
/// one that goes is a participant leaving.
async fn watch(
    consumer: moq_net::origin::Consumer,
    mut announced: moq_net::announce::Consumer,
    me: u32,
    keys: Option<(Vec<u8>, Openers)>,
    tx: mpsc::Sender<Arrival>,
    epoch: Instant,
) {
    let mut peers: HashMap<u32, Vec<tokio::task::JoinHandle<()>>> = HashMap::new();
    while let Some(update) = announced.next().await {
        let Some(id) = participant_id(update.prefix.as_str()) else {
            continue;
        };
        if id == me {
            continue;
        }
        if update.kind.is_active() {
            if peers.contains_key(&id) {
                continue;
            }
            if tx
                .send((RoomEvent::PeerJoined(id), us(epoch)))
                .await
                .is_err()
            {
                break;
            }
            let path = moq_net::Path::new(update.prefix.as_str()).to_owned();
            let Ok(bc) = consumer.request_broadcast(&path).await else {
                continue;
            };
            let opener = keys.as_ref().map(|(secret, openers)| {
                let o = Arc::new(Mutex::new(Opener::new(secret, id)));
                if let Ok(mut m) = openers.lock() {
                    m.insert(id, o.clone());
                }
                o
            });
            let mut tasks = Vec::new();
            for track in Track::ALL {
                let bc = bc.clone();
                let tx = tx.clone();
                let opener = opener.clone();
                tasks.push(tokio::spawn(async move {
                    if let Err(e) = follow(bc, track, id, opener, tx, epoch).await {
                        tracing::debug!("{id:08x} {}: {e:#}", track.name());
                    }
                }));
            }
            peers.insert(id, tasks);
        } else if let Some(tasks) = peers.remove(&id) {
            for t in tasks {
                t.abort();
            }
            if tx.send((RoomEvent::PeerLeft(id), us(epoch))).await.is_err() {
                break;
            }
        }
    }
}

/// One track of one participant: each group read on its own task, its object opened.
async fn follow(
    bc: moq_net::broadcast::Consumer,
    track: Track,
    peer: u32,
    opener: Option<Arc<Mutex<Opener>>>,
    tx: mpsc::Sender<Arrival>,
    epoch: Instant,
) -> Result<()> {
    let mut sub = bc
        .track(track.name())
        .map_err(moq("subscribing"))?
        .subscribe(None)
        .await
        .map_err(moq("subscribing"))?;
    while let Some(mut g) = sub.recv_group().await.map_err(moq("receiving"))? {
        let tx = tx.clone();
        let opener = opener.clone();
        tokio::spawn(async move {
            let group = g.sequence;
            while let Ok(Some(frame)) = g.read_frame().await {
                let opened = match &opener {
                    Some(o) => match o.lock() {
                        Ok(mut o) => o.open(track, &frame.payload),
                        Err(_) => Err(anyhow!("poisoned")),
                    },
                    None => Ok(frame.payload.to_vec()),
                };
                let ev = match opened {
                    Ok(payload) => RoomEvent::PeerObject {
                        peer,
                        track,
                        group,
                        payload,
                        sealed: frame.payload.len(),
                    },
                    Err(_) => RoomEvent::PeerDamaged { peer, track },
                };
                if tx.send((ev, us(epoch))).await.is_err() {
                    return;
                }
            }
        });
    }
    Ok(())
}

/// What anyone who knows a room's name but not its code gets from the relay (the relay's own
/// view): every object of every participant, as sealed. For the tests that check the relay
/// sees no face and no voice; the events' payloads are the raw objects.
pub async fn eavesdrop(
    relay: SocketAddr,
    room: &str,
    epoch: Instant,
) -> Result<(moq_tokio::Connection, mpsc::Receiver<Arrival>)> {
    super::relay::install_crypto();
    let mut cfg = moq_tokio::connect::Config::default();
    cfg.tls.insecure = Some(true);
    cfg.bind = Some("127.0.0.1:0".parse()?);
    let client = cfg.init(Default::default()).map_err(moq("relay client"))?;
    let url: url::Url = format!("https://{relay}/facecall/{room}").parse()?;
    let origin = moq_tokio::origin::spawn();
    let consumer = origin.consume();
    let announced = consumer.announced();
    let connection = client
        .with_subscriber(origin)
        .with_reconnect(false)
        .connect(url)
        .established()
        .await
        .with_context(|| format!("relay {relay}"))?;
    let (tx, rx) = mpsc::channel(4096);
    tokio::spawn(watch(consumer, announced, 0, None, tx, epoch));
    Ok((connection, rx))
}
