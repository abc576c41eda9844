//! The voice coder: Opus in VoIP mode, 20 ms frames, DTX in silence, in-band FEC (the
//! next packet carries a coarse copy of this one), and Opus's own concealment for a frame
//! that never came.

use anyhow::{bail, Context, Result};
use opus::{Application, Bitrate, Channels};

use super::{FRAME_SAMPLES, SAMPLE_RATE};

/// Opus's lowest useful VoIP rate; below it speech turns to noise.
pub const MIN_KBPS: f32 = 6.0;
/// The default voice rate: wideband speech with FEC headroom.
pub const DEFAULT_KBPS: f32 = 12.0;
/// Largest packet a frame may make: what a one-byte length on the wire says (at 64 kbit/s a
/// 20-ms frame is 160 bytes; Opus's own bound is 1275).
pub const MAX_PACKET: usize = 255;
/// Earlier frames each packet carries again at a loss rate: none on a clean path, the last
/// one from 2 % and the last two from 5 % (10 % random loss then leaves 0.1 %). Opus's own
/// FEC does not help at voice rates: libopus (`decide_fec`) spends nothing on it below
/// 14-18 kbit/s at 10 % loss, so a lost frame would only be concealed.
pub fn redundancy_for(loss: f32) -> usize {
    if loss >= 0.05 {
        2
    } else if loss >= 0.02 {
        1
    } else {
        0
    }
}

/// The most earlier frames a packet carries again.
pub const MAX_REDUNDANCY: usize = 2;

/// A DTX packet (silence, 1–2 bytes): nothing worth sending but the fact of silence.
pub const DTX_MAX_BYTES: usize = 2;

pub struct VoiceEncoder {
    enc: opus::Encoder,
    kbps: f32,
}

impl VoiceEncoder {
    /// `loss_percent`: the loss the path is expected to have, which sizes the FEC.
    pub fn new(kbps: f32, loss_percent: u8) -> Result<Self> {
        let mut enc = opus::Encoder::new(SAMPLE_RATE, Channels::Mono, Application::Voip)
            .context("opus encoder")?;
        enc.set_inband_fec(true).context("opus: in-band FEC")?;
        enc.set_dtx(true).context("opus: DTX")?;
        enc.set_packet_loss_perc(loss_percent.min(100) as i32)
            .context("opus: packet loss")?;
        let mut v = Self { enc, kbps: 0.0 };
        v.set_kbps(kbps)?;
        Ok(v)
    }

    pub fn set_kbps(&mut self, kbps: f32) -> Result<()> {
        if !(kbps.is_finite() && kbps > 0.0) {
            bail!("voice rate {kbps} kbit/s: give a positive number");
        }
        let kbps = kbps.clamp(MIN_KBPS, 64.0);
        self.enc
            .set_bitrate(Bitrate::Bits((kbps * 1000.0) as i32))
            .context("opus: bitrate")?;
        self.kbps = kbps;
        Ok(())
    }

    pub fn kbps(&self) -> f32 {
        self.kbps
    }

    /// The expected loss, for the FEC's share of the rate.
    pub fn set_loss(&mut self, loss_percent: u8) -> Result<()> {
        self.enc
            .set_packet_loss_perc(loss_percent.min(100) as i32)
            .context("opus: packet loss")
    }

    /// One 20-ms frame (exactly [`FRAME_SAMPLES`] samples, -1..1) to a packet; at most
    /// [`DTX_MAX_BYTES`] in silence.
    pub fn encode(&mut self, frame: &[f32]) -> Result<Vec<u8>> {
        if frame.len() != FRAME_SAMPLES {
            bail!(
                "a voice frame is {FRAME_SAMPLES} samples, not {}",
                frame.len()
            );
        }
        self.enc
            .encode_vec_float(frame, MAX_PACKET)
            .context("opus: encode")
    }
}

pub struct VoiceDecoder {
    dec: opus::Decoder,
    out: Vec<f32>,
}

impl VoiceDecoder {
    pub fn new() -> Result<Self> {
        Ok(Self {
            dec: opus::Decoder::new(SAMPLE_RATE, Channels::Mono).context("opus decoder")?,
            out: vec![0.0; FRAME_SAMPLES * 6],
        })
    }

