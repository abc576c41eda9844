//! Codec speed per frame: the encoder's per-frame work (analysis by synthesis, textures of
//! interest, rate control, packet) and the decoder's synthesis and rendering, on the CPU
//! references and on the GPU (lavapipe here; a real adapter with FACECALL_BENCH_HARDWARE=1),
//! on the sample clip enlarged to 640x480: `cargo bench --bench codec`. The tracker's analysis
//! is timed by `benches/stages.rs` and `benches/adapt.rs`. Compare columns of one run.

use std::sync::Arc;

use criterion::{criterion_group, criterion_main, Criterion};
use facecall::capture::{open_source, CaptureError, Frame, FrameSource, SourceInfo};
use facecall::codec::decoder::Decoder;
use facecall::codec::encoder::{self, EncoderConfig};
use facecall::codec::packet::FrameParams;
use facecall::gpu::cpu::CpuKernels;
use facecall::gpu::dispatch::GpuKernels;
use facecall::gpu::Kernels;
use facecall::render::MeshRenderer;

const FRAMES: usize = 12;

/// The first frames of the sample clip, enlarged.
struct Enlarged {
    info: SourceInfo,
    frames: Vec<Frame>,
    next: usize,
}

impl FrameSource for Enlarged {
    fn info(&self) -> &SourceInfo {
        &self.info
    }
    fn next_frame(&mut self) -> Result<Option<Frame>, CaptureError> {
        self.next += 1;
        Ok(self.frames.get(self.next - 1).cloned())
    }
}

fn enlarged(frames: &[Frame], info: &SourceInfo) -> Enlarged {
    Enlarged {
        info: SourceInfo {
            width: 640,
            height: 480,
            frames: Some(frames.len() as u64),
            ..info.clone()
        },
        frames: frames.to_vec(),
        next: 0,
    }
}

fn codec(c: &mut Criterion) {
    let clip = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/sample_cap12.y4m");
    let mut src = open_source(clip).expect("the sample clip opens");
    let info = src.info().clone();
    let mut frames = Vec::new();
    while frames.len() < FRAMES {
        let Some(f) = src.next_frame().expect("the sample clip reads") else {
            break;
        };
        let img = image::RgbaImage::from_raw(f.width, f.height, f.rgba).expect("frame size");
        let big = image::imageops::resize(&img, 640, 480, image::imageops::FilterType::Triangle);
        frames.push(Frame {
            width: 640,
            height: 480,
            pts: f.pts,
            rgba: big.into_raw(),
        });
    }
    let model =
        facecall::model::enroll::video::enroll_video(&CpuKernels, &mut enlarged(&frames, &info), 6)
            .expect("the sample face enrolls")
            .model;
    let an = facecall::pipeline::clip::analyse(
        &CpuKernels,
        &mut enlarged(&frames, &info),
        model,
        None,
        0,
        false,
    )
    .expect("the sample clip analyses");
    let mut cfg = EncoderConfig::new(8.0);
    cfg.thresholds = [1.01; 9];
    type Backend = (&'static str, Box<dyn Kernels>, Option<Arc<MeshRenderer>>);
    let mut backends: Vec<Backend> = vec![("cpu", Box::new(CpuKernels), None)];
    let software = std::env::var("FACECALL_BENCH_HARDWARE").is_err();
    match facecall::gpu::context::GpuContext::new(software).map(Arc::new) {
        Ok(ctx) => match (
            GpuKernels::new(ctx.clone()),
            GpuKernels::new(ctx.clone()),
            MeshRenderer::new(ctx),
        ) {
            (Ok(g), Ok(g2), Ok(r)) => {
                let r = Arc::new(r);
                // What the command line runs: the GPU renderer, the small kernels routed.
                backends.push((
                    "routed",
                    Box::new(facecall::gpu::RoutedKernels::new(g2)),
                    Some(r.clone()),
                ));
                backends.push(("gpu", Box::new(g), Some(r)));
            }
            _ => eprintln!("no GPU kernels or renderer"),
        },
        Err(e) => eprintln!("no GPU: {e}"),
    }
    let i = FRAMES / 2;
    let mesh = an.meshes[i].clone();
    let mut group = c.benchmark_group("codec 640x480");
    group.sample_size(10);
    for (name, k, renderer) in &backends {
        let mut coder = encoder::prepare(&an, &cfg).expect("setup");
        let packet = coder
            .code(k.as_ref(), i, &frames[i].rgba, mesh.as_deref())
            .expect("a frame codes");
        group.bench_function(format!("encode frame/{name}"), |b| {
            b.iter(|| coder.code(k.as_ref(), i, &frames[i].rgba, mesh.as_deref()))
        });
        let dec = Decoder::new(&coder.setup_packet, renderer.clone()).expect("decoder");
        let params = FrameParams::read(&packet, dec.layout()).expect("packet");
        group.bench_function(format!("decode frame/{name}"), |b| {
            b.iter(|| dec.synthesize(k.as_ref(), &params))
        });
    }
    group.finish();
    sender_frame(c, &frames, &info);
}

/// The sender's whole frame as a call runs it after training: the decoded camera frame through
/// the tracker (analysis, adaptation) and the coder (motion, textures, rate) to its packet, on
/// the CPU in this thread; then the mean split of the timed frames.
fn sender_frame(c: &mut Criterion, frames: &[Frame], info: &SourceInfo) {
    let src = enlarged(frames, info);
    let model =
        facecall::model::enroll::video::enroll_video(&CpuKernels, &mut enlarged(frames, info), 6)
            .expect("the sample face enrolls")
            .model;
    let k = CpuKernels;
    let mut tracker =
        facecall::pipeline::sender::Tracker::new(&k, src.info(), model).expect("tracker");
    for f in frames {
        tracker.track(&k, &f.rgba).expect("tracks");
    }
    let an = tracker.take_analysis().expect("a face to code");
    let mut coder = encoder::prepare(&an, &EncoderConfig::new(8.0)).expect("setup");
    let mut i = 0;
    let mut sum = [0f64; 5];
    let mut n = 0u32;
    let mut group = c.benchmark_group("sender 640x480");
    group.sample_size(20);
    group.bench_function("frame/cpu", |b| {
        b.iter(|| {
            i += 1;
            let f = &frames[i % frames.len()];
            let mesh = tracker.track(&k, &f.rgba).expect("tracks");
            let packet = coder.code(&k, i, &f.rgba, mesh.as_deref()).expect("codes");
            let (t, c) = (tracker.last_ms(), coder.last_ms());
            for (s, v) in
                sum.iter_mut()
                    .zip([t.analysis, t.adaptation, c.motion, c.textures, c.rate])
            {
                *s += v as f64;
            }
            n += 1;
            packet
        })
    });
    group.finish();
    let m = |j: usize| sum[j] / n.max(1) as f64;
    eprintln!(
        "sender frame split (mean of {n}): analysis {:.2} ms, adaptation {:.2} ms, motion + refine {:.2} ms, textures {:.2} ms, rate + packet {:.2} ms",
        m(0),
        m(1),
        m(2),
        m(3),
        m(4)
    );
}

criterion_group!(benches, codec);
criterion_main!(benches);
