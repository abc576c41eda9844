//! The capture thread: reads a source ahead of the consumer into a small queue.
//!
//! For a videophone a late frame is worth less than a fresh one, so when the queue is full
//! the oldest queued frame is discarded (and counted) instead of blocking the source. The
//! producer never blocks on the queue, which is also what lets a stop request end the thread
//! whether or not anybody reads.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};

use super::{CaptureError, Frame, FrameSource, SourceInfo};

/// Longest single sleep while pacing, so a stop request is seen promptly.
const PACING_SLICE: Duration = Duration::from_millis(10);

/// Owner of a running capture thread. Dropping it stops and joins the thread.
pub struct CaptureHandle {
    /// Frames in source order, with drops. An error is the last item; the end of the
    /// stream (or a stop) shows as the channel being disconnected.
    pub frames: Receiver<Result<Frame, CaptureError>>,
    dropped: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    info: SourceInfo,
    thread: Option<JoinHandle<()>>,
}

impl CaptureHandle {
    /// Frames discarded so far because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// The drop counter itself, for a monitor that outlives or does not own the handle.
    pub fn dropped_counter(&self) -> Arc<AtomicU64> {
        self.dropped.clone()
    }

    /// Asks the thread to end after the frame it is reading; does not wait.
    pub fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    /// True once the thread has ended (source exhausted, failed, or stopped).
    pub fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// The source's description, copied before it moved to the thread.
    pub fn info(&self) -> &SourceInfo {
        &self.info
    }
}

