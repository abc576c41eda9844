//! Acoustic echo cancellation for the capture path: on laptop speakers the far talker's voice
//! comes back through the microphone, and without this they hear themselves a few hundred
//! milliseconds late.
//!
//! The linear canceller is a partitioned-block frequency-domain adaptive filter (MDF, Soo & Pang
//! 1990) modelled on Speex's `mdf.c`: overlap-save blocks of half a 20-ms frame, one complex tap
//! per bin and partition, a normalised (per-bin) step size. Near-end speech would pull such a
//! filter off the echo path, so the step is Speex's "optimal" one — the share of the error that
//! is still echo, from a running regression of residual power on echo-estimate power — and there
//! are two filters: an adapting background one and the foreground one whose echo estimate is
//! used, replaced only when the background one is reliably better (and restored from it when the
//! background one goes bad). A light post-filter then attenuates the bins in which the residual
//! is mostly the leak of the estimated echo; it works on 50%-overlapped windows, which is why the
//! output lags the microphone by [`EchoCanceller::latency`] samples.
//!
//! Self-contained (only `std` and `realfft`) so that it can be built and tested on its own.

use std::sync::Arc;

use realfft::num_complex::Complex;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};

type C32 = Complex<f32>;

/// The adaptation constants below are Speex's, which are tuned for 16-bit sample values.
const SCALE: f32 = 32768.0;
/// Inputs beyond this (in full-scale units) are clipped: a runaway sample should not make the
/// energies overflow.
const CLIP: f32 = 4.0;
/// Below this leak the regression is noise: about 33 dB is the best a real room allows anyway.
const MIN_LEAK: f32 = 0.005;
const VAR1_UPDATE: f32 = 0.5;
const VAR2_UPDATE: f32 = 0.25;
const VAR_BACKTRACK: f32 = 4.0;
/// Post-filter: the deepest cut in a bin (-18 dB), so near speech under echo is thinned, not
/// removed.
const PF_MIN_GAIN: f32 = 0.125;
/// Post-filter over-subtraction: the leak estimate is a broadband average.
const PF_OVER: f32 = 1.5;

/// What the canceller has been doing, for logs and the measurement CLI.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EchoStats {
    /// Running echo return loss enhancement (mic power / output power while only the far end
    /// talks), dB; 0 until the far end has talked.
    pub erle_db: f32,
    /// The estimated fraction of the echo estimate's power still left in the linear output.
    pub leak: f32,
    /// Whether the filter has left its start-up (fixed step) phase.
    pub converged: bool,
    pub frames: u64,
    /// Frames in which the loudspeaker played something.
    pub far_active_frames: u64,
    /// Far-active frames in which the error was well above the residual echo expected: the near
    /// end talking (over the far end).
    pub double_talk_frames: u64,
    /// Times the foreground filter took the background one's coefficients.
    pub foreground_updates: u64,
    /// Times the filter was thrown away (non-finite or absurd energies).
    pub resets: u64,
    /// Frames that contained NaN or infinite samples (replaced by zeros).
    pub bad_input_frames: u64,
}

/// A real FFT pair of one size with its buffers, so that nothing is allocated per block.
struct Fft {
    fwd: Arc<dyn RealToComplex<f32>>,
    inv: Arc<dyn ComplexToReal<f32>>,
    /// Time-domain input of `forward` (clobbered by it) and output of `inverse`.
    time: Vec<f32>,
    scratch_f: Vec<C32>,
    scratch_i: Vec<C32>,
    scale: f32,
}

impl Fft {
    fn new(planner: &mut RealFftPlanner<f32>, n: usize) -> Self {
        let fwd = planner.plan_fft_forward(n);
        let inv = planner.plan_fft_inverse(n);
        Self {
            time: fwd.make_input_vec(),
            scratch_f: fwd.make_scratch_vec(),
            scratch_i: inv.make_scratch_vec(),
            fwd,
            inv,
            scale: 1.0 / n as f32,
        }
    }

    /// Spectrum of `self.time`, scaled by 1/n as Speex's is (so inverse(forward) is identity).
    fn forward(&mut self, out: &mut [C32]) {
        // Lengths are fixed at construction, so this cannot fail.
        let _ = self
            .fwd
            .process_with_scratch(&mut self.time, out, &mut self.scratch_f);
        for c in out.iter_mut() {
            *c *= self.scale;
        }
    }

    /// Unscaled inverse of `spec` (clobbered) into `self.time`.
    fn inverse(&mut self, spec: &mut [C32]) {
        let last = spec.len() - 1;
        spec[0].im = 0.0;
        spec[last].im = 0.0;
        let _ = self
            .inv
            .process_with_scratch(spec, &mut self.time, &mut self.scratch_i);
    }
}

/// Residual echo suppressor on 50%-overlapped sqrt-Hann windows (perfect reconstruction when
/// every gain is 1).
struct PostFilter {
    hop: usize,
    fft: Fft,
    win: Vec<f32>,
    e_hist: Vec<f32>,
    y_hist: Vec<f32>,
    es: Vec<C32>,
    ys: Vec<C32>,
    pe: Vec<f32>,
    pr: Vec<f32>,
    gain: Vec<f32>,
    ola: Vec<f32>,
}