    /// A received packet's 20 ms. A damaged packet is concealed instead (and said so).
    pub fn decode(&mut self, packet: &[u8]) -> Result<Vec<f32>> {
        if packet.is_empty() {
            return self.conceal();
        }
        match self.dec.decode_float(packet, &mut self.out, false) {
            Ok(n) if n > 0 => Ok(self.out[..n].to_vec()),
            Ok(_) => self.conceal(),
            Err(e) => {
                // Keep the stream going: the listener hears concealment, not a stop.
                let fill = self.conceal()?;
                tracing::debug!("voice: a damaged packet concealed ({e})");
                Ok(fill)
            }
        }
    }

    /// A lost frame rebuilt from the FEC copy in the packet that followed it.
    pub fn recover(&mut self, next: &[u8]) -> Result<Vec<f32>> {
        if next.len() <= DTX_MAX_BYTES {
            return self.conceal();
        }
        let frame = &mut self.out[..FRAME_SAMPLES];
        match self.dec.decode_float(next, frame, true) {
            Ok(n) if n == FRAME_SAMPLES => Ok(frame.to_vec()),
            _ => self.conceal(),
        }
    }

    /// 20 ms of Opus's concealment (a lost frame with nothing to rebuild it from).
    pub fn conceal(&mut self) -> Result<Vec<f32>> {
        let frame = &mut self.out[..FRAME_SAMPLES];
        let n = self
            .dec
            .decode_float(&[], frame, false)
            .context("opus: concealment")?;
        Ok(frame[..n].to_vec())
    }
}

/// `x` through the coder and back, frame by frame (the tail padded with silence), with the
/// frames in `lost` concealed or, where the next packet arrived, rebuilt from its FEC: the
/// local reference a call's received speech is compared with.
pub fn round_trip(x: &[f32], kbps: f32, lost: &dyn Fn(usize) -> bool) -> Result<RoundTrip> {
    let mut enc = VoiceEncoder::new(kbps, 0)?;
    let mut dec = VoiceDecoder::new()?;
    let packets: Vec<Vec<u8>> = x
        .chunks(FRAME_SAMPLES)
        .map(|c| {
            let mut f = c.to_vec();
            f.resize(FRAME_SAMPLES, 0.0);
            enc.encode(&f)
        })
        .collect::<Result<_>>()?;
    let mut out = Vec::with_capacity(packets.len() * FRAME_SAMPLES);
    for (i, p) in packets.iter().enumerate() {
        let frame = match (lost(i), packets.get(i + 1)) {
            (false, _) => dec.decode(p)?,
            (true, Some(next)) if !lost(i + 1) => dec.recover(next)?,
            (true, _) => dec.conceal()?,
        };
        out.extend(frame);
    }
    out.truncate(x.len());
    let bytes: usize = packets.iter().map(Vec::len).sum();
    let seconds = x.len() as f64 / SAMPLE_RATE as f64;
    Ok(RoundTrip {
        samples: out,
        kbps: bytes as f64 * 8.0 / seconds.max(1e-9) / 1000.0,
        dtx_frames: packets.iter().filter(|p| p.len() <= DTX_MAX_BYTES).count(),
        frames: packets.len(),
    })
}

pub struct RoundTrip {
    pub samples: Vec<f32>,
    /// The packets' rate (Opus payload only).
    pub kbps: f64,
    pub frames: usize,
    /// Frames that went as DTX (silence).
    pub dtx_frames: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A voiced sound: a 140-Hz pulse train through two formant resonances, in bursts with
    /// silence between (syllables and pauses).
    fn vowels(seconds: f32) -> Vec<f32> {
        let n = (SAMPLE_RATE as f32 * seconds) as usize;
        let (mut y1, mut y2, mut z1, mut z2) = (0f32, 0f32, 0f32, 0f32);
        let res = |f: f32, bw: f32| {
            let r = (-std::f32::consts::PI * bw / SAMPLE_RATE as f32).exp();
            let c = 2.0 * r * (std::f32::consts::TAU * f / SAMPLE_RATE as f32).cos();
            (c, -r * r)
        };
        let (a1, b1) = res(700.0, 110.0);
        let (a2, b2) = res(1200.0, 130.0);
        (0..n)
            .map(|i| {
                let t = i as f32 / SAMPLE_RATE as f32;
                let on = (t / 1.2).fract() < 0.5;
                let pulse = if on && i % (SAMPLE_RATE as usize / 140) == 0 {
                    1.0
                } else {
                    0.0
                };
                let v1 = pulse + a1 * y1 + b1 * y2;
                y2 = y1;
                y1 = v1;
                let v2 = v1 + a2 * z1 + b2 * z2;
                z2 = z1;
                z1 = v2;
                0.001 * v2
            })
            .collect()
    }