impl Drop for CaptureHandle {
    fn drop(&mut self) {
        self.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts reading `source` on a new thread into a queue of `capacity` frames (at least 1).
/// With `realtime`, file sources are paced at their frame rate from the moment of the call;
/// live sources (cameras) already are and are read as fast as they deliver.
pub fn spawn_capture(
    source: Box<dyn FrameSource>,
    capacity: usize,
    realtime: bool,
) -> CaptureHandle {
    // A zero-capacity crossbeam channel is a rendezvous: nothing could ever be queued to
    // drop, so the producer would block on the consumer.
    let (tx, rx) = bounded(capacity.max(1));
    let dropped = Arc::new(AtomicU64::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let info = source.info().clone();
    let pace = realtime && !source.is_live();
    let ctx = Producer {
        tx,
        rx: rx.clone(),
        dropped: dropped.clone(),
        stop: stop.clone(),
    };
    let thread = std::thread::Builder::new()
        .name("capture".to_string())
        .spawn(move || ctx.run(source, pace));
    let thread = match thread {
        Ok(t) => Some(t),
        Err(e) => {
            // Without a thread there is nothing to read; say why through the channel rather
            // than panic. `ctx` was moved into the failed spawn and dropped, so build a
            // one-item channel for the error.
            let (etx, erx) = bounded(1);
            let _ = etx.send(Err(CaptureError::SourcePanicked(format!(
                "cannot start capture thread: {e}"
            ))));
            return CaptureHandle {
                frames: erx,
                dropped,
                stop,
                info,
                thread: None,
            };
        }
    };
    CaptureHandle {
        frames: rx,
        dropped,
        stop,
        info,
        thread,
    }
}

struct Producer {
    tx: Sender<Result<Frame, CaptureError>>,
    /// The producer's own view of the queue, for popping the oldest frame when full.
    rx: Receiver<Result<Frame, CaptureError>>,
    dropped: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
}

impl Producer {
    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    fn run(self, mut source: Box<dyn FrameSource>, pace: bool) {
        let info = source.info().clone();
        let period =
            Duration::from_secs_f64(info.fps_den.max(1) as f64 / info.fps_num.max(1) as f64);
        let start = Instant::now();
        let mut first_pts = None;
        while !self.stopped() {
            let item = match catch_unwind(AssertUnwindSafe(|| source.next_frame())) {
                Ok(Ok(Some(f))) => Ok(f),
                Ok(Ok(None)) => break,
                Ok(Err(e)) => Err(e),
                Err(p) => Err(CaptureError::SourcePanicked(panic_message(&p))),
            };
            let last = item.is_err();
            if let (true, Ok(f)) = (pace, &item) {
                let base = *first_pts.get_or_insert(f.pts);
                let due = start + period.mul_f64(f.pts.saturating_sub(base) as f64);
                if !self.sleep_until(due) {
                    break;
                }
            }
            self.push(item);
            if last {
                break;
            }
        }
    }

    /// False when stopped while waiting.
    fn sleep_until(&self, due: Instant) -> bool {
        loop {
            if self.stopped() {
                return false;
            }
            let now = Instant::now();
            if now >= due {
                return true;
            }
            std::thread::sleep((due - now).min(PACING_SLICE));
        }
    }

    fn push(&self, mut item: Result<Frame, CaptureError>) {
        loop {
            match self.tx.try_send(item) {
                Ok(()) => return,
                Err(TrySendError::Full(back)) => {
                    item = back;
                    // The consumer may have taken a frame in between; then there is room
                    // and nothing was dropped.
                    if self.rx.try_recv().is_ok() {
                        self.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                }
                // Cannot happen while `self.rx` is alive, but there would be nobody to tell.
                Err(TrySendError::Disconnected(_)) => return,
            }
        }
    }
}

fn panic_message(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".to_string())
}

/// A live source (a camera) read through the capture thread: the analysis gets the newest
/// frames and the ones it was too slow for are dropped and counted, instead of queueing up.
pub struct LiveSource {
    handle: CaptureHandle,
    info: SourceInfo,
}

impl LiveSource {
    pub fn new(source: Box<dyn FrameSource>) -> Self {
        let info = source.info().clone();
        Self {
            handle: spawn_capture(source, 2, false),
            info,
        }
    }

    pub fn dropped_counter(&self) -> std::sync::Arc<std::sync::atomic::AtomicU64> {
        self.handle.dropped_counter()
    }
}

impl FrameSource for LiveSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, CaptureError> {
        match self.handle.frames.recv() {
            Ok(r) => r.map(Some),
            Err(_) => Ok(None),
        }
    }

    fn is_live(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Counter {
        info: SourceInfo,
        n: u64,
        next: u64,
    }

    impl FrameSource for Counter {
        fn info(&self) -> &SourceInfo {
            &self.info
        }
        fn next_frame(&mut self) -> Result<Option<Frame>, CaptureError> {
            if self.next == self.n {
                return Ok(None);
            }
            self.next += 1;
            Ok(Some(Frame {
                width: 1,
                height: 1,
                pts: self.next - 1,
                rgba: vec![0, 0, 0, 255],
            }))
        }
    }

    fn counter(n: u64, fps: u32) -> Box<dyn FrameSource> {
        Box::new(Counter {
            info: SourceInfo {
                width: 1,
                height: 1,
                fps_num: fps,
                fps_den: 1,
                frames: Some(n),
                description: "counter".into(),
            },
            n,
            next: 0,
        })
    }

    #[test]
    fn realtime_pacing_takes_about_the_clip_length() {
        let t = Instant::now();
        let h = spawn_capture(counter(6, 100), 8, true);
        let got: Vec<u64> = h
            .frames
            .iter()
            .map(|f| f.map(|f| f.pts).unwrap_or(u64::MAX))
            .collect();
        assert_eq!(got, (0..6).collect::<Vec<_>>());
        // Frame 5 is due 50 ms after the start.
        assert!(
            t.elapsed() >= Duration::from_millis(45),
            "{:?}",
            t.elapsed()
        );
    }

    #[test]
    fn zero_capacity_still_works() {
        let h = spawn_capture(counter(3, 25), 0, false);
        while !h.is_finished() {
            std::thread::sleep(Duration::from_millis(1));
        }
        let got: Vec<u64> = h
            .frames
            .try_iter()
            .filter_map(|f| f.ok())
            .map(|f| f.pts)
            .collect();
        assert_eq!(got, vec![2]);
        assert_eq!(h.dropped(), 2);
    }

    #[test]
    fn panicking_source_reports_an_error() {
        struct Bomb(SourceInfo);
        impl FrameSource for Bomb {
            fn info(&self) -> &SourceInfo {
                &self.0
            }
            fn next_frame(&mut self) -> Result<Option<Frame>, CaptureError> {
                panic!("boom")
            }
        }
        let info = counter(0, 25).info().clone();
        let h = spawn_capture(Box::new(Bomb(info)), 2, false);
        let items: Vec<_> = h.frames.iter().collect();
        assert_eq!(items.len(), 1);
        let e = items[0]
            .as_ref()
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("boom"), "{e}");
    }
}