impl PostFilter {
    fn new(planner: &mut RealFftPlanner<f32>, hop: usize) -> Self {
        let n = 2 * hop;
        let bins = hop + 1;
        Self {
            hop,
            fft: Fft::new(planner, n),
            win: (0..n)
                .map(|i| (std::f32::consts::PI * i as f32 / n as f32).sin())
                .collect(),
            e_hist: vec![0.0; n],
            y_hist: vec![0.0; n],
            es: vec![C32::default(); bins],
            ys: vec![C32::default(); bins],
            pe: vec![0.0; bins],
            pr: vec![0.0; bins],
            gain: vec![1.0; bins],
            ola: vec![0.0; hop],
        }
    }

    fn reset(&mut self) {
        self.e_hist.fill(0.0);
        self.y_hist.fill(0.0);
        self.pe.fill(0.0);
        self.pr.fill(0.0);
        self.gain.fill(1.0);
        self.ola.fill(0.0);
    }

    /// One hop: `e` is the linear canceller's output, `y` its echo estimate, `leak` the share of
    /// the estimate's power expected to remain in `e`. Writes `hop` samples delayed by `hop`.
    // Several parallel per-bin arrays: indexing reads better than zipping five iterators.
    #[allow(clippy::needless_range_loop)]
    fn run(&mut self, e: &[f32], y: &[f32], leak: f32, out: &mut [f32]) {
        let h = self.hop;
        self.e_hist.copy_within(h.., 0);
        self.e_hist[h..].copy_from_slice(e);
        self.y_hist.copy_within(h.., 0);
        self.y_hist[h..].copy_from_slice(y);
        for i in 0..2 * h {
            self.fft.time[i] = self.e_hist[i] * self.win[i];
        }
        self.fft.forward(&mut self.es);
        for i in 0..2 * h {
            self.fft.time[i] = self.y_hist[i] * self.win[i];
        }
        self.fft.forward(&mut self.ys);
        for b in 0..=h {
            let pe = self.es[b].norm_sqr();
            let pr = leak * self.ys[b].norm_sqr();
            // Fast enough to follow syllables, slow enough to tame musical noise.
            self.pe[b] = 0.5 * self.pe[b] + 0.5 * pe;
            self.pr[b] = 0.5 * self.pr[b] + 0.5 * pr;
            let g = if self.pr[b] > 0.0 {
                (1.0 - PF_OVER * self.pr[b] / (self.pe[b] + 1e-3)).clamp(PF_MIN_GAIN, 1.0)
            } else {
                1.0
            };
            // Open at once (a near-end onset), close gently.
            let g = if g >= self.gain[b] {
                g
            } else {
                0.5 * self.gain[b] + 0.5 * g
            };
            self.gain[b] = g;
            self.es[b] *= g;
        }
        self.fft.inverse(&mut self.es);
        for i in 0..h {
            out[i] = self.ola[i] + self.fft.time[i] * self.win[i];
            self.ola[i] = self.fft.time[h + i] * self.win[h + i];
        }
    }
}

/// Frequency-domain acoustic echo canceller for one mono capture stream.
pub struct EchoCanceller {
    enabled: bool,
    /// Block (overlap-save hop) length; FFTs are twice this.
    n: usize,
    /// Partitions covering the tail.
    m: usize,
    fft: Fft,
    x_prev: Vec<f32>,
    /// Far-end spectra of the last `m` blocks, a ring; `head` is the newest.
    xh: Vec<C32>,
    head: usize,
    /// Background (adapting) and foreground (used) filters, `m` spectra each.
    w: Vec<C32>,
    wf: Vec<C32>,
    spec: Vec<C32>,
    e_spec: Vec<C32>,
    d: Vec<f32>,
    x: Vec<f32>,
    y_fg: Vec<f32>,
    y_bg: Vec<f32>,
    e_bg: Vec<f32>,
    echo: Vec<f32>,
    lin: Vec<f32>,
    pf_out: Vec<f32>,
    power: Vec<f32>,
    power_1: Vec<f32>,
    eh: Vec<f32>,
    yh: Vec<f32>,
    prop: Vec<f32>,
    prop_init: Vec<f32>,
    window: Vec<f32>,
    pey: f32,
    pyy: f32,
    leak: f32,
    sum_adapt: f32,
    adapted: bool,
    davg1: f32,
    davg2: f32,
    dvar1: f32,
    dvar2: f32,
    spec_average: f32,
    beta0: f32,
    beta_max: f32,
    ss: f32,
    pf: PostFilter,
    mic_pow: f64,
    out_pow: f64,
    stats: EchoStats,
}

