//! The sender's frame path: camera frame → face state (`FaceTracker`) → the frames the coder
//! trains on → one packet a frame. `Tracker` keeps what the bases train on; `Sender` is the
//! whole of one side's outgoing face as a state machine (training, then coding), driven by the
//! call's sender thread and the preview alike.

use std::time::Instant;

use anyhow::{bail, Result};
use glam::Vec2;

use super::face::{FaceFrame, FaceTracker};
use crate::analysis::overlay::Marks;
use crate::capture::SourceInfo;
use crate::codec::encoder::{prepare, Analysis, EncoderConfig, FrameCoder, SenderTimes};
use crate::codec::reference;
use crate::codec::toi::{self, Placement};
use crate::gpu::kernels::{Kernels, WarpSample};
use crate::model::FaceModel;

/// The sender's analysis, one frame at a time: templates, adaptation of the model (tracked
/// frame to frame) and, from the first frame with a face on (the reference), the textures of
/// interest through each frame's mesh. Keeps every frame's mesh and textures for the bases
/// while `keep` is on (a whole clip for `encode`; the first frames of a call).
pub struct Tracker {
    info: SourceInfo,
    face: FaceTracker,
    model: FaceModel,
    reference: Option<Reference>,
    meshes: Vec<Option<Vec<Vec2>>>,
    textures: Vec<Option<Vec<Vec<f32>>>>,
    frames: usize,
    pub(super) start: Instant,
    marks: Marks,
    /// The first frame that may become the reference (`clip::typical_frame`); earlier
    /// frames keep their meshes and have no textures.
    reference_from: usize,
    /// Live sessions: what `take_analysis` needs to move the reference to the most typical of
    /// the kept frames (frame pixels, depth, iBUG points; by frame index). None: keep the first.
    window: Option<Vec<Option<Kept>>>,
    pub keep: bool,
    last_ms: SenderTimes,
}

/// Frames `Tracker::typical_in_window` holds at most (~440 MB at 1280×720); a longer training
/// window keeps the first face as its reference.
const MAX_WINDOW: usize = 120;

/// A kept frame's pixels, mesh depth and 68 points (`Tracker::typical_in_window`).
type Kept = (Vec<u8>, Vec<f32>, Vec<Vec2>);

// (frame index, pixels, depth, placements, warp table) of the reference frame.
type Reference = (usize, Vec<u8>, Vec<f32>, Vec<Placement>, Vec<WarpSample>);

impl Tracker {
    pub fn new(k: &dyn Kernels, info: &SourceInfo, model: FaceModel) -> Result<Self> {
        let face = FaceTracker::new(info)?.with_model(k, model.clone());
        Ok(Self {
            info: info.clone(),
            face,
            model,
            reference: None,
            meshes: Vec::new(),
            textures: Vec::new(),
            frames: 0,
            start: Instant::now(),
            marks: Default::default(),
            reference_from: 0,
            window: None,
            keep: true,
            last_ms: Default::default(),
        })
    }

    /// Milliseconds the last frame spent in the analysis and the adaptation.
    pub fn last_ms(&self) -> SenderTimes {
        self.last_ms
    }

    /// Takes the reference at frame `i` (or the first good face after it) instead of the first
    /// face: before any frame is tracked.
    pub fn set_reference_from(&mut self, i: usize) {
        self.reference_from = i;
    }

    /// Live sessions: when the kept frames are handed over (`take_analysis`), move the
    /// reference to the most typical face among them (`reference::most_typical`) rather than the
    /// first. Holds the kept frames' pixels until then (a call keeps its first ~40).
    pub fn typical_in_window(&mut self) {
        self.window = Some(Vec::new());
    }

    /// Frames tracked so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The last frame's head box, organ windows and fitted templates (the self view's
    /// overlays).
    pub fn marks(&self) -> &Marks {
        &self.marks
    }

