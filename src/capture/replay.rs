//! A clip played as if it were a camera, for headless calls: looped to fill a long call and,
//! on a machine too slow to analyse every frame in real time, paced slower than its own rate
//! (`speed` < 1) so that every frame is coded. `info()` reports the paced rate (what the
//! capture thread paces at); `clip_info()` the clip's own (what the coder codes at).

use super::{open_source, CaptureError, Frame, FrameSource, SourceInfo};

pub struct Replay {
    spec: String,
    inner: Box<dyn FrameSource>,
    clip: SourceInfo,
    paced: SourceInfo,
    looped: bool,
    /// Frames delivered before the current pass.
    offset: u64,
    delivered: u64,
}

impl Replay {
    pub fn open(spec: &str, looped: bool, speed: f64) -> Result<Self, CaptureError> {
        if !(0.01..=1.0).contains(&speed) {
            return Err(CaptureError::InvalidSpec(format!(
                "speed {speed}: must be in 0.01..=1"
            )));
        }
        let inner = open_source(spec)?;
        let clip = inner.info().clone();
        let mut paced = clip.clone();
        // fps × speed as a fraction with a thousandth of resolution.
        let s = (speed * 1000.0).round() as u64;
        let num = clip.fps_num.max(1) as u64 * s;
        let den = clip.fps_den.max(1) as u64 * 1000;
        let g = gcd(num, den);
        paced.fps_num = (num / g).min(u32::MAX as u64) as u32;
        paced.fps_den = (den / g).min(u32::MAX as u64) as u32;
        if looped {
            paced.frames = None;
        }
        Ok(Self {
            spec: spec.to_string(),
            inner,
            clip,
            paced,
            looped,
            offset: 0,
            delivered: 0,
        })
    }

    pub fn clip_info(&self) -> &SourceInfo {
        &self.clip
    }
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 {
        a.max(1)
    } else {
        gcd(b, a % b)
    }
}

impl FrameSource for Replay {
    fn info(&self) -> &SourceInfo {
        &self.paced
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, CaptureError> {
        let mut f = self.inner.next_frame()?;
        if f.is_none() && self.looped && self.delivered > self.offset {
            self.offset = self.delivered;
            self.inner = open_source(&self.spec)?;
            f = self.inner.next_frame()?;
        }
        Ok(f.map(|mut f| {
            f.pts = self.delivered;
            self.delivered += 1;
            f
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loops_and_slows_the_sample() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/sample_cap12.y4m");
        let mut r = Replay::open(path, true, 0.5).unwrap();
        let clip = r.clip_info().clone();
        let n = clip.frames.unwrap();
        assert_eq!(
            r.info().fps_num as f64 / r.info().fps_den as f64 * 2.0,
            clip.fps_num as f64 / clip.fps_den as f64
        );
        let mut first = None;
        for i in 0..n + 3 {
            let f = r.next_frame().unwrap().unwrap();
            assert_eq!(f.pts, i);
            if i == 0 {
                first = Some(f.rgba.clone());
            }
            if i == n {
                assert_eq!(Some(f.rgba), first, "the second pass starts over");
            }
        }
        assert!(Replay::open(path, false, 0.0).is_err());
    }
}