impl EchoCanceller {
    /// `frame`: the samples handed to each `process` call (other lengths work, see `process`).
    /// tail_ms: the echo path length covered (loudspeaker-to-mic delay plus the room's
    /// reverberation that matters; 200–300 ms for a room).
    pub fn new(sample_rate: u32, frame: usize, tail_ms: u32) -> Self {
        let sample_rate = sample_rate.max(8000);
        // Half a 20-ms frame: twice the adaptation rate of whole frames at the same cost.
        let mut n = frame.max(16);
        while n > 512 && n.is_multiple_of(2) {
            n /= 2;
        }
        let tail = (sample_rate as usize * tail_ms.max(1) as usize / 1000).max(n);
        let m = tail.div_ceil(n);
        let k = n + 1;
        let nn = 2 * n;
        let mut planner = RealFftPlanner::<f32>::new();
        let fft = Fft::new(&mut planner, nn);
        let hop = if n.is_multiple_of(2) { n / 2 } else { n };
        let pf = PostFilter::new(&mut planner, hop);

        let decay = (-2.4 / m as f32).exp();
        let mut prop_init = vec![0.0f32; m];
        prop_init[0] = 0.7;
        for j in 1..m {
            prop_init[j] = prop_init[j - 1] * decay;
        }
        let sum: f32 = prop_init.iter().sum();
        for p in prop_init.iter_mut() {
            *p = 0.8 * *p / sum;
        }
        let block_s = n as f32 / sample_rate as f32;
        let mut s = Self {
            enabled: true,
            n,
            m,
            fft,
            x_prev: vec![0.0; n],
            xh: vec![C32::default(); m * k],
            head: 0,
            w: vec![C32::default(); m * k],
            wf: vec![C32::default(); m * k],
            spec: vec![C32::default(); k],
            e_spec: vec![C32::default(); k],
            d: vec![0.0; n],
            x: vec![0.0; n],
            y_fg: vec![0.0; n],
            y_bg: vec![0.0; n],
            e_bg: vec![0.0; n],
            echo: vec![0.0; n],
            lin: vec![0.0; n],
            pf_out: vec![0.0; n],
            power: vec![0.0; k],
            power_1: vec![1.0; k],
            eh: vec![0.0; k],
            yh: vec![0.0; k],
            prop: prop_init.clone(),
            prop_init,
            window: (0..nn)
                .map(|i| 0.5 - 0.5 * (2.0 * std::f32::consts::PI * i as f32 / nn as f32).cos())
                .collect(),
            pey: 1.0,
            pyy: 1.0,
            leak: 0.0,
            sum_adapt: 0.0,
            adapted: false,
            davg1: 0.0,
            davg2: 0.0,
            dvar1: 0.0,
            dvar2: 0.0,
            spec_average: block_s,
            beta0: 2.0 * block_s,
            beta_max: 0.5 * block_s,
            ss: 0.35 / m as f32,
            pf,
            mic_pow: 0.0,
            out_pow: 0.0,
            stats: EchoStats::default(),
        };
        s.reset_filter();
        s
    }

    /// How many samples the output lags the microphone (the post-filter's overlap).
    pub fn latency(&self) -> usize {
        self.pf.hop
    }

    /// The echo path length actually covered, in samples.
    pub fn tail_samples(&self) -> usize {
        self.n * self.m
    }

    /// Off: the microphone passes through untouched (and without the post-filter's lag).
    pub fn set_enabled(&mut self, on: bool) {
        if on && !self.enabled {
            self.pf.reset();
        }
        self.enabled = on;
    }

    pub fn enabled(&self) -> bool {
        self.enabled
    }

    pub fn stats(&self) -> EchoStats {
        self.stats
    }

    /// Forget the echo path (e.g. the output device changed).
    pub fn reset(&mut self) {
        self.reset_filter();
        self.x_prev.fill(0.0);
        self.xh.fill(C32::default());
        self.pf.reset();
        self.mic_pow = 0.0;
        self.out_pow = 0.0;
    }

    fn reset_filter(&mut self) {
        self.w.fill(C32::default());
        self.wf.fill(C32::default());
        self.power.fill(0.0);
        self.power_1.fill(1.0);
        self.eh.fill(0.0);
        self.yh.fill(0.0);
        self.prop.copy_from_slice(&self.prop_init);
        self.pey = 1.0;
        self.pyy = 1.0;
        self.leak = 0.0;
        self.sum_adapt = 0.0;
        self.adapted = false;
        self.davg1 = 0.0;
        self.davg2 = 0.0;
        self.dvar1 = 0.0;
        self.dvar2 = 0.0;
    }

    /// One frame: `mic` (near speech + echo) and `far` (what the loudspeaker played for the same
    /// time span, sample-aligned as well as the audio stack allows; the filter absorbs any
    /// constant offset up to the tail length), returns the cleaned frame in `out`, `latency()`
    /// samples late.
    ///
    /// Lengths should equal the `frame` given to `new`. Otherwise only the shortest of the three
    /// counts; whole blocks of it are cancelled, a remainder is passed through as is (not seen
    /// by the filter, which then has to re-align), and `out` beyond it is zeroed. NaN or infinite
    /// samples count as silence. Never allocates.
    pub fn process(&mut self, mic: &[f32], far: &[f32], out: &mut [f32]) {
        let len = mic.len().min(far.len()).min(out.len());
        if !self.enabled {
            out[..len].copy_from_slice(&mic[..len]);
            out[len..].fill(0.0);
            return;
        }
        self.stats.frames += 1;
        if mic[..len].iter().chain(&far[..len]).any(|v| !v.is_finite()) {
            self.stats.bad_input_frames += 1;
        }
        let b = self.n;
        let mut pos = 0;
        let (mut far_active, mut dt) = (false, false);
        while pos + b <= len {
            let (fa, d) = self.block(
                &mic[pos..pos + b],
                &far[pos..pos + b],
                &mut out[pos..pos + b],
            );
            far_active |= fa;
            dt |= d;
            pos += b;
        }
        out[pos..len].copy_from_slice(&mic[pos..len]);
        out[len..].fill(0.0);
        if far_active {
            self.stats.far_active_frames += 1;
        }
        if dt {
            self.stats.double_talk_frames += 1;
        }
        if self.mic_pow > 0.0 && self.out_pow > 0.0 {
            self.stats.erle_db = (10.0 * (self.mic_pow / self.out_pow).log10()) as f32;
        }
        self.stats.leak = self.leak;
        self.stats.converged = self.adapted;
    }

