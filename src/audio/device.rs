//! The call's microphone and loudspeaker through `cpal` (ALSA on Linux).
//!
//! Each device runs on cpal's own stream thread. The data callbacks only move samples between
//! the device buffer and lock-free single-producer single-consumer rings (`rtrb`) and update a
//! few atomics: no locks, no allocation, no blocking calls there. Everything else — resampling
//! to and from the program's 48 kHz, cutting 20-ms frames, choosing configs — happens on the
//! caller's (non-realtime) side.
//!
//! * [`Microphone`]: device → (downmix to mono, callback) → ring → (resample, caller) → 48 kHz
//!   mono frames of [`FRAME`] samples.
//! * [`Speaker`]: 48 kHz mono → (resample, caller) → ring → (fan out to every channel,
//!   callback) → device; the callback also copies what it played (silence included) into a
//!   second ring, the echo canceller's reference, read back at 48 kHz with
//!   [`Speaker::take_played`].
//! * [`Reconnecting`]: reopens a device that went away (unplugged) about once a second,
//!   driven by the call loop's clock.
//!
//! The callback bodies are the plain functions [`capture_callback`] and [`playback_callback`],
//! tested here with synthetic buffers.
//!
//! Thread ownership: `cpal::Stream` is `Send` on every cpal 0.18 backend (cpal asserts it), so
//! a `Microphone`/`Speaker` owns its stream and may be moved to whichever thread runs the call
//! loop; dropping it stops the stream. They are not `Sync` (the stall watchdog uses a `Cell`).

use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, AtomicU8, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use cpal::traits::{DeviceTrait, HostTrait, StreamTrait};
use cpal::{FromSample, Sample, SampleFormat, SizedSample, SupportedStreamConfig};
use cpal::{SupportedStreamConfigRange, SAMPLE_RATE_48K};
use rtrb::{Consumer, Producer, RingBuffer};

/// The program's sample rate and one 20-ms voice frame at it.
pub const RATE: u32 = super::SAMPLE_RATE;
pub const FRAME: usize = super::FRAME_SAMPLES;

/// Capture ring: this long at the device rate (mono) before the callback starts dropping.
const CAPTURE_RING_MS: u32 = 500;
/// Playback ring (and the echo reference ring): this long at the device rate (mono).
const PLAYBACK_RING_MS: u32 = 1000;
/// The level meter publishes one mean square per this many milliseconds of input.
const METER_WINDOW_MS: u32 = 50;
/// A stream whose callback has not run for this long is treated as gone.
const STALL_TIMEOUT: Duration = Duration::from_secs(2);
/// What the level meter reads for digital silence.
pub const LEVEL_FLOOR_DB: f32 = -100.0;

// ---------------------------------------------------------------------------------------------
// Enumeration
// ---------------------------------------------------------------------------------------------

/// The audio devices the host offers, by the name [`Microphone::open`]/[`Speaker::open`] take
/// (on ALSA the PCM name: `default`, `sysdefault:CARD=PCH`, `hw:CARD=0,DEV=0`, `null`, ...).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DeviceList {
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
    pub default_input: Option<String>,
    pub default_output: Option<String>,
}

/// The platform's preferred host (PipeWire/PulseAudio when cpal is built with them, else ALSA),
/// without `cpal::default_host`'s panic when ALSA cannot even load its configuration.
fn host() -> Result<cpal::Host> {
    let mut last = None;
    for id in cpal::available_hosts() {
        match cpal::host_from_id(id) {
            Ok(h) => return Ok(h),
            Err(e) => last = Some(e),
        }
    }
    Err(match last {
        Some(e) => anyhow!("no audio system: {e}"),
        None => anyhow!("no audio system"),
    })
}

/// Runs `f` with alsa-lib's diagnostics for this thread captured instead of printed to stderr
/// (with no sound card, every open prints a dozen `ALSA lib conf.c:...` lines, and the
/// reconnect loop opens every second). Returns the most telling captured message.
/// Side effect: the capture handler stays installed for this thread afterwards.
#[cfg(target_os = "linux")]
fn alsa_quiet<R>(f: impl FnOnce() -> R) -> (R, Option<String>) {
    let out = alsa::Output::local_error_handler().ok();
    let r = f();
    let msg = out.and_then(|o| {
        o.borrow().buffer_string(|b| {
            let text = String::from_utf8_lossy(b);
            let msgs: Vec<&str> = text
                .lines()
                .map(|l| l.split_once(": ").map_or(l, |(_, m)| m).trim())
                .filter(|m| !m.is_empty())
                .collect();
            msgs.iter()
                .find(|m| m.contains("cannot find card"))
                .or(msgs.last())
                .map(|m| (*m).to_owned())
        })
    });
    (r, msg)
}

#[cfg(not(target_os = "linux"))]
fn alsa_quiet<R>(f: impl FnOnce() -> R) -> (R, Option<String>) {
    (f(), None)
}

/// An open's error, with alsa-lib's own explanation where it gave one.
fn open_error(noun: &str, label: &str, e: anyhow::Error, alsa: Option<String>) -> anyhow::Error {
    match alsa {
        Some(m) => anyhow!("{noun} \"{label}\": {e} (ALSA: {m})"),
        None => anyhow!("{noun} \"{label}\": {e}"),
    }
}

/// The name a device is listed and opened by: its id within the host (ALSA's PCM name), or its
/// display name where it has no id.
fn device_key(d: &cpal::Device) -> String {
    match d.id() {
        Ok(id) => id.id().to_owned(),
        Err(_) => d.to_string(),
    }
}

/// Every input and output device. Never panics; no audio system or no devices: empty lists.
pub fn list_devices() -> DeviceList {
    alsa_quiet(list_devices_inner).0
}

fn list_devices_inner() -> DeviceList {
    let mut list = DeviceList::default();
    let Ok(host) = host() else {
        return list;
    };
    if let Ok(devices) = host.devices() {
        for d in devices {
            let key = device_key(&d);
            if d.supports_input() {
                list.inputs.push(key.clone());
            }
            if d.supports_output() {
                list.outputs.push(key);
            }
        }
    }
    list.default_input = host.default_input_device().map(|d| device_key(&d));
    list.default_output = host.default_output_device().map(|d| device_key(&d));
    list
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Direction {
    Input,
    Output,
}

impl Direction {
    fn noun(self) -> &'static str {
        match self {
            Direction::Input => "microphone",
            Direction::Output => "speaker",
        }
    }
}

fn find_device(host: &cpal::Host, name: Option<&str>, dir: Direction) -> Result<cpal::Device> {
    let noun = dir.noun();
    let Some(name) = name else {
        let d = match dir {
            Direction::Input => host.default_input_device(),
            Direction::Output => host.default_output_device(),
        };
        return d.ok_or_else(|| anyhow!("no default {noun}"));
    };
    if let Ok(devices) = host.devices() {
        let mut by_display = None;
        for d in devices {
            if device_key(&d) == name {
                return Ok(d);
            }
            if by_display.is_none() && d.to_string() == name {
                by_display = Some(d);
            }
        }
        if let Some(d) = by_display {
            return Ok(d);
        }
    }
    // ALSA also takes PCM names it doesn't list (`hw:1,0`, `plughw:foo`, ...).
    host.device_by_id(&cpal::DeviceId::new(host.id(), name))
        .ok_or_else(|| anyhow!("no {noun} named \"{name}\""))
}

// ---------------------------------------------------------------------------------------------
// Config choice
// ---------------------------------------------------------------------------------------------