    pub fn has_reference(&self) -> bool {
        self.reference.is_some()
    }

    /// Frames kept with a face on, from the reference on.
    pub fn kept_faces(&self) -> usize {
        self.meshes.iter().filter(|m| m.is_some()).count()
    }

    /// Tracks one frame; its mesh (None: no face, or no reference yet).
    pub fn track(&mut self, k: &dyn Kernels, rgba: &[u8]) -> Result<Option<Vec<Vec2>>> {
        let info = &self.info;
        if rgba.len() != (info.width * info.height * 4) as usize {
            bail!(
                "{}: frame {} has {} bytes, the stream is {}x{}",
                info.description,
                self.frames,
                rgba.len(),
                info.width,
                info.height
            );
        }
        let i = self.frames;
        self.frames += 1;
        let FaceFrame {
            analysis: a,
            adapted,
        } = self.face.process(k, rgba, i as u64);
        let times = self.face.last_ms();
        self.last_ms.analysis = times.analysis;
        self.last_ms.adaptation = times.adaptation;
        self.marks = Marks::of(&a);
        let mesh = adapted.as_ref().map(|m| m.fine.clone());
        if self.reference.is_none() && i >= self.reference_from {
            if let Some(m) = &adapted {
                let top = m.fine.iter().map(|p| p.y).fold(f32::INFINITY, f32::min);
                let lm = &self.model.mesh.landmarks;
                let p = |j: usize| m.fine[lm[j] as usize];
                if let Some(pl) = toi::place(&p, top) {
                    let table = toi::warp_table(&pl, &m.fine, &self.model.mesh.triangles);
                    let depth = m.vertices.iter().map(|v| v.z).collect();
                    self.reference = Some((i, rgba.to_vec(), depth, pl, table));
                }
            }
        }
        let mesh = if self.reference.is_some() || self.reference_from > 0 {
            mesh
        } else {
            None
        };
        if self.keep {
            let tex = match (&self.reference, &mesh) {
                (Some((_, _, _, pl, table)), Some(m)) => {
                    let v: Vec<[f32; 2]> = m.iter().map(|p| [p.x, p.y]).collect();
                    Some(toi::extract(
                        k,
                        pl,
                        table,
                        rgba,
                        info.width,
                        info.height,
                        &v,
                    ))
                }
                _ => None,
            };
            if let Some(w) = self.window.as_mut() {
                let room = w.iter().flatten().count() < MAX_WINDOW;
                let kept = match (&adapted, &a.landmarks, &mesh) {
                    (Some(m), Some(l), Some(_)) if room && l.points.len() == 68 => Some((
                        rgba.to_vec(),
                        m.vertices.iter().map(|v| v.z).collect(),
                        l.points.values().map(|p| Vec2::new(p.0, p.1)).collect(),
                    )),
                    _ => None,
                };
                w.resize(i, None);
                w.push(kept);
            }
            self.meshes.push(mesh.clone());
            self.textures.push(tex);
        }
        Ok(mesh)
    }

    /// What was kept, as an analysis to prepare a coder from; stops keeping.
    /// The analysis so far, the reference where it is now (the first face), leaving the
    /// kept frames to train on: what a quick setup is made from.
    pub fn peek_analysis(&self) -> Option<Analysis> {
        let (reference_index, reference_rgba, reference_depth, placements, table) =
            self.reference.clone()?;
        Some(Analysis {
            frames: self.meshes.len(),
            info: self.info.clone(),
            reference_index,
            reference_rgba,
            reference_depth,
            meshes: self.meshes.clone(),
            placements,
            table,
            textures: self.textures.clone(),
            seconds: self.start.elapsed().as_secs_f64(),
        })
    }