    /// One overlap-save block; returns (far end active, double talk).
    #[allow(clippy::needless_range_loop)]
    fn block(&mut self, mic: &[f32], far: &[f32], out: &mut [f32]) -> (bool, bool) {
        let n = self.n;
        let m = self.m;
        let k = n + 1;
        let nn = 2 * n;
        let clean = |v: f32| {
            if v.is_finite() {
                v.clamp(-CLIP, CLIP) * SCALE
            } else {
                0.0
            }
        };
        for i in 0..n {
            self.d[i] = clean(mic[i]);
            self.x[i] = clean(far[i]);
        }

        // Far end into the spectrum ring.
        self.fft.time[..n].copy_from_slice(&self.x_prev);
        self.fft.time[n..].copy_from_slice(&self.x);
        self.x_prev.copy_from_slice(&self.x);
        self.head = (self.head + m - 1) % m;
        let off = self.head * k;
        self.fft.forward(&mut self.xh[off..off + k]);
        let sxx = energy(&self.x);

        // Foreground and background echo estimates.
        spectral_mul_accum(&self.xh, self.head, &self.wf, m, k, &mut self.spec);
        self.fft.inverse(&mut self.spec);
        self.y_fg.copy_from_slice(&self.fft.time[n..]);
        spectral_mul_accum(&self.xh, self.head, &self.w, m, k, &mut self.spec);
        self.fft.inverse(&mut self.spec);
        self.y_bg.copy_from_slice(&self.fft.time[n..]);

        let mut sff = 0.0f32;
        let mut see = 0.0f32;
        let mut dbf = 10.0f32;
        for i in 0..n {
            let ef = self.d[i] - self.y_fg[i];
            let eb = self.d[i] - self.y_bg[i];
            let dd = self.y_fg[i] - self.y_bg[i];
            sff += ef * ef;
            see += eb * eb;
            dbf += dd * dd;
            self.e_bg[i] = eb;
        }

        let limit = nn as f32 * 1e10;
        if !(sff.is_finite() && see.is_finite() && sxx.is_finite()) || sff > limit || see > limit {
            self.reset_filter();
            self.stats.resets += 1;
            self.lin.copy_from_slice(&self.d);
            self.echo.fill(0.0);
            self.finish(out);
            return (false, false);
        }

        // Two-path logic: take the background filter when it is reliably better, restore it
        // from the foreground one when it is reliably worse (double talk pulled it away).
        let diff = sff - see;
        self.davg1 = 0.6 * self.davg1 + 0.4 * diff;
        self.davg2 = 0.85 * self.davg2 + 0.15 * diff;
        self.dvar1 = 0.36 * self.dvar1 + 0.16 * sff * dbf;
        self.dvar2 = 0.7225 * self.dvar2 + 0.0225 * sff * dbf;
        let update_fg = diff * diff.abs() > sff * dbf
            || self.davg1 * self.davg1.abs() > VAR1_UPDATE * self.dvar1
            || self.davg2 * self.davg2.abs() > VAR2_UPDATE * self.dvar2;
        if update_fg {
            self.davg1 = 0.0;
            self.davg2 = 0.0;
            self.dvar1 = 0.0;
            self.dvar2 = 0.0;
            self.wf.copy_from_slice(&self.w);
            self.stats.foreground_updates += 1;
            for i in 0..n {
                self.echo[i] = self.window[i + n] * self.y_fg[i] + self.window[i] * self.y_bg[i];
            }
        } else {
            self.echo.copy_from_slice(&self.y_fg);
            let reset_bg = -diff * diff.abs() > VAR_BACKTRACK * sff * dbf
                || -self.davg1 * self.davg1.abs() > VAR_BACKTRACK * self.dvar1
                || -self.davg2 * self.davg2.abs() > VAR_BACKTRACK * self.dvar2;
            if reset_bg {
                self.w.copy_from_slice(&self.wf);
                self.y_bg.copy_from_slice(&self.y_fg);
                for i in 0..n {
                    self.e_bg[i] = self.d[i] - self.y_bg[i];
                }
                see = sff;
                self.davg1 = 0.0;
                self.davg2 = 0.0;
                self.dvar1 = 0.0;
                self.dvar2 = 0.0;
            }
        }
        for i in 0..n {
            self.lin[i] = self.d[i] - self.echo[i];
        }

        // Statistics for the step size.
        let mut sey = 0.0f32;
        let mut syy = 0.0f32;
        for i in 0..n {
            sey += self.e_bg[i] * self.y_bg[i];
            syy += self.y_bg[i] * self.y_bg[i];
        }
        let see = see.max(nn as f32 * 100.0);

        self.fft.time[..n].fill(0.0);
        self.fft.time[n..].copy_from_slice(&self.e_bg);
        self.fft.forward(&mut self.e_spec);
        self.fft.time[..n].fill(0.0);
        self.fft.time[n..].copy_from_slice(&self.y_bg);
        self.fft.forward(&mut self.spec);

        let x0 = &self.xh[off..off + k];
        let (mut pey, mut pyy) = (0.0f32, 0.0f32);
        let ss = self.ss;
        let sa = self.spec_average;
        for b in 0..k {
            let rf = self.e_spec[b].norm_sqr();
            let yf = self.spec[b].norm_sqr();
            self.power[b] = (1.0 - ss) * self.power[b] + 1.0 + ss * x0[b].norm_sqr();
            let eh = rf - self.eh[b];
            let yh = yf - self.yh[b];
            pey += eh * yh;
            pyy += yh * yh;
            self.eh[b] = (1.0 - sa) * self.eh[b] + sa * rf;
            self.yh[b] = (1.0 - sa) * self.yh[b] + sa * yf;
        }
        let pyy = pyy.sqrt();
        let pey = if pyy > 0.0 { pey / pyy } else { 0.0 };
        let tmp = (self.beta0 * syy).min(self.beta_max * see);
        let alpha = tmp / see;
        self.pey = (1.0 - alpha) * self.pey + alpha * pey;
        self.pyy = (1.0 - alpha) * self.pyy + alpha * pyy;
        if self.pyy < 1.0 {
            self.pyy = 1.0;
        }
        self.pey = self.pey.clamp(MIN_LEAK * self.pyy, self.pyy);
        self.leak = self.pey / self.pyy;

        // Residual-to-error ratio: how much of the error is still echo.
        let mut tmp = 1e-4 * sxx + 3.0 * self.leak * syy;
        let bound = sey * sey / (1.0 + syy);
        if bound > see {
            tmp = see;
        } else if tmp < bound {
            tmp = bound;
        }
        let rer = tmp.min(0.5 * see) / see;

        let far_active = sxx > nn as f32 * 1000.0;
        if !self.adapted && self.sum_adapt > m as f32 && self.leak > 0.03 {
            self.adapted = true;
        }
        if self.adapted {
            for b in 0..k {
                let e = self.e_spec[b].norm_sqr() + 1.0;
                let r = (self.leak * self.spec[b].norm_sqr()).min(0.5 * e);
                let r = 0.7 * r + 0.3 * rer * e;
                self.power_1[b] = r / (e * (self.power[b] + 10.0));
            }
            adjust_prop(&self.w, m, k, &mut self.prop);
        } else {
            let rate = if far_active {
                0.25 * sxx.min(see) / see
            } else {
                0.0
            };
            for b in 0..k {
                self.power_1[b] = rate / (self.power[b] + 10.0);
            }
            self.sum_adapt += rate;
        }

        // Gradient step for every partition, then the overlap-save constraint (taps beyond the
        // block length would wrap around).
        for j in 0..m {
            let xo = ((self.head + j) % m) * k;
            let wo = j * k;
            let p = self.prop[j];
            for b in 0..k {
                let g = self.xh[xo + b].conj() * self.e_spec[b] * (p * self.power_1[b]);
                self.w[wo + b] += g;
            }
            self.fft.inverse(&mut self.w[wo..wo + k]);
            self.fft.time[n..].fill(0.0);
            self.fft.forward(&mut self.w[wo..wo + k]);
        }

        let residual = self.leak * syy + 1e-4 * sxx;
        let dt = far_active && self.adapted && sff > 8.0 * residual;
        if far_active && !dt {
            let mic = energy(&self.d) as f64;
            let outp = energy(&self.lin) as f64;
            self.mic_pow = 0.98 * self.mic_pow + 0.02 * mic;
            self.out_pow = 0.98 * self.out_pow + 0.02 * outp;
        }
        self.finish(out);
        (far_active, dt)
    }