fn format_rank(f: SampleFormat) -> u8 {
    match f {
        SampleFormat::F32 => 8,
        SampleFormat::I16 => 7,
        SampleFormat::I32 => 6,
        SampleFormat::F64 => 5,
        SampleFormat::U16 => 4,
        SampleFormat::U32 => 3,
        SampleFormat::I8 => 2,
        SampleFormat::U8 => 1,
        _ => 0, // 24-bit packed, 64-bit integers, DSD: not built below
    }
}

/// The stream config to ask for, from what the device supports: 48 kHz if any range has it,
/// then the best sample format (f32 > i16 > i32 > f64 > u16 > ...), then the channel count
/// (mono preferred for input, stereo then mono for output). Without 48 kHz: 44.1 kHz, or the
/// rate nearest 48 kHz. `None` when no range has a sample format this module converts.
fn choose_config(
    ranges: &[SupportedStreamConfigRange],
    dir: Direction,
) -> Option<SupportedStreamConfig> {
    let channel_rank = |c: u16| -> u8 {
        match (dir, c) {
            (Direction::Input, 1) | (Direction::Output, 2) => 3,
            (_, 1) | (_, 2) => 2,
            (_, 0) => 0,
            _ => 1,
        }
    };
    let best = ranges
        .iter()
        .filter(|r| format_rank(r.sample_format()) > 0 && r.channels() > 0)
        .max_by_key(|r| {
            (
                r.contains_rate(SAMPLE_RATE_48K),
                format_rank(r.sample_format()),
                channel_rank(r.channels()),
            )
        })?;
    let rate = if best.contains_rate(SAMPLE_RATE_48K) {
        SAMPLE_RATE_48K
    } else if best.contains_rate(cpal::SAMPLE_RATE_CD) {
        cpal::SAMPLE_RATE_CD
    } else {
        // 48 kHz lies outside the range: its nearer end.
        if SAMPLE_RATE_48K < best.min_sample_rate() {
            best.min_sample_rate()
        } else {
            best.max_sample_rate()
        }
    };
    (*best).try_with_sample_rate(rate)
}

fn device_config(device: &cpal::Device, dir: Direction) -> Result<SupportedStreamConfig> {
    let ranges: Vec<SupportedStreamConfigRange> = match dir {
        Direction::Input => device.supported_input_configs().map(|i| i.collect()),
        Direction::Output => device.supported_output_configs().map(|i| i.collect()),
    }
    .unwrap_or_default();
    if let Some(c) = choose_config(&ranges, dir) {
        return Ok(c);
    }
    let c = match dir {
        Direction::Input => device.default_input_config(),
        Direction::Output => device.default_output_config(),
    }
    .map_err(|e| anyhow!("{e}"))?;
    if format_rank(c.sample_format()) == 0 {
        return Err(anyhow!("unsupported sample format {}", c.sample_format()));
    }
    Ok(c)
}

/// What a device was opened with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamInfo {
    /// The name it was found by (see [`DeviceList`]).
    pub device: String,
    pub sample_rate: u32,
    pub channels: u16,
    pub sample_format: String,
}

// ---------------------------------------------------------------------------------------------
// Shared state between a callback and its owner
// ---------------------------------------------------------------------------------------------

/// The stream error callback's last error, as a small code (no allocation on the audio thread).
fn error_code(kind: cpal::ErrorKind) -> u8 {
    use cpal::ErrorKind as K;
    match kind {
        K::DeviceNotAvailable => 1,
        K::StreamInvalidated => 2,
        K::Xrun => 3,
        K::DeviceChanged => 4,
        K::RealtimeDenied => 5,
        K::DeviceBusy => 6,
        K::BackendError => 7,
        _ => 8,
    }
}

fn error_text(code: u8) -> Option<&'static str> {
    Some(match code {
        0 => return None,
        1 => "device not available",
        2 => "stream invalidated",
        3 => "buffer overrun/underrun",
        4 => "device changed",
        5 => "real-time priority denied",
        6 => "device busy",
        7 => "backend error",
        _ => "stream error",
    })
}

/// Atomics a stream's callbacks update and its owner reads.
#[derive(Debug, Default)]
pub struct StreamShared {
    /// Set by the error callback when the device is gone; the stream won't call back again.
    dead: AtomicBool,
    last_error: AtomicU8,
    xruns: AtomicU64,
    /// Device frames the data callback handled (captured or played, silence included).
    frames: AtomicU64,
    /// Input: device frames dropped because the capture ring was full.
    /// Output: device frames the callback had no data for (it played silence).
    short_frames: AtomicU64,
    /// Output: callbacks that found the ring short (underrun events).
    underruns: AtomicU64,
    /// Output: frames played that the echo-reference ring had no room for.
    reference_dropped: AtomicU64,
    /// Input: mean square (f32 bits) of the last meter window.
    mean_square: AtomicU32,
    /// Output: the device's own delay from the callback to the DAC, in µs.
    device_delay_us: AtomicU64,
}

impl StreamShared {
    /// The error callback: counts xruns, marks the stream dead when the device went away.
    pub fn on_error(&self, kind: cpal::ErrorKind) {
        use cpal::ErrorKind as K;
        self.last_error.store(error_code(kind), Ordering::Relaxed);
        match kind {
            K::Xrun => {
                self.xruns.fetch_add(1, Ordering::Relaxed);
            }
            K::DeviceNotAvailable | K::StreamInvalidated => {
                self.dead.store(true, Ordering::Release);
            }
            _ => {}
        }
    }

    /// Device frames the data callback handled (captured or played, silence included).
    pub fn frames(&self) -> u64 {
        self.frames.load(Ordering::Acquire)
    }

    /// Input: frames dropped on a full ring. Output: frames played as silence.
    pub fn short_frames(&self) -> u64 {
        self.short_frames.load(Ordering::Relaxed)
    }

    /// Output: callbacks that found the ring short.
    pub fn underruns(&self) -> u64 {
        self.underruns.load(Ordering::Relaxed)
    }

    /// Input: the last meter window's RMS in dBFS (a full-scale sine reads -3).
    pub fn level_db(&self) -> f32 {
        let ms = f32::from_bits(self.mean_square.load(Ordering::Relaxed));
        if ms > 0.0 {
            (10.0 * ms.log10()).max(LEVEL_FLOOR_DB)
        } else {
            LEVEL_FLOOR_DB
        }
    }
}

/// The capture callback's own accumulator for the level meter (lives in the callback closure).
#[derive(Debug, Clone)]
pub struct MeterWindow {
    sum: f64,
    n: usize,
    window: usize,
}

impl MeterWindow {
    /// Publish one mean square every `window` mono samples.
    pub fn new(window: usize) -> Self {
        Self {
            sum: 0.0,
            n: 0,
            window: window.max(1),
        }
    }