    pub fn take_analysis(&mut self) -> Result<Analysis> {
        self.keep = false;
        if let Some(window) = self.window.take() {
            self.move_reference(window);
        }
        let Some((reference_index, reference_rgba, reference_depth, placements, table)) =
            self.reference.clone()
        else {
            bail!(
                "{}: no face found in {} frames: nothing to code a face model from",
                self.info.description,
                self.frames
            );
        };
        Ok(Analysis {
            frames: self.meshes.len(),
            info: self.info.clone(),
            reference_index,
            reference_rgba,
            reference_depth,
            meshes: std::mem::take(&mut self.meshes),
            placements,
            table,
            textures: std::mem::take(&mut self.textures),
            seconds: self.start.elapsed().as_secs_f64(),
        })
    }
}

impl Tracker {
    /// The reference moved to the most typical of the kept frames, their textures taken again
    /// through the new placements.
    fn move_reference(&mut self, window: Vec<Option<Kept>>) {
        // Every kept face must be held, or its textures could not be taken again (a window
        // longer than MAX_WINDOW, or faces without all 68 points, keep the first reference).
        let held = |i: usize| window.get(i).is_some_and(|k| k.is_some());
        if (0..self.meshes.len()).any(|i| self.meshes[i].is_some() && !held(i)) {
            return;
        }
        let cands: Vec<usize> = (0..window.len())
            .filter(|&i| window[i].is_some() && self.meshes.get(i).is_some_and(|m| m.is_some()))
            .collect();
        let shapes: Vec<Vec<Vec2>> = cands
            .iter()
            .filter_map(|&i| window[i].as_ref().map(|k| k.2.clone()))
            .collect();
        let Some(r) = reference::most_typical(&shapes).map(|j| cands[j]) else {
            return;
        };
        if self.reference.as_ref().is_some_and(|f| f.0 == r) {
            return;
        }
        let (Some(m), Some((rgba, depth, _))) = (self.meshes[r].clone(), window[r].as_ref()) else {
            return;
        };
        let top = m.iter().map(|p| p.y).fold(f32::INFINITY, f32::min);
        let lm = &self.model.mesh.landmarks;
        let Some(pl) = toi::place(&|j: usize| m[lm[j] as usize], top) else {
            return;
        };
        let table = toi::warp_table(&pl, &m, &self.model.mesh.triangles);
        let (w, h) = (self.info.width, self.info.height);
        let cpu = crate::gpu::cpu::CpuKernels;
        for (i, tex) in self.textures.iter_mut().enumerate() {
            *tex = match (window.get(i).and_then(|k| k.as_ref()), &self.meshes[i]) {
                (Some((px, _, _)), Some(mi)) => {
                    let v: Vec<[f32; 2]> = mi.iter().map(|p| [p.x, p.y]).collect();
                    Some(toi::extract(&cpu, &pl, &table, px, w, h, &v))
                }
                _ => None,
            };
        }
        tracing::debug!("reference moved to frame {r}, the most typical kept face");
        self.reference = Some((r, rgba.clone(), depth.clone(), pl, table));
    }
}

/// What one camera frame became on the way out.
#[derive(Debug)]
pub enum Step {
    /// The coder is still learning the face: `faces` of the frames it needs so far.
    Training { faces: usize },
    /// Training ended on this frame: the setup the other side decodes with (sent once, before
    /// any frame packet).
    Setup(Vec<u8>),
    /// Ready, but the other side cannot decode yet: nothing coded.
    Waiting,
    /// A frame packet.
    Packet(Vec<u8>),
    /// The self view only: nothing is trained or coded.
    Viewed,
}

/// A frame's way out: its tracked mesh (the self view's overlay) and what was sent.
pub struct SentFrame {
    pub mesh: Option<Vec<Vec2>>,
    pub step: Step,
    pub times: SenderTimes,
    /// A progressive sender's trained setup, ready on this frame: it goes out beside the
    /// frames, which stay on the quick setup until the other side has decoded it.
    pub upgrade: Option<Vec<u8>>,
}