    /// Post-filter and rescale into `out`.
    fn finish(&mut self, out: &mut [f32]) {
        let h = self.pf.hop;
        let leak2 = (2.0 * self.leak).min(1.0);
        let mut pos = 0;
        while pos + h <= self.n {
            self.pf.run(
                &self.lin[pos..pos + h],
                &self.echo[pos..pos + h],
                leak2,
                &mut self.pf_out[pos..pos + h],
            );
            pos += h;
        }
        for (o, v) in out.iter_mut().zip(&self.pf_out) {
            *o = v / SCALE;
        }
    }
}

fn energy(x: &[f32]) -> f32 {
    x.iter().map(|v| v * v).sum()
}

/// `out = Σ_j W_j · X_j` over the partitions (X_0 the newest block).
fn spectral_mul_accum(xh: &[C32], head: usize, w: &[C32], m: usize, k: usize, out: &mut [C32]) {
    out.fill(C32::default());
    for j in 0..m {
        let xo = ((head + j) % m) * k;
        let wj = &w[j * k..(j + 1) * k];
        let xj = &xh[xo..xo + k];
        for ((o, a), b) in out.iter_mut().zip(wj).zip(xj) {
            *o += a * b;
        }
    }
}

/// Proportionate step share per partition (more where the filter has energy), as Speex does:
/// an exponentially decaying room response converges faster when the early part gets more.
fn adjust_prop(w: &[C32], m: usize, k: usize, prop: &mut [f32]) {
    let mut max_sum = 1.0f32;
    let mut prop_sum = 1.0f32;
    for j in 0..m {
        let tmp: f32 = 1.0
            + w[j * k..(j + 1) * k]
                .iter()
                .map(|c| c.norm_sqr())
                .sum::<f32>();
        prop[j] = tmp.sqrt();
        max_sum = max_sum.max(prop[j]);
    }
    for p in prop.iter_mut() {
        *p += 0.1 * max_sum;
        prop_sum += *p;
    }
    for p in prop.iter_mut() {
        *p = 0.99 * *p / prop_sum;
    }
}