    fn add(&mut self, x: f32, shared: &StreamShared) {
        self.sum += f64::from(x) * f64::from(x);
        self.n += 1;
        if self.n >= self.window {
            let ms = (self.sum / self.n as f64) as f32;
            shared.mean_square.store(ms.to_bits(), Ordering::Relaxed);
            self.sum = 0.0;
            self.n = 0;
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The realtime callback bodies
// ---------------------------------------------------------------------------------------------

#[inline]
fn downmix<T>(frame: &[T]) -> f32
where
    T: Sample,
    f32: FromSample<T>,
{
    let sum: f32 = frame.iter().map(|&s| f32::from_sample_(s)).sum();
    sum / frame.len() as f32
}

/// Capture data callback: `data` is interleaved with `channels` channels; each frame is
/// converted to f32 (full scale ±1), averaged to mono, metered and pushed into `prod`. When the
/// ring is full the rest of the block is dropped and counted. No locks, no allocation.
pub fn capture_callback<T>(
    data: &[T],
    channels: usize,
    prod: &mut Producer<f32>,
    meter: &mut MeterWindow,
    shared: &StreamShared,
) where
    T: Sample,
    f32: FromSample<T>,
{
    let channels = channels.max(1);
    let frames = data.len() / channels;
    for frame in data.chunks_exact(channels) {
        meter.add(downmix(frame), shared);
    }
    let room = prod.slots().min(frames);
    let pushed = match prod.write_chunk_uninit(room) {
        Ok(chunk) => chunk.fill_from_iter(data.chunks_exact(channels).map(downmix)),
        Err(_) => 0,
    };
    if pushed < frames {
        shared
            .short_frames
            .fetch_add((frames - pushed) as u64, Ordering::Relaxed);
    }
    shared.frames.fetch_add(frames as u64, Ordering::Release);
}

/// Playback data callback: fills the interleaved `out` (`channels` channels) from the mono
/// ring `cons`, the same sample on every channel; where the ring runs short it plays silence
/// and counts an underrun. Every frame it played (silence included) also goes into `played`,
/// the echo canceller's reference, so that reference stays aligned with the loudspeaker.
/// No locks, no allocation.
pub fn playback_callback<T>(
    out: &mut [T],
    channels: usize,
    cons: &mut Consumer<f32>,
    played: &mut Producer<f32>,
    shared: &StreamShared,
) where
    T: Sample + FromSample<f32>,
    f32: FromSample<T>,
{
    let channels = channels.max(1);
    let frames = out.len() / channels;
    let avail = cons.slots().min(frames);
    let mut written = 0;
    if let Ok(chunk) = cons.read_chunk(avail) {
        let (a, b) = chunk.as_slices();
        for (frame, &x) in out.chunks_exact_mut(channels).zip(a.iter().chain(b)) {
            frame.fill(T::from_sample_(x));
            written += 1;
        }
        chunk.commit_all();
    }
    for frame in out.chunks_exact_mut(channels).skip(written) {
        frame.fill(T::EQUILIBRIUM);
    }
    // Anything past the last whole frame (a malformed buffer) is silenced too.
    for s in out.iter_mut().skip(frames * channels) {
        *s = T::EQUILIBRIUM;
    }
    if written < frames {
        shared.underruns.fetch_add(1, Ordering::Relaxed);
        shared
            .short_frames
            .fetch_add((frames - written) as u64, Ordering::Relaxed);
    }

    let room = played.slots().min(frames);
    let copied = match played.write_chunk_uninit(room) {
        Ok(chunk) => chunk.fill_from_iter(
            out.chunks_exact(channels)
                .map(|f| <f32 as FromSample<T>>::from_sample_(f[0])),
        ),
        Err(_) => 0,
    };
    if copied < frames {
        shared
            .reference_dropped
            .fetch_add((frames - copied) as u64, Ordering::Relaxed);
    }
    shared.frames.fetch_add(frames as u64, Ordering::Release);
}

// ---------------------------------------------------------------------------------------------
// Resampling (caller side only)
// ---------------------------------------------------------------------------------------------

fn gcd(mut a: u64, mut b: u64) -> u64 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}

/// Streaming windowed-sinc resampler (Blackman window, 32 taps per output sample) for a fixed
/// ratio of two integer rates. Feed it blocks of any size; it keeps its history between calls.
/// Delay: `HALF` input samples. Not for the audio callback (it allocates as it grows).
#[derive(Debug, Clone)]
pub struct Resampler {
    /// Output samples per `down` input samples (rates divided by their gcd).
    up: u64,
    down: u64,
    /// Filter taps for each of `up` phases (when `up` is small enough to tabulate).
    table: Option<Vec<f32>>,
    cutoff: f64,
    /// Input history; `buf[0]` is input sample number `buf_start` (negative: the zero prefill).
    buf: Vec<f32>,
    buf_start: i64,
    /// Next output's position in input samples: `ipos + phase / up`.
    ipos: i64,
    phase: u64,
}

const HALF: usize = 16;
const TAPS: usize = 2 * HALF;
const MAX_TABLE_PHASES: u64 = 2048;

impl Resampler {
    pub fn new(from_rate: u32, to_rate: u32) -> Self {
        let from = u64::from(from_rate.max(1));
        let to = u64::from(to_rate.max(1));
        let g = gcd(from, to);
        let (up, down) = (to / g, from / g);
        // Downsampling: cut at the output's Nyquist; leave a little transition band.
        let cutoff = 0.94 * (up as f64 / down as f64).min(1.0);
        let mut r = Self {
            up,
            down,
            table: None,
            cutoff,
            buf: vec![0.0; HALF],
            buf_start: -(HALF as i64),
            ipos: 0,
            phase: 0,
        };
        if up <= MAX_TABLE_PHASES {
            let mut t = Vec::with_capacity(up as usize * TAPS);
            for p in 0..up {
                t.extend_from_slice(&r.taps(p));
            }
            r.table = Some(t);
        }
        r
    }

    /// Output samples per input sample.
    pub fn ratio(&self) -> f64 {
        self.up as f64 / self.down as f64
    }

    /// Taps for phase `p`: weights of inputs `ipos - HALF + 1 ..= ipos + HALF`, summing to 1.
    fn taps(&self, p: u64) -> [f32; TAPS] {
        let frac = p as f64 / self.up as f64;
        let mut w = [0.0f64; TAPS];
        for (j, wj) in w.iter_mut().enumerate() {
            let k = j as f64 - (HALF as f64 - 1.0); // input offset from ipos
            let tau = frac - k; // distance of the output point from that input
            let x = tau / HALF as f64; // -1..1 across the window
            let win = if x.abs() >= 1.0 {
                0.0
            } else {
                0.42 + 0.5 * (std::f64::consts::PI * x).cos()
                    + 0.08 * (2.0 * std::f64::consts::PI * x).cos()
            };
            let arg = std::f64::consts::PI * self.cutoff * tau;
            let sinc = if arg.abs() < 1e-12 {
                1.0
            } else {
                arg.sin() / arg
            };
            *wj = sinc * win;
        }
        let sum: f64 = w.iter().sum();
        let mut out = [0.0f32; TAPS];
        for (o, x) in out.iter_mut().zip(w) {
            *o = (x / sum) as f32;
        }
        out
    }

    /// Resample `input` (the next samples of the stream), appending to `out`.
    pub fn process(&mut self, input: &[f32], out: &mut Vec<f32>) {
        self.buf.extend_from_slice(input);
        let end = self.buf_start + self.buf.len() as i64; // one past the last input
        out.reserve(((input.len() as f64) * self.ratio()) as usize + 2);
        // Output at ipos+frac needs inputs up to ipos + HALF.
        while self.ipos + (HALF as i64) < end {
            let first = (self.ipos - (HALF as i64 - 1) - self.buf_start) as usize;
            let window = &self.buf[first..first + TAPS];
            let on_the_fly: [f32; TAPS];
            let taps: &[f32] = match &self.table {
                Some(t) => {
                    let p = self.phase as usize * TAPS;
                    &t[p..p + TAPS]
                }
                None => {
                    on_the_fly = self.taps(self.phase);
                    &on_the_fly
                }
            };
            out.push(window.iter().zip(taps).map(|(x, h)| x * h).sum());
            self.phase += self.down;
            self.ipos += (self.phase / self.up) as i64;
            self.phase %= self.up;
        }
        // Keep only what the next output still needs.
        let keep_from = self.ipos - (HALF as i64 - 1);
        let drop = (keep_from - self.buf_start).clamp(0, self.buf.len() as i64) as usize;
        if drop > 0 {
            self.buf.drain(..drop);
            self.buf_start += drop as i64;
        }
    }

    /// Input samples buffered but not yet reflected in the output (the filter's look-ahead).
    pub fn delay_input_samples(&self) -> usize {
        HALF
    }
}

// ---------------------------------------------------------------------------------------------
// Stall watchdog
// ---------------------------------------------------------------------------------------------

/// Notices a stream whose callback stopped running without an error (suspend, a wedged driver).
#[derive(Debug)]
struct Watchdog {
    last: Cell<(u64, Instant)>,
}

impl Watchdog {
    fn new() -> Self {
        Self {
            last: Cell::new((0, Instant::now())),
        }
    }

    fn alive(&self, shared: &StreamShared) -> bool {
        if shared.dead.load(Ordering::Acquire) {
            return false;
        }
        let frames = shared.frames.load(Ordering::Acquire);
        let (seen, at) = self.last.get();
        let now = Instant::now();
        if frames != seen {
            self.last.set((frames, now));
            true
        } else {
            now.duration_since(at) < STALL_TIMEOUT
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Microphone
// ---------------------------------------------------------------------------------------------

/// A capture device delivering 48 kHz mono 20-ms frames.
pub struct Microphone {
    _stream: cpal::Stream,
    cons: Consumer<f32>,
    shared: Arc<StreamShared>,
    resampler: Option<Resampler>,
    scratch: Vec<f32>,
    /// 48 kHz samples not yet handed out as a frame.
    pending: Vec<f32>,
    info: StreamInfo,
    watchdog: Watchdog,
}

fn build_input<T>(
    device: &cpal::Device,
    config: cpal::StreamConfig,
    mut prod: Producer<f32>,
    shared: Arc<StreamShared>,
) -> std::result::Result<cpal::Stream, cpal::Error>
where
    T: SizedSample + Send + 'static,
    f32: FromSample<T>,
{
    let channels = usize::from(config.channels);
    let mut meter = MeterWindow::new((config.sample_rate * METER_WINDOW_MS / 1000) as usize);
    let data_shared = shared.clone();
    device.build_input_stream(
        config,
        move |data: &[T], _: &cpal::InputCallbackInfo| {
            capture_callback(data, channels, &mut prod, &mut meter, &data_shared);
        },
        move |err: cpal::Error| shared.on_error(err.kind()),
        None,
    )
}

impl Microphone {
    /// Open the named input device (see [`list_devices`]), or the default one, and start it.
    /// Errors are one line, e.g. `microphone "default": ...`.
    pub fn open(name: Option<&str>) -> Result<Microphone> {
        let (r, alsa) = alsa_quiet(|| Self::open_inner(name));
        r.map_err(|e| open_error("microphone", name.unwrap_or("default"), e, alsa))
    }

    fn open_inner(name: Option<&str>) -> Result<Microphone> {
        let host = host()?;
        let device = find_device(&host, name, Direction::Input)?;
        let supported = device_config(&device, Direction::Input)?;
        let mut config = supported.config();
        config.buffer_size = cpal::BufferSize::Default;
        let rate = config.sample_rate.max(1);
        let (prod, cons) = RingBuffer::new((rate * CAPTURE_RING_MS / 1000) as usize);
        let shared = Arc::new(StreamShared::default());
        let s = shared.clone();
        let stream = match supported.sample_format() {
            SampleFormat::F32 => build_input::<f32>(&device, config, prod, s),
            SampleFormat::I16 => build_input::<i16>(&device, config, prod, s),
            SampleFormat::I32 => build_input::<i32>(&device, config, prod, s),
            SampleFormat::F64 => build_input::<f64>(&device, config, prod, s),
            SampleFormat::U16 => build_input::<u16>(&device, config, prod, s),
            SampleFormat::U32 => build_input::<u32>(&device, config, prod, s),
            SampleFormat::I8 => build_input::<i8>(&device, config, prod, s),
            SampleFormat::U8 => build_input::<u8>(&device, config, prod, s),
            f => return Err(anyhow!("unsupported sample format {f}")),
        }
        .map_err(|e| anyhow!("{e}"))?;
        stream.play().map_err(|e| anyhow!("{e}"))?;
        Ok(Microphone {
            _stream: stream,
            cons,
            shared,
            resampler: (rate != RATE).then(|| Resampler::new(rate, RATE)),
            scratch: Vec::with_capacity(rate as usize),
            pending: Vec::with_capacity(4 * FRAME),
            info: StreamInfo {
                device: device_key(&device),
                sample_rate: rate,
                channels: config.channels,
                sample_format: supported.sample_format().to_string(),
            },
            watchdog: Watchdog::new(),
        })
    }

    /// The next whole 20-ms frame (48 kHz mono) captured so far, if there is one; never blocks.
    /// Call it until it returns `false` each time round the call loop.
    pub fn read_frame(&mut self, out: &mut [f32; FRAME]) -> bool {
        if self.pending.len() < FRAME {
            let n = self.cons.slots();
            if n > 0 {
                self.scratch.resize(n, 0.0);
                let (got, _) = self.cons.pop_partial_slice(&mut self.scratch);
                let got = got.len();
                match &mut self.resampler {
                    Some(r) => r.process(&self.scratch[..got], &mut self.pending),
                    None => self.pending.extend_from_slice(&self.scratch[..got]),
                }
            }
        }
        if self.pending.len() < FRAME {
            return false;
        }
        out.copy_from_slice(&self.pending[..FRAME]);
        self.pending.drain(..FRAME);
        true
    }

    /// Recent input level (RMS over the last 50 ms) in dBFS: a full-scale sine reads -3,
    /// silence [`LEVEL_FLOOR_DB`].
    pub fn level(&self) -> f32 {
        self.shared.level_db()
    }

    /// False once the stream reported its device gone, or its callback stalled for 2 s.
    pub fn is_alive(&self) -> bool {
        self.watchdog.alive(&self.shared)
    }

    /// Device samples (frames) dropped because the caller didn't read fast enough.
    pub fn dropped_samples(&self) -> u64 {
        self.shared.short_frames.load(Ordering::Relaxed)
    }

    /// Overruns the backend reported.
    pub fn xruns(&self) -> u64 {
        self.shared.xruns.load(Ordering::Relaxed)
    }

    /// The stream error callback's most recent error, if any.
    pub fn last_error(&self) -> Option<&'static str> {
        error_text(self.shared.last_error.load(Ordering::Relaxed))
    }

    /// Device, rate, channels and format the stream runs at.
    pub fn info(&self) -> &StreamInfo {
        &self.info
    }
}

// ---------------------------------------------------------------------------------------------
// Speaker
// ---------------------------------------------------------------------------------------------

/// A playback device taking 48 kHz mono.
pub struct Speaker {
    stream: cpal::Stream,
    prod: Producer<f32>,
    played: Consumer<f32>,
    shared: Arc<StreamShared>,
    /// 48 kHz → device rate, for what is written.
    resampler: Option<Resampler>,
    /// Device rate → 48 kHz, for the echo reference.
    reference_resampler: Option<Resampler>,
    /// Device-rate samples resampled but not yet in the ring (at most a few).
    staged: Vec<f32>,
    scratch: Vec<f32>,
    /// 48 kHz reference samples not yet taken.
    reference: Vec<f32>,
    info: StreamInfo,
    watchdog: Watchdog,
}

fn build_output<T>(
    device: &cpal::Device,
    config: cpal::StreamConfig,
    mut cons: Consumer<f32>,
    mut played: Producer<f32>,
    shared: Arc<StreamShared>,
) -> std::result::Result<cpal::Stream, cpal::Error>
where
    T: SizedSample + FromSample<f32> + Send + 'static,
    f32: FromSample<T>,
{
    let channels = usize::from(config.channels);
    let data_shared = shared.clone();
    device.build_output_stream(
        config,
        move |out: &mut [T], info: &cpal::OutputCallbackInfo| {
            let ts = info.timestamp();
            let delay = ts.playback.duration_since(ts.callback);
            data_shared
                .device_delay_us
                .store(delay.as_micros() as u64, Ordering::Relaxed);
            playback_callback(out, channels, &mut cons, &mut played, &data_shared);
        },
        move |err: cpal::Error| shared.on_error(err.kind()),
        None,
    )
}

impl Speaker {
    /// Open the named output device (see [`list_devices`]), or the default one, and start it
    /// (playing silence until [`Speaker::write`] is called). Errors are one line.
    pub fn open(name: Option<&str>) -> Result<Speaker> {
        let (r, alsa) = alsa_quiet(|| Self::open_inner(name));
        r.map_err(|e| open_error("speaker", name.unwrap_or("default"), e, alsa))
    }

    fn open_inner(name: Option<&str>) -> Result<Speaker> {
        let host = host()?;
        let device = find_device(&host, name, Direction::Output)?;
        let supported = device_config(&device, Direction::Output)?;
        let mut config = supported.config();
        config.buffer_size = cpal::BufferSize::Default;
        let rate = config.sample_rate.max(1);
        let len = (rate * PLAYBACK_RING_MS / 1000) as usize;
        let (prod, cons) = RingBuffer::new(len);
        let (played_prod, played) = RingBuffer::new(len);
        let shared = Arc::new(StreamShared::default());
        let s = shared.clone();
        let (d, c, p) = (&device, config, played_prod);
        let stream = match supported.sample_format() {
            SampleFormat::F32 => build_output::<f32>(d, c, cons, p, s),
            SampleFormat::I16 => build_output::<i16>(d, c, cons, p, s),
            SampleFormat::I32 => build_output::<i32>(d, c, cons, p, s),
            SampleFormat::F64 => build_output::<f64>(d, c, cons, p, s),
            SampleFormat::U16 => build_output::<u16>(d, c, cons, p, s),
            SampleFormat::U32 => build_output::<u32>(d, c, cons, p, s),
            SampleFormat::I8 => build_output::<i8>(d, c, cons, p, s),
            SampleFormat::U8 => build_output::<u8>(d, c, cons, p, s),
            f => return Err(anyhow!("unsupported sample format {f}")),
        }
        .map_err(|e| anyhow!("{e}"))?;
        stream.play().map_err(|e| anyhow!("{e}"))?;
        let resample = rate != RATE;
        Ok(Speaker {
            stream,
            prod,
            played,
            shared,
            resampler: resample.then(|| Resampler::new(RATE, rate)),
            reference_resampler: resample.then(|| Resampler::new(rate, RATE)),
            staged: Vec::with_capacity(FRAME * 4),
            scratch: Vec::with_capacity(rate as usize),
            reference: Vec::with_capacity(FRAME * 4),
            info: StreamInfo {
                device: device_key(&device),
                sample_rate: rate,
                channels: config.channels,
                sample_format: supported.sample_format().to_string(),
            },
            watchdog: Watchdog::new(),
        })
    }

    fn device_rate(&self) -> u32 {
        self.info.sample_rate
    }

    fn flush_staged(&mut self) {
        if !self.staged.is_empty() {
            let (done, _) = self.prod.push_partial_slice(&self.staged);
            let n = done.len();
            self.staged.drain(..n);
        }
    }

    /// Room in the ring now, in 48 kHz samples.
    pub fn room(&self) -> usize {
        let free = self.prod.slots().saturating_sub(self.staged.len()) as u64;
        let r = free * u64::from(RATE) / u64::from(self.device_rate());
        // Leave a sample for the resampler's rounding.
        (r as usize).saturating_sub(usize::from(self.resampler.is_some()))
    }

    /// Queue 48 kHz mono samples for playing; never blocks. Takes as many as there is room for
    /// (see [`Speaker::room`]) and returns that count; the rest are the caller's to keep or drop.
    pub fn write(&mut self, samples: &[f32]) -> usize {
        self.flush_staged();
        let take = samples.len().min(self.room());
        match &mut self.resampler {
            Some(r) => r.process(&samples[..take], &mut self.staged),
            None => self.staged.extend_from_slice(&samples[..take]),
        }
        self.flush_staged();
        take
    }

    /// How far ahead of the loudspeaker the next written sample is, in ms: what is queued in
    /// the ring plus the device's own reported delay. The play-out delay to add for lip sync.
    pub fn queued_ms(&self) -> f32 {
        let cap = self.prod.buffer().capacity();
        let queued = cap.saturating_sub(self.prod.slots()) + self.staged.len();
        let resampler = if self.resampler.is_some() {
            HALF as f32 * 1000.0 / RATE as f32
        } else {
            0.0
        };
        let device = self.shared.device_delay_us.load(Ordering::Relaxed) as f32 / 1000.0;
        queued as f32 * 1000.0 / self.device_rate() as f32 + resampler + device
    }

    /// The audio clock: samples (at 48 kHz) the device has played so far, silence included.
    pub fn played_samples(&self) -> u64 {
        let frames = self.shared.frames.load(Ordering::Acquire);
        (u128::from(frames) * u128::from(RATE) / u128::from(self.device_rate())) as u64
    }

    /// What went out to the loudspeaker (48 kHz mono, silence included), for the echo
    /// canceller's reference: copies up to `out.len()` samples, returns how many.
    /// Call it regularly: the reference ring holds 1 s, then the callback drops (and counts).
    pub fn take_played(&mut self, out: &mut [f32]) -> usize {
        if self.reference.len() < out.len() {
            let n = self.played.slots();
            if n > 0 {
                self.scratch.resize(n, 0.0);
                let (got, _) = self.played.pop_partial_slice(&mut self.scratch);
                let got = got.len();
                match &mut self.reference_resampler {
                    Some(r) => r.process(&self.scratch[..got], &mut self.reference),
                    None => self.reference.extend_from_slice(&self.scratch[..got]),
                }
            }
        }
        let n = out.len().min(self.reference.len());
        out[..n].copy_from_slice(&self.reference[..n]);
        self.reference.drain(..n);
        n
    }

    /// False once the stream reported its device gone, or its callback stalled for 2 s.
    pub fn is_alive(&self) -> bool {
        self.watchdog.alive(&self.shared)
    }

    /// Callbacks that found the ring short of data (and played silence for the rest).
    pub fn underruns(&self) -> u64 {
        self.shared.underruns.load(Ordering::Relaxed)
    }

    /// Device samples played as silence because the ring was empty.
    pub fn silence_samples(&self) -> u64 {
        self.shared.short_frames.load(Ordering::Relaxed)
    }

    /// Reference samples lost because [`Speaker::take_played`] wasn't called often enough.
    pub fn reference_dropped(&self) -> u64 {
        self.shared.reference_dropped.load(Ordering::Relaxed)
    }

    /// Underruns the backend itself reported.
    pub fn xruns(&self) -> u64 {
        self.shared.xruns.load(Ordering::Relaxed)
    }

    /// The stream error callback's most recent error, if any.
    pub fn last_error(&self) -> Option<&'static str> {
        error_text(self.shared.last_error.load(Ordering::Relaxed))
    }

    /// Device, rate, channels and format the stream runs at.
    pub fn info(&self) -> &StreamInfo {
        &self.info
    }

    /// Frames per callback the device runs with, if the backend knows.
    pub fn buffer_frames(&self) -> Option<u32> {
        self.stream.buffer_size().ok()
    }
}

// Both may move to the call loop's thread.
const _: () = {
    const fn send<T: Send>() {}
    send::<Microphone>();
    send::<Speaker>();
};

// ---------------------------------------------------------------------------------------------
// Reconnecting
// ---------------------------------------------------------------------------------------------

/// Something that can go away.
pub trait Liveness {
    fn is_alive(&self) -> bool;
}

impl Liveness for Microphone {
    fn is_alive(&self) -> bool {
        Microphone::is_alive(self)
    }
}

impl Liveness for Speaker {
    fn is_alive(&self) -> bool {
        Speaker::is_alive(self)
    }
}

type Opener<T> = Box<dyn FnMut() -> Result<T> + Send>;

/// A device that reopens itself: while it is missing or dead, [`Reconnecting::poll`] calls the
/// opener at most once per interval; the call goes on silent meanwhile and picks the device up
/// again when it returns. The clock is the caller's (µs, any epoch, non-decreasing), so it is
/// testable without hardware or sleeping.
pub struct Reconnecting<T> {
    opener: Opener<T>,
    device: Option<T>,
    interval_us: u64,
    /// When the next open may be tried; `None`: at the next poll.
    next_try_us: Option<u64>,
    attempts: u64,
    reconnects: u64,
    ever_opened: bool,
    last_error: Option<String>,
}

impl<T: Liveness> Reconnecting<T> {
    /// Nothing is opened until the first [`Reconnecting::poll`].
    pub fn new(opener: impl FnMut() -> Result<T> + Send + 'static, interval: Duration) -> Self {
        Self {
            opener: Box::new(opener),
            device: None,
            interval_us: interval.as_micros() as u64,
            next_try_us: None,
            attempts: 0,
            reconnects: 0,
            ever_opened: false,
            last_error: None,
        }
    }

    /// Drop the device if it died; try to open it if it is missing and the interval has
    /// passed. Returns the live device, if any.
    pub fn poll(&mut self, now_us: u64) -> Option<&mut T> {
        if self.device.as_ref().is_some_and(|d| !d.is_alive()) {
            self.device = None;
            self.last_error = Some("device lost".to_owned());
            self.next_try_us = Some(now_us.saturating_add(self.interval_us));
        }
        if self.device.is_none() && self.next_try_us.is_none_or(|t| now_us >= t) {
            self.attempts += 1;
            match (self.opener)() {
                Ok(d) => {
                    if self.ever_opened || self.attempts > 1 {
                        self.reconnects += 1;
                    }
                    self.ever_opened = true;
                    self.attempts = 0;
                    self.last_error = None;
                    self.next_try_us = None;
                    self.device = Some(d);
                }
                Err(e) => {
                    self.last_error = Some(e.to_string());
                    self.next_try_us = Some(now_us.saturating_add(self.interval_us));
                }
            }
        }
        self.device.as_mut()
    }

    /// The device, if it is open (as of the last poll).
    pub fn get(&mut self) -> Option<&mut T> {
        self.device.as_mut()
    }

    pub fn is_connected(&self) -> bool {
        self.device.is_some()
    }

    /// Failed opens since the device was last up.
    pub fn failed_attempts(&self) -> u64 {
        self.attempts
    }

    /// Times the device came back after being lost or failing to open.
    pub fn reconnects(&self) -> u64 {
        self.reconnects
    }

    /// Why the device is missing: the last open error, or "device lost".
    pub fn last_error(&self) -> Option<&str> {
        self.last_error.as_deref()
    }
}

impl Reconnecting<Microphone> {
    /// The named (or default) microphone, retried every second.
    pub fn microphone(name: Option<String>) -> Self {
        Self::new(
            move || Microphone::open(name.as_deref()),
            Duration::from_secs(1),
        )
    }
}

impl Reconnecting<Speaker> {
    /// The named (or default) speaker, retried every second.
    pub fn speaker(name: Option<String>) -> Self {
        Self::new(
            move || Speaker::open(name.as_deref()),
            Duration::from_secs(1),
        )
    }
}

// ---------------------------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn sine(rate: u32, freq: f64, amp: f64, n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (amp * (2.0 * PI * freq * i as f64 / f64::from(rate)).sin()) as f32)
            .collect()
    }

    #[test]
    fn capture_downmixes_stereo_i16_to_mono_f32() {
        let (mut prod, mut cons) = RingBuffer::new(16);
        let shared = StreamShared::default();
        let mut meter = MeterWindow::new(1000);
        // (L, R) frames: full-scale negative + zero, equal halves, opposite signs.
        let data: [i16; 6] = [-32768, 0, 16384, 16384, 8192, -8192];
        capture_callback(&data, 2, &mut prod, &mut meter, &shared);
        let got: Vec<f32> = std::iter::from_fn(|| cons.pop().ok()).collect();
        assert_eq!(got, vec![-0.5, 0.5, 0.0]);
        assert_eq!(shared.frames.load(Ordering::Relaxed), 3);
        assert_eq!(shared.short_frames.load(Ordering::Relaxed), 0);
    }

    #[test]
    fn capture_converts_u16_and_f32_mono() {
        let (mut prod, mut cons) = RingBuffer::new(16);
        let shared = StreamShared::default();
        let mut meter = MeterWindow::new(1000);
        capture_callback(&[32768u16, 49152, 0], 1, &mut prod, &mut meter, &shared);
        capture_callback(&[0.25f32], 1, &mut prod, &mut meter, &shared);
        let got: Vec<f32> = std::iter::from_fn(|| cons.pop().ok()).collect();
        assert_eq!(got, vec![0.0, 0.5, -1.0, 0.25]);
    }

    #[test]
    fn capture_ring_full_counts_drops() {
        let (mut prod, cons) = RingBuffer::new(4);
        let shared = StreamShared::default();
        let mut meter = MeterWindow::new(1000);
        let data = [0.1f32; 10];
        capture_callback(&data, 1, &mut prod, &mut meter, &shared);
        assert_eq!(shared.short_frames.load(Ordering::Relaxed), 6);
        capture_callback(&data, 1, &mut prod, &mut meter, &shared);
        assert_eq!(shared.short_frames.load(Ordering::Relaxed), 16);
        assert_eq!(cons.slots(), 4);
        assert_eq!(shared.frames.load(Ordering::Relaxed), 20);
    }

    #[test]
    fn level_meter_reads_minus_3_dbfs_for_full_scale_sine() {
        let (mut prod, _cons) = RingBuffer::new(48_000);
        let shared = StreamShared::default();
        assert_eq!(shared.level_db(), LEVEL_FLOOR_DB);
        let mut meter = MeterWindow::new(2400);
        // 1 kHz at 48 kHz: a 50-ms window holds 50 whole periods.
        let x = sine(48_000, 1000.0, 1.0, 4800);
        capture_callback(&x, 1, &mut prod, &mut meter, &shared);
        let db = shared.level_db();
        assert!((db - -3.01).abs() < 0.05, "level {db}");
        // -20 dBFS sine in stereo i16 reads -23 dBFS.
        let x: Vec<i16> = sine(48_000, 1000.0, 0.1 * 32767.0, 2400)
            .iter()
            .flat_map(|&s| [s as i16, s as i16])
            .collect();
        capture_callback(&x, 2, &mut prod, &mut meter, &shared);
        let db = shared.level_db();
        assert!((db - -23.01).abs() < 0.05, "level {db}");
        capture_callback(&[0.0f32; 2400], 1, &mut prod, &mut meter, &shared);
        assert_eq!(shared.level_db(), LEVEL_FLOOR_DB);
    }

    #[test]
    fn playback_fans_out_and_fills_reference() {
        let (mut prod, mut cons) = RingBuffer::new(16);
        let (mut played_prod, mut played) = RingBuffer::new(16);
        let shared = StreamShared::default();
        for x in [0.5f32, -0.5, 0.25] {
            prod.push(x).expect("room");
        }
        let mut out = [7i16; 6];
        playback_callback(&mut out, 2, &mut cons, &mut played_prod, &shared);
        assert_eq!(out, [16384, 16384, -16384, -16384, 8192, 8192]);
        let reference: Vec<f32> = std::iter::from_fn(|| played.pop().ok()).collect();
        assert_eq!(reference, vec![0.5, -0.5, 0.25]);
        assert_eq!(shared.underruns.load(Ordering::Relaxed), 0);
        assert_eq!(shared.frames.load(Ordering::Relaxed), 3);
    }

    #[test]
    fn playback_ring_empty_plays_silence_and_counts_underrun() {
        let (mut prod, mut cons) = RingBuffer::new(16);
        let (mut played_prod, mut played) = RingBuffer::new(16);
        let shared = StreamShared::default();
        prod.push(1.0f32).expect("room");
        let mut out = [1234u16; 4]; // 2 stereo frames, 1 sample queued
        playback_callback(&mut out, 2, &mut cons, &mut played_prod, &shared);
        assert_eq!(out, [65535, 65535, 32768, 32768]);
        assert_eq!(shared.underruns.load(Ordering::Relaxed), 1);
        assert_eq!(shared.short_frames.load(Ordering::Relaxed), 1);
        let mut out = [9.0f32; 3];
        playback_callback(&mut out, 1, &mut cons, &mut played_prod, &shared);
        assert_eq!(out, [0.0; 3]);
        assert_eq!(shared.underruns.load(Ordering::Relaxed), 2);
        assert_eq!(shared.short_frames.load(Ordering::Relaxed), 4);
        // The reference keeps the silence, so it stays aligned with the loudspeaker.
        let reference: Vec<f32> = std::iter::from_fn(|| played.pop().ok()).collect();
        assert_eq!(reference.len(), 5);
        assert!((reference[0] - 1.0).abs() < 1e-4);
        assert!(reference[1..].iter().all(|&x| x.abs() < 1e-4));
    }

    #[test]
    fn playback_clock_advances_by_frames_played() {
        let (mut prod, mut cons) = RingBuffer::new(4096);
        let (mut played_prod, _played) = RingBuffer::new(8);
        let shared = StreamShared::default();
        let x = vec![0.1f32; 1000];
        let (done, _) = prod.push_partial_slice(&x);
        assert_eq!(done.len(), 1000);
        let mut out = vec![0.0f32; 512 * 2];
        for _ in 0..3 {
            playback_callback(&mut out, 2, &mut cons, &mut played_prod, &shared);
        }
        // 3 × 512 frames played (488 of them silence); the small reference ring overflowed.
        assert_eq!(shared.frames.load(Ordering::Relaxed), 1536);
        assert_eq!(shared.short_frames.load(Ordering::Relaxed), 536);
        assert_eq!(shared.underruns.load(Ordering::Relaxed), 2);
        assert_eq!(shared.reference_dropped.load(Ordering::Relaxed), 1536 - 8);
    }

    #[test]
    fn error_callback_marks_dead_only_when_device_gone() {
        let shared = StreamShared::default();
        let dog = Watchdog::new();
        shared.on_error(cpal::ErrorKind::Xrun);
        assert!(dog.alive(&shared));
        assert_eq!(shared.xruns.load(Ordering::Relaxed), 1);
        assert_eq!(
            error_text(shared.last_error.load(Ordering::Relaxed)),
            Some("buffer overrun/underrun")
        );
        shared.on_error(cpal::ErrorKind::DeviceNotAvailable);
        assert!(!dog.alive(&shared));
    }

    #[test]
    fn watchdog_notices_a_stalled_callback() {
        let shared = StreamShared::default();
        let dog = Watchdog::new();
        assert!(dog.alive(&shared));
        dog.last
            .set((0, Instant::now() - STALL_TIMEOUT - Duration::from_millis(1)));
        assert!(!dog.alive(&shared));
        shared.frames.fetch_add(1, Ordering::Relaxed);
        assert!(dog.alive(&shared));
    }

    #[test]
    fn config_prefers_48k_f32_and_mono_input_stereo_output() {
        use cpal::SupportedBufferSize::Unknown;
        let r = |ch, lo, hi, f| SupportedStreamConfigRange::new(ch, lo, hi, Unknown, f);
        let ranges = [
            r(2, 44_100, 44_100, SampleFormat::F32),
            r(2, 8_000, 96_000, SampleFormat::I16),
            r(1, 8_000, 96_000, SampleFormat::I16),
            r(2, 48_000, 48_000, SampleFormat::F32),
            r(1, 48_000, 48_000, SampleFormat::F32),
            r(2, 48_000, 48_000, SampleFormat::I24),
        ];
        let c = choose_config(&ranges, Direction::Input).expect("a config");
        assert_eq!(
            (c.sample_rate(), c.channels(), c.sample_format()),
            (48_000, 1, SampleFormat::F32)
        );
        let c = choose_config(&ranges, Direction::Output).expect("a config");
        assert_eq!(
            (c.sample_rate(), c.channels(), c.sample_format()),
            (48_000, 2, SampleFormat::F32)
        );
        // No 48 kHz anywhere: 44.1 kHz; only 8..16 kHz: the nearest, 16 kHz.
        let c = choose_config(&ranges[..1], Direction::Input).expect("a config");
        assert_eq!(c.sample_rate(), 44_100);
        let c = choose_config(&[r(1, 8_000, 16_000, SampleFormat::U8)], Direction::Input)
            .expect("a config");
        assert_eq!(
            (c.sample_rate(), c.sample_format()),
            (16_000, SampleFormat::U8)
        );
        // Only formats this module doesn't build: none.
        assert!(choose_config(&ranges[5..], Direction::Input).is_none());
        assert!(choose_config(&[], Direction::Output).is_none());
    }

    /// Frequency by least squares over a few candidates, amplitude by RMS.
    fn measure(x: &[f32], rate: f64) -> (f64, f64) {
        let rms = (x.iter().map(|&s| f64::from(s).powi(2)).sum::<f64>() / x.len() as f64).sqrt();
        let power = |f: f64| {
            let (mut c, mut s) = (0.0, 0.0);
            for (i, &v) in x.iter().enumerate() {
                let ph = 2.0 * PI * f * i as f64 / rate;
                c += f64::from(v) * ph.cos();
                s += f64::from(v) * ph.sin();
            }
            c * c + s * s
        };
        let mut best = (0.0, 0.0);
        let mut f = 990.0;
        while f <= 1010.0 {
            let p = power(f);
            if p > best.1 {
                best = (f, p);
            }
            f += 0.5;
        }
        (best.0, rms * std::f64::consts::SQRT_2)
    }

    #[test]
    fn resampler_44k1_to_48k_keeps_1khz_sine() {
        let x = sine(44_100, 1000.0, 0.8, 44_100);
        let mut r = Resampler::new(44_100, 48_000);
        let mut y = Vec::new();
        // Irregular block sizes, as a callback would deliver them.
        let mut i = 0;
        for n in [1usize, 7, 441, 512, 3, 1000].iter().cycle() {
            if i >= x.len() {
                break;
            }
            let end = (i + n).min(x.len());
            r.process(&x[i..end], &mut y);
            i = end;
        }
        // Length matches the ratio, less the filter's look-ahead.
        let expect = 48_000 - (HALF as f64 * 48_000.0 / 44_100.0) as usize;
        assert!(y.len().abs_diff(expect) <= 2, "{} vs {expect}", y.len());
        let (f, amp) = measure(&y[1000..], 48_000.0);
        assert!((f - 1000.0).abs() <= 0.5, "frequency {f}");
        assert!((amp - 0.8).abs() < 0.008, "amplitude {amp}");
        // Same block-by-block as all at once.
        let mut whole = Vec::new();
        Resampler::new(44_100, 48_000).process(&x, &mut whole);
        assert_eq!(whole.len(), y.len());
        let err = whole
            .iter()
            .zip(&y)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(err < 1e-6, "streaming differs by {err}");
    }

    #[test]
    fn resampler_48k_to_44k1_and_back_keeps_sine() {
        let x = sine(48_000, 1000.0, 0.5, 48_000);
        let mut down = Resampler::new(48_000, 44_100);
        let mut up = Resampler::new(44_100, 48_000);
        let (mut mid, mut y) = (Vec::new(), Vec::new());
        for block in x.chunks(960) {
            let start = mid.len();
            down.process(block, &mut mid);
            up.process(&mid[start..], &mut y);
        }
        let (f, amp) = measure(&mid[1000..], 44_100.0);
        assert!(
            (f - 1000.0).abs() <= 0.5 && (amp - 0.5).abs() < 0.005,
            "{f} {amp}"
        );
        let (f, amp) = measure(&y[1000..], 48_000.0);
        assert!(
            (f - 1000.0).abs() <= 0.5 && (amp - 0.5).abs() < 0.01,
            "{f} {amp}"
        );
        // An awkward ratio (no tabulated phases) still runs at the right ratio.
        let mut odd = Resampler::new(47_999, 48_000);
        assert!(odd.table.is_none());
        let mut z = Vec::new();
        odd.process(&x[..4800], &mut z);
        assert!(z.len().abs_diff(4800 - HALF) <= 2);
    }

    struct Fake {
        alive: Arc<AtomicBool>,
    }

    impl Liveness for Fake {
        fn is_alive(&self) -> bool {
            self.alive.load(Ordering::Relaxed)
        }
    }

    #[test]
    fn reconnect_retries_at_interval_and_stops_when_open_succeeds() {
        let alive = Arc::new(AtomicBool::new(true));
        let calls = Arc::new(AtomicU64::new(0));
        let present = Arc::new(AtomicBool::new(false));
        let (a, c, p) = (alive.clone(), calls.clone(), present.clone());
        let mut dev = Reconnecting::new(
            move || {
                c.fetch_add(1, Ordering::Relaxed);
                if p.load(Ordering::Relaxed) {
                    a.store(true, Ordering::Relaxed);
                    Ok(Fake { alive: a.clone() })
                } else {
                    Err(anyhow!("no microphone"))
                }
            },
            Duration::from_secs(1),
        );
        let calls_now = || calls.load(Ordering::Relaxed);
        // First poll tries at once; then only once per second.
        assert!(dev.poll(0).is_none());
        assert_eq!(calls_now(), 1);
        assert_eq!(dev.last_error(), Some("no microphone"));
        for t in (0..1_000_000).step_by(20_000) {
            assert!(dev.poll(t).is_none());
        }
        assert_eq!(calls_now(), 1);
        assert!(dev.poll(1_000_000).is_none());
        assert_eq!(calls_now(), 2);
        assert_eq!(dev.failed_attempts(), 2);
        // The device comes back: picked up at the next try, then no more opens.
        present.store(true, Ordering::Relaxed);
        assert!(dev.poll(1_500_000).is_none());
        assert!(dev.poll(2_000_000).is_some());
        assert_eq!(calls_now(), 3);
        assert_eq!(dev.reconnects(), 1);
        assert_eq!(dev.last_error(), None);
        for t in (2_000_000..10_000_000).step_by(20_000) {
            assert!(dev.poll(t).is_some());
        }
        assert_eq!(calls_now(), 3);
        // Unplugged mid-call: dropped at once, retried a second later.
        alive.store(false, Ordering::Relaxed);
        present.store(false, Ordering::Relaxed);
        assert!(dev.poll(10_000_000).is_none());
        assert_eq!(dev.last_error(), Some("device lost"));
        assert!(!dev.is_connected());
        assert!(dev.poll(10_500_000).is_none());
        assert_eq!(calls_now(), 3);
        present.store(true, Ordering::Relaxed);
        assert!(dev.poll(11_000_000).is_some());
        assert_eq!(calls_now(), 4);
        assert_eq!(dev.reconnects(), 2);
    }

    #[test]
    fn first_open_success_is_not_a_reconnect() {
        let mut dev = Reconnecting::new(
            || {
                Ok(Fake {
                    alive: Arc::new(AtomicBool::new(true)),
                })
            },
            Duration::from_secs(1),
        );
        assert!(dev.poll(5).is_some());
        assert_eq!(dev.reconnects(), 0);
        assert_eq!(dev.failed_attempts(), 0);
    }

    /// Real devices: must not panic whatever the machine has; with no sound card the opens
    /// fail with a one-line error.
    #[test]
    fn real_devices_open_or_fail_cleanly() {
        let list = list_devices();
        eprintln!("devices: {list:?}");
        match Microphone::open(None) {
            Ok(m) => eprintln!("microphone: {:?}", m.info()),
            Err(e) => {
                eprintln!("microphone error: {e}");
                assert!(!e.to_string().contains('\n'));
            }
        }
        match Speaker::open(None) {
            Ok(s) => eprintln!("speaker: {:?}", s.info()),
            Err(e) => {
                eprintln!("speaker error: {e}");
                assert!(!e.to_string().contains('\n'));
            }
        }
        match Microphone::open(Some("no such device 1234")) {
            Ok(_) => panic!("opened a device that doesn't exist"),
            Err(e) => eprintln!("missing device: {e}"),
        }
        let mut r = Reconnecting::microphone(Some("no such device 1234".into()));
        assert!(r.poll(0).is_none());
        assert!(r.last_error().is_some());
    }

    /// A real stream on ALSA's `null` PCM (no sound card needed where alsa-lib's config is
    /// installed): the callbacks run, the clock advances, the capture side delivers frames.
    #[test]
    #[ignore = "needs alsa-lib's `null` PCM; run with --ignored"]
    fn null_device_streams() {
        let mut mic = Microphone::open(Some("null")).expect("null capture");
        let mut spk = Speaker::open(Some("null")).expect("null playback");
        eprintln!("mic {:?}\nspeaker {:?}", mic.info(), spk.info());
        let tone = sine(RATE, 1000.0, 0.5, RATE as usize);
        let mut written = 0;
        let mut frames = 0;
        let mut frame = [0.0f32; FRAME];
        let mut reference = vec![0.0f32; FRAME];
        let mut taken = 0;
        let start = Instant::now();
        while start.elapsed() < Duration::from_millis(600) {
            written += spk.write(&tone[written % tone.len()..]);
            while mic.read_frame(&mut frame) {
                frames += 1;
            }
            taken += spk.take_played(&mut reference);
            std::thread::sleep(Duration::from_millis(10));
        }
        eprintln!(
            "written {written} played {} queued {:.1} ms, underruns {}, frames {frames}, \
             reference {taken}, level {:.1} dBFS",
            spk.played_samples(),
            spk.queued_ms(),
            spk.underruns(),
            mic.level()
        );
        assert!(mic.is_alive() && spk.is_alive());
        assert!(spk.played_samples() > 0);
        assert!(frames > 0);
        assert!(taken > 0);
    }
}