/// The trained coder of a progressive sender: being made on a thread of its own (the
/// frames go on meanwhile), then waiting for the other side to decode its setup.
enum Trained {
    None,
    Making(std::sync::mpsc::Receiver<Result<FrameCoder>>),
    Ready(Box<FrameCoder>),
    /// Swapped in: nothing more to train.
    Done,
}

/// One side's outgoing face: tracks every frame, trains the coder on the first
/// `train_frames` faces (the reference moved to the most typical of them), then codes a packet
/// a frame at the rate last asked for.
pub struct Sender {
    tracker: Tracker,
    coder: Option<FrameCoder>,
    config: EncoderConfig,
    train_frames: usize,
    coded: usize,
    view_only: bool,
    /// A call's progressive setup: a quick one from the first face, the trained one later.
    progressive: bool,
    trained: Trained,
    /// The highest setup generation the other side has decoded.
    peer_generation: Option<u8>,
    /// The path to the other side may be narrow (the quick setup's size follows).
    narrow_path: bool,
}

impl Sender {
    pub fn new(
        k: &dyn Kernels,
        info: &SourceInfo,
        model: FaceModel,
        train_frames: usize,
        mut config: EncoderConfig,
    ) -> Result<Self> {
        let mut tracker = Tracker::new(k, info, model)?;
        tracker.typical_in_window();
        // A live sender's packets cross a link that loses some: bound how long a lost frame's
        // novelty blocks can differ between the two ends.
        config.refresh = true;
        Ok(Self {
            tracker,
            coder: None,
            config,
            train_frames: train_frames.max(1),
            coded: 0,
            view_only: false,
            progressive: false,
            trained: Trained::None,
            peer_generation: None,
            narrow_path: true,
        })
    }

    /// Frames flow from the first face on, on a quick setup (`EncoderConfig::quick`); the
    /// coder trained on the first `train_frames` faces takes over once the other side has
    /// its setup (`set_peer_generation`).
    pub fn progressive(mut self) -> Self {
        self.progressive = true;
        self
    }

    /// The other side decoded this side's setup of this generation (`Setup::generation`).
    pub fn set_peer_generation(&mut self, g: u8) {
        self.peer_generation = Some(self.peer_generation.map_or(g, |p| p.max(g)));
    }

    /// Whether the path to the other side may be narrow (until told otherwise it may): the
    /// quick setup is made smaller for one.
    pub fn set_narrow_path(&mut self, narrow: bool) {
        self.narrow_path = narrow;
    }

    /// Tracks and shows, keeps nothing for bases, codes nothing (the self view).
    pub fn view_only(k: &dyn Kernels, info: &SourceInfo, model: FaceModel) -> Result<Self> {
        let mut s = Self::new(k, info, model, 1, EncoderConfig::new(8.0))?;
        s.tracker.keep = false;
        s.view_only = true;
        Ok(s)
    }

    /// A new target rate (the network's estimate, the user's slider), for the frames from now.
    pub fn set_kbps(&mut self, kbps: f32) {
        self.config.kbps = kbps;
        if let Some(c) = self
            .coder
            .as_mut()
            .filter(|c| (kbps - c.kbps()).abs() > 0.05)
        {
            c.set_kbps(kbps);
        }
    }

    /// The coder's rate (before training: the one it will start at).
    pub fn kbps(&self) -> f32 {
        self.coder.as_ref().map_or(self.config.kbps, |c| c.kbps())
    }

    /// Face frames the coder has to train on so far.
    pub fn faces(&self) -> usize {
        self.tracker.kept_faces()
    }

    pub fn train_frames(&self) -> usize {
        self.train_frames
    }

    /// Frames tracked so far.
    pub fn frames(&self) -> usize {
        self.tracker.frames()
    }

    /// The last frame's overlays.
    pub fn marks(&self) -> &Marks {
        self.tracker.marks()
    }