/// Small deterministic RNG (xorshift64*), so simulated rooms are reproducible from a seed.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        let mut r = Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
        r.next_u64();
        r
    }

    fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in [0, 1).
    fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    fn normal(&mut self) -> f32 {
        let u1 = self.uniform().max(1e-7);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f32::consts::PI * u2).cos()
    }
}

/// A simulated laptop-in-a-room echo path, unit energy: the direct path after 2–6 ms, a few early
/// reflections, and a diffuse tail decaying 60 dB over `tail_ms` (RT60 ≈ tail), with about as
/// much energy in the tail as in the direct sound. Same seed, same room.
pub fn room_impulse_response(sample_rate: u32, tail_ms: u32, seed: u64) -> Vec<f32> {
    let sr = sample_rate.max(1) as f32;
    let len = ((sample_rate as u64 * tail_ms.max(1) as u64) / 1000).max(1) as usize;
    let mut rng = Rng::new(seed);
    let mut h = vec![0.0f32; len];
    let delay = (((2.0 + 4.0 * rng.uniform()) * 1e-3 * sr) as usize).min(len - 1);
    h[delay] = 1.0;
    for _ in 0..6 {
        let t = delay + ((1.0 + 14.0 * rng.uniform()) * 1e-3 * sr) as usize;
        let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
        let a = 0.1 + 0.4 * rng.uniform();
        if t < len {
            h[t] += sign * a;
        }
    }
    let tau = (len - delay) as f32 / 6.91;
    let onset = 1e-3 * sr;
    for (i, v) in h.iter_mut().enumerate().skip(delay + 1) {
        let t = (i - delay) as f32;
        *v += 0.05 * rng.normal() * (-t / tau).exp() * (t / onset).min(1.0);
    }
    let e = energy(&h).sqrt();
    if e > 0.0 {
        for v in h.iter_mut() {
            *v /= e;
        }
    }
    h
}