    fn pearson(a: &[f64], b: &[f64]) -> f64 {
        let n = a.len() as f64;
        let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
        let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
        for (x, y) in a.iter().zip(b) {
            sab += (x - ma) * (y - mb);
            saa += (x - ma).powi(2);
            sbb += (y - mb).powi(2);
        }
        sab / (saa * sbb).sqrt().max(1e-12)
    }

    fn snr_db(a: &[f32], b: &[f32]) -> f64 {
        let (mut s, mut e) = (0f64, 0f64);
        for (x, y) in a.iter().zip(b) {
            s += (*x as f64).powi(2);
            e += (*x as f64 - *y as f64).powi(2);
        }
        10.0 * (s / e.max(1e-12)).log10()
    }

    /// Opus delays its output by its look-ahead: align by the best lag.
    fn aligned_snr(a: &[f32], b: &[f32]) -> f64 {
        (0..800)
            .map(|lag| snr_db(&a[..a.len() - lag], &b[lag..]))
            .fold(f64::NEG_INFINITY, f64::max)
    }

    #[test]
    fn speech_comes_back_at_the_rate_asked_for_with_silence_as_dtx() {
        let x = vowels(3.0);
        let r = round_trip(&x, 12.0, &|_| false).unwrap();
        assert_eq!(r.samples.len(), x.len());
        assert!(r.kbps < 12.0 * 1.15, "{:.2} kbit/s", r.kbps);
        assert!(r.kbps > 4.0, "{:.2} kbit/s", r.kbps);
        // A perceptual coder keeps the envelope and the spectrum, not the waveform: the 20-ms
        // energies follow the input's, at the same level.
        let env = |v: &[f32]| -> Vec<f64> {
            v.chunks(FRAME_SAMPLES)
                .map(|c| {
                    (c.iter().map(|s| (*s as f64).powi(2)).sum::<f64>() / c.len() as f64).sqrt()
                })
                .collect()
        };
        let (a, b) = (env(&x), env(&r.samples[FRAME_SAMPLES / 2..]));
        let n = a.len().min(b.len());
        let corr = pearson(&a[..n], &b[..n]);
        assert!(corr > 0.9, "envelope correlation {corr:.3}");
        let level = 20.0 * (b[..n].iter().sum::<f64>() / a[..n].iter().sum::<f64>()).log10();
        assert!(level.abs() < 3.0, "level {level:.1} dB");
        // Half of every 1.2 s is silence: DTX takes most of it after its 200-ms hangover.
        assert!(
            r.dtx_frames * 5 > r.frames,
            "{} of {}",
            r.dtx_frames,
            r.frames
        );
    }

    #[test]
    fn a_lost_frame_is_rebuilt_from_the_next_ones_fec_better_than_concealed() {
        let x = vowels(3.0);
        let every_tenth = |i: usize| i % 10 == 5;
        let fec_run = round_trip(&x, 16.0, &every_tenth).unwrap();
        // The same losses with the next packet lost too: concealment alone.
        let pairs = |i: usize| i % 10 == 5 || i % 10 == 6;
        let concealed = round_trip(&x, 16.0, &pairs).unwrap();
        let clean = round_trip(&x, 16.0, &|_| false).unwrap();
        let fec = aligned_snr(&clean.samples, &fec_run.samples);
        let plc = aligned_snr(&clean.samples, &concealed.samples);
        assert!(fec > plc, "FEC {fec:.1} dB vs concealment {plc:.1} dB");
    }

    #[test]
    fn redundancy_follows_the_reported_loss() {
        assert_eq!(redundancy_for(0.0), 0);
        assert_eq!(redundancy_for(0.019), 0);
        assert_eq!(redundancy_for(0.03), 1);
        assert_eq!(redundancy_for(0.1), MAX_REDUNDANCY);
    }

    #[test]
    fn wrong_sized_frames_and_damaged_packets_do_not_stop_the_voice() {
        let mut enc = VoiceEncoder::new(12.0, 10).unwrap();
        assert!(enc.encode(&[0.0; 100]).is_err());
        assert!(VoiceEncoder::new(f32::NAN, 0).is_err());
        let mut dec = VoiceDecoder::new().unwrap();
        let out = dec.decode(&[0xff, 0xff, 0xff, 0x00, 0x13]).unwrap();
        assert_eq!(out.len(), FRAME_SAMPLES);
        assert_eq!(dec.conceal().unwrap().len(), FRAME_SAMPLES);
    }
}