    /// One camera frame (RGBA of the source's size). `may_send`: whether the other side can
    /// take frame packets yet (the analysis runs either way, so tracking never goes cold).
    pub fn frame(&mut self, k: &dyn Kernels, rgba: &[u8], may_send: bool) -> Result<SentFrame> {
        let mesh = self.tracker.track(k, rgba)?;
        let mut times = self.tracker.last_ms();
        let upgrade = if self.progressive && !self.view_only {
            self.progress()?
        } else {
            None
        };
        let step = match self.coder.as_mut() {
            _ if self.view_only => Step::Viewed,
            None if self.progressive && self.tracker.kept_faces() > 0 => {
                let quick = self
                    .tracker
                    .peek_analysis()
                    .map(|an| prepare(&an, &self.config.quick(self.narrow_path)))
                    .transpose()?;
                match quick {
                    Some(c) => {
                        let setup = c.setup_packet.clone();
                        self.coder = Some(c);
                        Step::Setup(setup)
                    }
                    None => Step::Training { faces: 0 },
                }
            }
            None if self.progressive || self.tracker.kept_faces() < self.train_frames => {
                Step::Training {
                    faces: self.tracker.kept_faces(),
                }
            }
            None => {
                let an = self.tracker.take_analysis()?;
                let c = prepare(&an, &self.config)?;
                let setup = c.setup_packet.clone();
                self.coder = Some(c);
                Step::Setup(setup)
            }
            Some(_) if !may_send => Step::Waiting,
            Some(c) => {
                let packet = c.code(k, self.coded, rgba, mesh.as_deref())?;
                self.coded += 1;
                let coded = c.last_ms();
                times.motion = coded.motion;
                times.textures = coded.textures;
                times.rate = coded.rate;
                Step::Packet(packet)
            }
        };
        Ok(SentFrame {
            mesh,
            step,
            times,
            upgrade,
        })
    }

    /// The progressive setup's second half: the trained coder started once enough faces are
    /// kept, its setup handed out when made, and swapped in once the other side has it.
    fn progress(&mut self) -> Result<Option<Vec<u8>>> {
        match std::mem::replace(&mut self.trained, Trained::None) {
            Trained::None => {
                if self.coder.is_some() && self.tracker.kept_faces() >= self.train_frames {
                    let an = self.tracker.take_analysis()?;
                    let cfg = self.config.progressive();
                    let (tx, rx) = std::sync::mpsc::channel();
                    std::thread::Builder::new()
                        .name("train".into())
                        .spawn(move || {
                            let _ = tx.send(prepare(&an, &cfg));
                        })?;
                    self.trained = Trained::Making(rx);
                }
                Ok(None)
            }
            Trained::Making(rx) => match rx.try_recv() {
                Ok(c) => {
                    let mut c = c?;
                    c.set_kbps(self.config.kbps);
                    let setup = c.setup_packet.clone();
                    tracing::debug!(
                        "trained setup: {} B, reference {} B, bases {:?}",
                        setup.len(),
                        c.setup.reference_jpeg.len(),
                        c.setup
                            .areas
                            .iter()
                            .map(|a| a.basis.as_ref().map_or((0, 0), |b| (b.rows.len(), b.dim())))
                            .collect::<Vec<_>>()
                    );
                    self.trained = Trained::Ready(Box::new(c));
                    Ok(Some(setup))
                }
                Err(std::sync::mpsc::TryRecvError::Empty) => {
                    self.trained = Trained::Making(rx);
                    Ok(None)
                }
                Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                    bail!("training the coder stopped")
                }
            },
            Trained::Ready(c) => {
                let g = c.setup.generation;
                if g.is_some() && self.peer_generation >= g {
                    self.coder = Some(*c);
                    self.coded = 0;
                    self.trained = Trained::Done;
                } else {
                    self.trained = Trained::Ready(c);
                }
                Ok(None)
            }
            Trained::Done => {
                self.trained = Trained::Done;
                Ok(None)
            }
        }
    }
}