/// Full linear convolution (`x.len() + h.len() - 1` samples), by FFT overlap-add.
pub fn convolve(x: &[f32], h: &[f32]) -> Vec<f32> {
    if x.is_empty() || h.is_empty() {
        return Vec::new();
    }
    let out_len = x.len() + h.len() - 1;
    let nfft = (2 * h.len()).next_power_of_two().max(64);
    let hop = nfft - h.len() + 1;
    let mut planner = RealFftPlanner::<f32>::new();
    let mut fft = Fft::new(&mut planner, nfft);
    let mut hs = vec![C32::default(); nfft / 2 + 1];
    let mut xs = hs.clone();
    fft.time.fill(0.0);
    fft.time[..h.len()].copy_from_slice(h);
    fft.forward(&mut hs);
    let mut y = vec![0.0f32; out_len];
    let mut pos = 0;
    while pos < x.len() {
        let end = (pos + hop).min(x.len());
        fft.time.fill(0.0);
        fft.time[..end - pos].copy_from_slice(&x[pos..end]);
        fft.forward(&mut xs);
        for (a, b) in xs.iter_mut().zip(&hs) {
            // forward() scaled both by 1/n; the inverse is unscaled.
            *a *= b * nfft as f32;
        }
        fft.inverse(&mut xs);
        for (o, v) in y[pos..].iter_mut().zip(&fft.time) {
            *o += v;
        }
        pos += hop;
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    const SR: u32 = 48_000;
    const FRAME: usize = 960;

    /// Voiced "syllables" (harmonics of a gliding pitch through random vowel formants) with
    /// some unvoiced ones and pauses; rms 0.1.
    fn speech_like(seed: u64, secs: f32, f0_base: f32) -> Vec<f32> {
        let sr = SR as f32;
        let n = (secs * sr) as usize;
        let mut rng = Rng::new(seed);
        let mut out = vec![0.0f32; n];
        let mut t = 0usize;
        let mut amps = [0.0f32; 48];
        while t < n {
            let dur = ((0.12 + 0.2 * rng.uniform()) * sr) as usize;
            let gap = if rng.uniform() < 0.25 {
                0.1 + 0.3 * rng.uniform()
            } else {
                0.02 + 0.05 * rng.uniform()
            };
            let gap = (gap * sr) as usize;
            let f0a = f0_base * (0.8 + 0.4 * rng.uniform());
            let f0b = f0_base * (0.8 + 0.4 * rng.uniform());
            let formants = [
                (300.0 + 500.0 * rng.uniform(), 80.0, 1.0),
                (900.0 + 1400.0 * rng.uniform(), 120.0, 0.6),
                (2300.0 + 800.0 * rng.uniform(), 150.0, 0.3),
            ];
            let f0m = 0.5 * (f0a + f0b);
            for (h, a) in amps.iter_mut().enumerate() {
                let f = (h + 1) as f32 * f0m;
                let mut v = 0.05;
                for (fc, bw, g) in formants {
                    v += g * (-0.5 * ((f - fc) / bw).powi(2)).exp();
                }
                *a = if f < 5000.0 {
                    v / ((h + 1) as f32).sqrt()
                } else {
                    0.0
                };
            }
            let voiced = rng.uniform() < 0.85;
            let amp = 0.5 + 0.5 * rng.uniform();
            let mut ph = 0.0f32;
            let (mut prev, mut prev2) = (0.0f32, 0.0f32);
            for i in 0..dur {
                let idx = t + i;
                if idx >= n {
                    break;
                }
                let s = i as f32 / dur as f32;
                let env = (std::f32::consts::PI * s).sin();
                let f0 = f0a + (f0b - f0a) * s;
                ph += 2.0 * std::f32::consts::PI * f0 / sr;
                if ph > 2.0 * std::f32::consts::PI {
                    ph -= 2.0 * std::f32::consts::PI;
                }
                let noise = rng.normal();
                let v = if voiced {
                    let mut v = 0.0;
                    for (h, a) in amps.iter().enumerate() {
                        if *a > 0.0 {
                            v += a * ((h + 1) as f32 * ph).sin();
                        }
                    }
                    v + 0.03 * noise
                } else {
                    // A fricative: noise band-passed around 12 kHz (|sin w|), well below vowels.
                    0.2 * (noise - prev2)
                };
                prev2 = prev;
                prev = noise;
                out[idx] = amp * env * v;
            }
            t += dur + gap;
        }
        let rms = (energy(&out) / n as f32).sqrt();
        for v in out.iter_mut() {
            *v *= 0.1 / rms;
        }
        out
    }

    fn echo_of(far: &[f32], ir: &[f32], rms: f32) -> Vec<f32> {
        let mut e = convolve(far, ir);
        e.truncate(far.len());
        let r = (energy(&e) / e.len() as f32).sqrt();
        for v in e.iter_mut() {
            *v *= rms / r;
        }
        e
    }

    /// Runs the canceller over whole signals; returns the output shifted back by its latency,
    /// so `out[i]` lines up with `mic[i]`.
    fn run(aec: &mut EchoCanceller, mic: &[f32], far: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; mic.len()];
        for (o, (m, f)) in out
            .chunks_exact_mut(FRAME)
            .zip(mic.chunks_exact(FRAME).zip(far.chunks_exact(FRAME)))
        {
            aec.process(m, f, o);
        }
        let lat = aec.latency();
        out.drain(..lat);
        out.resize(mic.len(), 0.0);
        out
    }

    fn db_ratio(num: &[f32], den: &[f32]) -> f32 {
        10.0 * (energy(num) as f64 / energy(den).max(1e-20) as f64).log10() as f32
    }

    fn diff(a: &[f32], b: &[f32]) -> Vec<f32> {
        a.iter().zip(b).map(|(x, y)| x - y).collect()
    }

    fn s(t: f32) -> usize {
        (t * SR as f32) as usize
    }

    #[test]
    fn far_only_converges_past_20_db() {
        let far = speech_like(1, 12.0, 110.0);
        let ir = room_impulse_response(SR, 200, 7);
        let echo = echo_of(&far, &ir, 0.1);
        let mut aec = EchoCanceller::new(SR, FRAME, 250);
        let out = run(&mut aec, &echo, &far);
        for q in 0..12 {
            let r = s(q as f32)..s(q as f32 + 1.0);
            eprint!("{:.1} ", db_ratio(&echo[r.clone()], &out[r]));
        }
        eprintln!("(ERLE per second)");
        let r = s(2.0)..s(11.9);
        let erle = db_ratio(&echo[r.clone()], &out[r]);
        eprintln!("far-only ERLE {erle:.1} dB, stats {:?}", aec.stats());
        assert!(erle >= 20.0, "ERLE {erle:.1} dB");
        assert!(aec.stats().erle_db > 10.0);
    }

    #[test]
    fn double_talk_keeps_near_and_does_not_diverge() {
        let far = speech_like(2, 12.0, 120.0);
        let mut near = speech_like(3, 12.0, 210.0);
        near[..s(3.0)].fill(0.0);
        near[s(9.0)..].fill(0.0);
        let ir = room_impulse_response(SR, 200, 11);
        let echo = echo_of(&far, &ir, 0.1);
        let mic: Vec<f32> = near.iter().zip(&echo).map(|(a, b)| a + b).collect();
        let mut aec = EchoCanceller::new(SR, FRAME, 250);
        let out = run(&mut aec, &mic, &far);

        let dt = s(3.5)..s(9.0);
        let err = diff(&out[dt.clone()], &near[dt.clone()]);
        let snr = db_ratio(&near[dt.clone()], &err);
        let kept = db_ratio(&out[dt.clone()], &near[dt.clone()]);
        let mic_snr = db_ratio(&near[dt.clone()], &echo[dt.clone()]);
        let after = s(9.5)..s(11.9);
        let erle = db_ratio(&echo[after.clone()], &out[after]);
        eprintln!(
            "double talk: SNR {snr:.1} dB (mic {mic_snr:.1}), near level {kept:+.2} dB, ERLE after {erle:.1} dB, {:?}",
            aec.stats()
        );
        assert!(snr >= 15.0, "SNR {snr:.1} dB");
        assert!(kept.abs() <= 2.0, "near level {kept:+.2} dB");
        assert!(erle >= 15.0, "ERLE after double talk {erle:.1} dB");
        assert!(aec.stats().double_talk_frames > 50);
    }

    #[test]
    fn recovers_from_echo_path_change() {
        let far = speech_like(4, 8.0, 100.0);
        let e1 = echo_of(&far, &room_impulse_response(SR, 200, 21), 0.1);
        let e2 = echo_of(&far, &room_impulse_response(SR, 200, 22), 0.1);
        let cut = s(4.0);
        let echo: Vec<f32> = e1[..cut].iter().chain(&e2[cut..]).copied().collect();
        let mut aec = EchoCanceller::new(SR, FRAME, 250);
        let out = run(&mut aec, &echo, &far);
        let before = db_ratio(&echo[s(2.0)..cut], &out[s(2.0)..cut]);
        let r = s(6.0)..s(7.9);
        let erle = db_ratio(&echo[r.clone()], &out[r]);
        eprintln!("path change: before {before:.1} dB, 2 s after {erle:.1} dB");
        assert!(erle >= 15.0, "ERLE 2 s after the change {erle:.1} dB");
    }

    #[test]
    fn disabled_is_bit_exact_and_nan_does_not_poison() {
        let far = speech_like(5, 6.0, 130.0);
        let echo = echo_of(&far, &room_impulse_response(SR, 200, 5), 0.1);
        let mut aec = EchoCanceller::new(SR, FRAME, 250);
        aec.set_enabled(false);
        let mut out = vec![0.0f32; FRAME];
        for (m, f) in echo
            .chunks_exact(FRAME)
            .zip(far.chunks_exact(FRAME))
            .take(50)
        {
            aec.process(m, f, &mut out);
            assert!(m.iter().zip(&out).all(|(a, b)| a.to_bits() == b.to_bits()));
        }

        aec.set_enabled(true);
        let mut mic = echo.clone();
        let mut farx = far.clone();
        for i in s(3.0)..s(3.0) + FRAME {
            mic[i] = f32::NAN;
            farx[i] = if i % 2 == 0 { f32::INFINITY } else { f32::NAN };
        }
        mic[s(3.5)] = f32::NEG_INFINITY;
        let out = run(&mut aec, &mic, &farx);
        assert!(out.iter().all(|v| v.is_finite()));
        let r = s(4.0)..s(5.9);
        let erle = db_ratio(&echo[r.clone()], &out[r]);
        eprintln!("after NaN: ERLE {erle:.1} dB, {:?}", aec.stats());
        assert!(erle >= 15.0, "ERLE after NaN frames {erle:.1} dB");
        assert!(aec.stats().bad_input_frames >= 2);
    }

    #[test]
    fn silent_far_end_passes_near_speech() {
        let near = speech_like(6, 4.0, 180.0);
        let far = vec![0.0f32; near.len()];
        let mut aec = EchoCanceller::new(SR, FRAME, 250);
        let out = run(&mut aec, &near, &far);
        let r = 0..near.len() - aec.latency();
        let snr = db_ratio(&near[r.clone()], &diff(&out[r.clone()], &near[r]));
        eprintln!("silent far: SNR {snr:.1} dB");
        assert!(snr >= 30.0, "SNR {snr:.1} dB");
    }

    #[test]
    fn odd_lengths_and_extremes_do_not_panic() {
        let mut aec = EchoCanceller::new(SR, FRAME, 250);
        let mic = vec![0.5f32; 1500];
        let far = vec![-1e30f32; 1500];
        let mut out = vec![1.0f32; 2000];
        aec.process(&mic[..700], &far[..900], &mut out[..960]);
        assert!(out[700..960].iter().all(|v| *v == 0.0));
        aec.process(&mic, &far, &mut out);
        aec.process(&[], &[], &mut []);
        aec.process(&mic[..960], &far[..960], &mut out[..10]);
        assert!(out.iter().all(|v| v.is_finite()));
        // Other frame sizes and rates.
        for (sr, frame) in [(16_000, 320), (44_100, 441), (8_000, 1)] {
            let mut a = EchoCanceller::new(sr, frame, 100);
            let mut o = vec![0.0f32; frame];
            a.process(&vec![0.1; frame], &vec![0.1; frame], &mut o);
            assert!(o.iter().all(|v| v.is_finite()));
        }
    }

    #[test]
    fn convolve_matches_direct() {
        let mut rng = Rng::new(9);
        let x: Vec<f32> = (0..3000).map(|_| rng.normal()).collect();
        let h: Vec<f32> = (0..300).map(|_| rng.normal()).collect();
        let y = convolve(&x, &h);
        assert_eq!(y.len(), 3299);
        for i in [0, 1, 299, 1500, 3298] {
            let d: f32 = (0..h.len())
                .filter(|&j| j <= i && i - j < x.len())
                .map(|j| h[j] * x[i - j])
                .sum();
            assert!((y[i] - d).abs() < 1e-3, "{i}: {} vs {d}", y[i]);
        }
    }
}
