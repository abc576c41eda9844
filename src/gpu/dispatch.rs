//! `GpuKernels`: the `Kernels` trait on WGSL compute shaders (`gpu/shaders/*.wgsl`).
//!
//! Each call uploads its inputs to storage buffers (f32 planes as f32, masks as one u32 a
//! pixel, RGBA8 as one packed u32 a pixel), writes a small uniform, dispatches 16x16
//! workgroups and reads the result back, blocking. Buffers live in a pool keyed by role and
//! only grow, so a steady stream of same-sized frames allocates nothing after the first.
//!
//! The trait returns plain values, so a GPU failure (validation, out of memory, device lost,
//! map failure, a frame over the device's binding limits) is logged and that call is answered
//! by the CPU twin instead: the pipeline keeps running, only slower.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex, MutexGuard};
use std::time::Duration;

use super::context::{GpuContext, GpuError};
use super::cpu;
use super::cpu::net::Graph;
use super::kernels::HoughRadii;
use super::kernels::{BlendParams, ColourSets, GrowParams, Kernels, Patch, WarpSample};
use super::net_dispatch::{NetOnGpu, NetPrograms};
use super::types::{
    Blob, CameraMotion, ColorPlanes, Components, DmParams, EomParams, FieldStack, Mask, Plane,
    ProbeBatch, Rect, Relaxed, SlotSum, SpringMesh,
};

/// Side of the 2-D workgroups; every 2-D shader declares `@workgroup_size(16, 16)`.
const WG: u32 = 16;
/// Width of the 1-D workgroups of `projections.wgsl`.
const WG_1D: u32 = 64;
/// A single kernel on a 720p frame takes milliseconds even on lavapipe; anything this slow
/// is a hung device, and the CPU twin answers instead.
const POLL_TIMEOUT: Duration = Duration::from_secs(120);
/// The median shader's private sort buffer holds 7 x 7 samples.
const MEDIAN_MAX_RADIUS: u32 = 3;
/// Words per CCL statistics entry and per compacted record (see `ccl.wgsl`).
const CCL_STRIDE: u64 = 9;
const CCL_RECORD: usize = 10;
/// CCL rounds per submission grow from 2 to this, so small masks need few rounds and large
/// ones few readbacks, while overshooting the fixed point by at most a factor of two.
const CCL_MAX_BATCH: u64 = 64;

#[derive(Clone, Copy)]
pub(super) enum Bind {
    Uniform,
    Read,
    ReadWrite,
}

/// One shader module: its bind group layout (shared by all its entry points) and pipelines.
pub(super) struct Program {
    pub(super) layout: wgpu::BindGroupLayout,
    pipelines: Vec<(&'static str, wgpu::ComputePipeline)>,
}

impl Program {
    pub(super) fn new(
        device: &wgpu::Device,
        name: &str,
        src: &str,
        binds: &[Bind],
        entries: &[&'static str],
    ) -> Self {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(name),
            source: wgpu::ShaderSource::Wgsl(src.into()),
        });
        let layout_entries: Vec<_> = binds
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupLayoutEntry {
                binding: i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: match b {
                        Bind::Uniform => wgpu::BufferBindingType::Uniform,
                        Bind::Read => wgpu::BufferBindingType::Storage { read_only: true },
                        Bind::ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
            .collect();
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(name),
            entries: &layout_entries,
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(name),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipelines = entries
            .iter()
            .map(|&entry| {
                let p = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(entry),
                    layout: Some(&pipeline_layout),
                    module: &module,
                    entry_point: Some(entry),
                    compilation_options: Default::default(),
                    cache: None,
                });
                (entry, p)
            })
            .collect();
        Self { layout, pipelines }
    }

    pub(super) fn pipeline(&self, entry: &str) -> Result<&wgpu::ComputePipeline, GpuError> {
        self.pipelines
            .iter()
            .find(|(e, _)| *e == entry)
            .map(|(_, p)| p)
            .ok_or_else(|| GpuError::Internal(format!("no entry point {entry}")))
    }
}

struct Programs {
    color: Program,
    gaussian: Program,
    sobel: Program,
    morphology: Program,
    median: Program,
    frame_diff: Program,
    projections: Program,
    grow: Program,
    ccl: Program,
    hough: Program,
    probes: Program,
    relax: Program,
    warp: Program,
    blend: Program,
    net: NetPrograms,
}

impl Programs {
    fn new(device: &wgpu::Device) -> Self {
        use Bind::{Read as R, ReadWrite as W, Uniform as U};
        let p = |name, src, binds: &[Bind], entries: &[&'static str]| {
            Program::new(device, name, src, binds, entries)
        };
        Self {
            color: p(
                "color.wgsl",
                include_str!("shaders/color.wgsl"),
                &[U, R, W],
                &["main"],
            ),
            gaussian: p(
                "gaussian.wgsl",
                include_str!("shaders/gaussian.wgsl"),
                &[U, R, R, W],
                &["horizontal", "vertical"],
            ),
            sobel: p(
                "sobel.wgsl",
                include_str!("shaders/sobel.wgsl"),
                &[U, R, W, W],
                &["magnitude", "normalize"],
            ),
            morphology: p(
                "morphology.wgsl",
                include_str!("shaders/morphology.wgsl"),
                &[U, R, W],
                &["erode_rows", "erode_cols", "dilate_rows", "dilate_cols"],
            ),
            median: p(
                "median.wgsl",
                include_str!("shaders/median.wgsl"),
                &[U, R, W],
                &["main"],
            ),
            frame_diff: p(
                "frame_diff.wgsl",
                include_str!("shaders/frame_diff.wgsl"),
                &[U, R, R, W],
                &["main"],
            ),
            projections: p(
                "projections.wgsl",
                include_str!("shaders/projections.wgsl"),
                &[U, R, W],
                &["rows", "cols"],
            ),
            grow: p(
                "grow.wgsl",
                include_str!("shaders/grow.wgsl"),
                &[U, R, R, W],
                &["main"],
            ),
            hough: p(
                "hough.wgsl",
                include_str!("shaders/hough.wgsl"),
                &[U, R, W],
                &["vote"],
            ),
            probes: p(
                "probes.wgsl",
                include_str!("shaders/probes.wgsl"),
                &[U, R, R, R, W],
                &["main"],
            ),
            relax: p(
                "relax.wgsl",
                include_str!("shaders/relax.wgsl"),
                &[U, W, W, W, R, R, R, R, R, R, R, W, R],
                &["dm_main", "eom_main"],
            ),
            warp: p(
                "warp.wgsl",
                include_str!("shaders/warp.wgsl"),
                &[U, R, R, R, W],
                &["main"],
            ),
            blend: p(
                "blend.wgsl",
                include_str!("shaders/blend.wgsl"),
                &[U, R, R, R, W, W, W],
                &["blend_main", "smooth_band"],
            ),
            ccl: p(
                "ccl.wgsl",
                include_str!("shaders/ccl.wgsl"),
                &[U, R, W, W, W, W],
                &[
                    "init",
                    "propagate",
                    "jump",
                    "stats_init",
                    "accumulate",
                    "compact",
                ],
            ),
            net: NetPrograms::new(device),
        }
    }
}

/// Buffers by role. They only grow; bindings cover the whole buffer and the shaders bound
/// every access by the sizes in their uniform, so a larger-than-needed buffer is harmless.
#[derive(Default)]
struct Pool {
    buffers: HashMap<&'static str, wgpu::Buffer>,
}

/// The `Kernels` trait on the GPU. Calls are serialised (one pool, one queue); each blocks
/// until its result is back on the host.
pub struct GpuKernels {
    ctx: Arc<GpuContext>,
    programs: Programs,
    pool: Mutex<Pool>,
    fallbacks: AtomicU64,
    /// Tensor graphs uploaded so far, by `Graph::id`.
    nets: Mutex<HashMap<u64, Arc<NetOnGpu>>>,
}

impl std::fmt::Debug for GpuKernels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuKernels")
            .field("ctx", &self.ctx)
            .finish_non_exhaustive()
    }
}

impl GpuKernels {
    /// Compiles every pipeline once. Fails when a shader does not compile on this device.
    pub fn new(ctx: Arc<GpuContext>) -> Result<Self, GpuError> {
        let (programs, err) = capture_errors(&ctx.device, || Programs::new(&ctx.device));
        if let Some(e) = err {
            return Err(e.into());
        }
        Ok(Self {
            ctx,
            programs,
            pool: Mutex::new(Pool::default()),
            fallbacks: AtomicU64::new(0),
            nets: Mutex::new(HashMap::new()),
        })
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Calls the GPU could not answer (errors, device loss, frames over the device limits)
    /// and the CPU twin did instead. Inputs outside what the shaders take by design (empty
    /// images, a median window over 7) go to the twin without counting.
    pub fn fallback_count(&self) -> u64 {
        self.fallbacks.load(Ordering::Relaxed)
    }

    /// Runs `gpu` inside error scopes; any failure is logged and `cpu` answers instead.
    fn run<T>(
        &self,
        what: &str,
        gpu: impl FnOnce(&mut Job) -> Result<T, GpuError>,
        cpu: impl FnOnce() -> T,
    ) -> T {
        if self.ctx.is_lost() {
            self.fallbacks.fetch_add(1, Ordering::Relaxed);
            return cpu();
        }
        let mut pool = lock(&self.pool);
        let (result, err) =
            capture_errors(&self.ctx.device, || gpu(&mut Job::new(self, &mut pool)));
        let result = match (result, err) {
            (_, Some(e)) => Err(GpuError::from(e)),
            (r, None) if self.ctx.is_lost() => r.and(Err(GpuError::DeviceLost)),
            (r, None) => r,
        };
        match result {
            Ok(t) => t,
            Err(e) => {
                self.fallbacks.fetch_add(1, Ordering::Relaxed);
                if matches!(e, GpuError::TooLarge { .. }) {
                    tracing::warn!("gpu {what}: {e}; using the CPU twin");
                } else {
                    tracing::error!("gpu {what} failed: {e}; using the CPU twin");
                    // A failed call may have left buffers in an unknown state.
                    pool.buffers.clear();
                }
                drop(pool);
                cpu()
            }
        }
    }

    fn morphology(&self, m: &Mask, n: u32, ops: &[MorphOp]) -> Mask {
        let fallback = || {
            let mut out = m.clone();
            for op in ops {
                out = match op {
                    MorphOp::Erode => cpu::morphology::erode(&out, n),
                    MorphOp::Dilate => cpu::morphology::dilate(&out, n),
                };
            }
            out
        };
        let Some(px) = pixels(m.width, m.height, m.data.len()) else {
            return fallback();
        };
        self.run(
            "morphology",
            |job| {
                let a = job.upload_u32("morph_a", &mask_words(m))?;
                let b = job.storage("morph_b", px * 4)?;
                let u = job.uniform(&[m.width, m.height, n / 2, 0])?;
                let p = &self.programs.morphology;
                let ab = job.bind(p, &[&u, &a, &b]);
                let ba = job.bind(p, &[&u, &b, &a]);
                let groups = job.groups_2d(m.width, m.height)?;
                for op in ops {
                    let (rows, cols) = match op {
                        MorphOp::Erode => ("erode_rows", "erode_cols"),
                        MorphOp::Dilate => ("dilate_rows", "dilate_cols"),
                    };
                    job.dispatch(p.pipeline(rows)?, &ab, groups);
                    job.dispatch(p.pipeline(cols)?, &ba, groups);
                }
                let out = job.read(&[(&a, px)])?;
                Ok(words_to_mask(m.width, m.height, &out[0]))
            },
            fallback,
        )
    }
}

#[derive(Clone, Copy)]
enum MorphOp {
    Erode,
    Dilate,
}

/// Runs `f` with every wgpu error class captured in scopes instead of reaching the
/// uncaptured-error handler, and returns the first error it raised.
pub(crate) fn capture_errors<T>(
    device: &wgpu::Device,
    f: impl FnOnce() -> T,
) -> (T, Option<wgpu::Error>) {
    let scopes = [
        wgpu::ErrorFilter::OutOfMemory,
        wgpu::ErrorFilter::Internal,
        wgpu::ErrorFilter::Validation,
    ]
    .map(|filter| device.push_error_scope(filter));
    let t = f();
    let mut first = None;
    // Scopes pop innermost first.
    for scope in scopes.into_iter().rev() {
        let e = pollster::block_on(scope.pop());
        first = first.or(e);
    }
    (t, first)
}

fn lock(pool: &Mutex<Pool>) -> MutexGuard<'_, Pool> {
    // A panic elsewhere while holding the pool leaves only buffers behind: still usable.
    pool.lock().unwrap_or_else(|e| e.into_inner())
}

/// `Some(width * height)` when the image is non-empty and `len` matches it; the GPU path
/// handles only consistent, non-empty inputs and leaves the rest to the CPU twin.
fn pixels(width: u32, height: u32, len: usize) -> Option<u64> {
    let n = width as u64 * height as u64;
    (n > 0 && len as u64 == n && n < u32::MAX as u64).then_some(n)
}

fn mask_words(m: &Mask) -> Vec<u32> {
    m.data.iter().map(|&v| (v != 0) as u32).collect()
}

fn words_to_mask(width: u32, height: u32, words: &[u32]) -> Mask {
    Mask {
        width,
        height,
        data: words.iter().map(|&v| (v != 0) as u8).collect(),
    }
}

fn words_to_f32(words: Vec<u32>) -> Vec<f32> {
    words.into_iter().map(f32::from_bits).collect()
}

/// One kernel call in flight: the pool, and the encoder the dispatches are recorded into.
struct Job<'a> {
    ctx: &'a GpuContext,
    pool: &'a mut Pool,
    encoder: wgpu::CommandEncoder,
}

impl<'a> Job<'a> {
    fn new(k: &'a GpuKernels, pool: &'a mut Pool) -> Self {
        let encoder = k
            .ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("kernel"),
            });
        Self {
            ctx: &k.ctx,
            pool,
            encoder,
        }
    }

    fn buffer(
        &mut self,
        role: &'static str,
        bytes: u64,
        usage: wgpu::BufferUsages,
    ) -> Result<wgpu::Buffer, GpuError> {
        let limits = &self.ctx.limits;
        // Storage sizes must be multiples of 4; 256 keeps readback offsets map-aligned.
        let bytes = bytes.max(16).div_ceil(256) * 256;
        if usage.contains(wgpu::BufferUsages::STORAGE)
            && bytes > limits.max_storage_buffer_binding_size
        {
            return Err(GpuError::TooLarge {
                what: role,
                bytes,
                limit: limits.max_storage_buffer_binding_size,
            });
        }
        if bytes > limits.max_buffer_size {
            return Err(GpuError::TooLarge {
                what: role,
                bytes,
                limit: limits.max_buffer_size,
            });
        }
        if let Some(b) = self.pool.buffers.get(role) {
            if b.size() >= bytes && b.usage() == usage {
                return Ok(b.clone());
            }
        }
        let b = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(role),
            size: bytes,
            usage,
            mapped_at_creation: false,
        });
        self.pool.buffers.insert(role, b.clone());
        Ok(b)
    }

    /// A storage buffer of at least `bytes`, contents undefined.
    fn storage(&mut self, role: &'static str, bytes: u64) -> Result<wgpu::Buffer, GpuError> {
        let usage = wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_DST
            | wgpu::BufferUsages::COPY_SRC;
        self.buffer(role, bytes, usage)
    }

    /// A storage buffer holding `parts` back to back (one write each, no host-side concat).
    fn upload(&mut self, role: &'static str, parts: &[&[u8]]) -> Result<wgpu::Buffer, GpuError> {
        let total: u64 = parts.iter().map(|p| p.len() as u64).sum();
        let b = self.storage(role, total)?;
        let mut offset = 0;
        for p in parts {
            if !p.is_empty() {
                self.ctx.queue.write_buffer(&b, offset, p);
            }
            offset += p.len() as u64;
        }
        Ok(b)
    }

    fn upload_u32(&mut self, role: &'static str, words: &[u32]) -> Result<wgpu::Buffer, GpuError> {
        self.upload(role, &[bytemuck::cast_slice(words)])
    }

    fn upload_f32(
        &mut self,
        role: &'static str,
        planes: &[&[f32]],
    ) -> Result<wgpu::Buffer, GpuError> {
        let parts: Vec<&[u8]> = planes.iter().map(|p| bytemuck::cast_slice(p)).collect();
        self.upload(role, &parts)
    }

    /// The call's uniform, as 32-bit words (f32 fields go in as `to_bits`). One uniform a
    /// call is enough: every dispatch of a call sees the same parameters.
    fn uniform(&mut self, words: &[u32]) -> Result<wgpu::Buffer, GpuError> {
        let b = self.buffer(
            "uniform",
            256,
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        )?;
        self.ctx
            .queue
            .write_buffer(&b, 0, bytemuck::cast_slice(words));
        Ok(b)
    }

    fn bind(&self, program: &Program, buffers: &[&wgpu::Buffer]) -> wgpu::BindGroup {
        let entries: Vec<_> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: b.as_entire_binding(),
            })
            .collect();
        self.ctx
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: None,
                layout: &program.layout,
                entries: &entries,
            })
    }

    fn groups_2d(&self, width: u32, height: u32) -> Result<(u32, u32), GpuError> {
        let (gx, gy) = (width.div_ceil(WG), height.div_ceil(WG));
        self.check_groups(gx.max(gy))?;
        Ok((gx, gy))
    }

    fn max_groups(&self) -> u32 {
        self.ctx.limits.max_compute_workgroups_per_dimension
    }

    fn check_groups(&self, g: u32) -> Result<(), GpuError> {
        let limit = self.ctx.limits.max_compute_workgroups_per_dimension;
        if g > limit {
            return Err(GpuError::TooLarge {
                what: "workgroup count",
                bytes: g as u64,
                limit: limit as u64,
            });
        }
        Ok(())
    }

    fn dispatch(
        &mut self,
        pipeline: &wgpu::ComputePipeline,
        bind: &wgpu::BindGroup,
        groups: (u32, u32),
    ) {
        let mut pass = self
            .encoder
            .begin_compute_pass(&wgpu::ComputePassDescriptor::default());
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, bind, &[]);
        pass.dispatch_workgroups(groups.0, groups.1, 1);
    }

    fn clear(&mut self, buffer: &wgpu::Buffer, bytes: u64) {
        self.encoder.clear_buffer(buffer, 0, Some(bytes));
    }

    /// Submits everything recorded so far plus copies of `sources` (buffer, word count) into
    /// the staging buffer, waits, and returns the words of each source. The job can go on
    /// recording afterwards (CCL loops on this).
    fn read(&mut self, sources: &[(&wgpu::Buffer, u64)]) -> Result<Vec<Vec<u32>>, GpuError> {
        let mut ranges = Vec::with_capacity(sources.len());
        let mut end = 0u64;
        for &(_, words) in sources {
            let start = end.div_ceil(256) * 256;
            end = start + words * 4;
            ranges.push(start..end);
        }
        let staging = self.buffer(
            "staging",
            end,
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        )?;
        for ((src, _), r) in sources.iter().zip(&ranges) {
            if r.end > r.start {
                self.encoder
                    .copy_buffer_to_buffer(src, 0, &staging, r.start, r.end - r.start);
            }
        }
        let next = self
            .ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("kernel"),
            });
        let encoder = std::mem::replace(&mut self.encoder, next);
        let submission = self.ctx.queue.submit([encoder.finish()]);
        if end == 0 {
            return Ok(vec![Vec::new(); sources.len()]);
        }
        let map_len = end.div_ceil(8) * 8;
        let (tx, rx) = mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, 0..map_len, move |r| {
            let _ = tx.send(r);
        });
        self.ctx
            .device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(submission),
                timeout: Some(POLL_TIMEOUT),
            })
            .map_err(|e| GpuError::Poll(e.to_string()))?;
        match rx.try_recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(GpuError::Map(e.to_string())),
            Err(_) => return Err(GpuError::Map("map callback did not run".into())),
        }
        let out = {
            let view = staging
                .get_mapped_range(0..map_len)
                .map_err(|e| GpuError::Map(e.to_string()))?;
            ranges
                .iter()
                .map(|r| {
                    bytemuck::pod_collect_to_vec::<u8, u32>(&view[r.start as usize..r.end as usize])
                })
                .collect()
        };
        staging.unmap();
        Ok(out)
    }
}

impl Kernels for GpuKernels {
    fn for_crops(&self) -> &dyn Kernels {
        self
    }

    fn name(&self) -> String {
        format!(
            "gpu:{} ({})",
            self.ctx.adapter_info.name, self.ctx.adapter_info.backend
        )
    }

    fn color_planes(&self, rgba: &[u8], width: u32, height: u32) -> ColorPlanes {
        let fallback = || cpu::color::color_planes(rgba, width, height);
        let n = width as u64 * height as u64;
        // A short buffer is the twin's documented panic; let it report that itself.
        if n == 0 || n >= u32::MAX as u64 || (rgba.len() as u64) < n * 4 {
            return fallback();
        }
        self.run(
            "color_planes",
            |job| {
                let input = job.upload("rgba", &[&rgba[..n as usize * 4]])?;
                let out = job.storage("planes", 5 * n * 4)?;
                let u = job.uniform(&[width, height, n as u32, 0])?;
                let bind = job.bind(&self.programs.color, &[&u, &input, &out]);
                let groups = job.groups_2d(width, height)?;
                job.dispatch(self.programs.color.pipeline("main")?, &bind, groups);
                let mut words = job.read(&[(&out, 5 * n)])?.swap_remove(0);
                // Planes come back in order y, u, v, hue, sat: peel them off the back.
                let n = n as usize;
                let mut plane =
                    |k: usize| Plane::from_vec(width, height, words_to_f32(words.split_off(k * n)));
                let (sat, hue, v, u, y) = (plane(4), plane(3), plane(2), plane(1), plane(0));
                Ok(ColorPlanes { y, u, v, hue, sat })
            },
            fallback,
        )
    }

    fn gaussian_blur(&self, p: &Plane, sigma: f32) -> Plane {
        let fallback = || cpu::gaussian::gaussian_blur(p, sigma);
        // NaN counts as "not positive", as in the twin: a copy either way.
        if sigma.is_nan() || sigma <= 0.0 {
            return p.clone();
        }
        let Some(n) = pixels(p.width, p.height, p.data.len()) else {
            return fallback();
        };
        self.run(
            "gaussian_blur",
            |job| {
                let weights = cpu::gaussian::gaussian_weights(sigma);
                let radius = (weights.len() / 2) as u32;
                let w = job.upload_f32("gauss_weights", &[&weights])?;
                let src = job.upload_f32("gauss_src", &[&p.data])?;
                let tmp = job.storage("gauss_tmp", n * 4)?;
                let dst = job.storage("gauss_dst", n * 4)?;
                let u = job.uniform(&[p.width, p.height, radius, 0])?;
                let prog = &self.programs.gaussian;
                let h_bind = job.bind(prog, &[&u, &w, &src, &tmp]);
                let v_bind = job.bind(prog, &[&u, &w, &tmp, &dst]);
                let groups = job.groups_2d(p.width, p.height)?;
                job.dispatch(prog.pipeline("horizontal")?, &h_bind, groups);
                job.dispatch(prog.pipeline("vertical")?, &v_bind, groups);
                let out = job.read(&[(&dst, n)])?.swap_remove(0);
                Ok(Plane::from_vec(p.width, p.height, words_to_f32(out)))
            },
            fallback,
        )
    }

    fn sobel_magnitude(&self, p: &Plane) -> Plane {
        let fallback = || cpu::sobel::sobel_magnitude(p);
        let Some(n) = pixels(p.width, p.height, p.data.len()) else {
            return fallback();
        };
        self.run(
            "sobel_magnitude",
            |job| {
                let src = job.upload_f32("sobel_src", &[&p.data])?;
                let mag = job.storage("sobel_mag", n * 4)?;
                let max_bits = job.storage("sobel_max", 4)?;
                let u = job.uniform(&[p.width, p.height, 0, 0])?;
                let prog = &self.programs.sobel;
                let bind = job.bind(prog, &[&u, &src, &mag, &max_bits]);
                let groups = job.groups_2d(p.width, p.height)?;
                job.clear(&max_bits, 4);
                job.dispatch(prog.pipeline("magnitude")?, &bind, groups);
                job.dispatch(prog.pipeline("normalize")?, &bind, groups);
                let out = job.read(&[(&mag, n)])?.swap_remove(0);
                Ok(Plane::from_vec(p.width, p.height, words_to_f32(out)))
            },
            fallback,
        )
    }

    fn erode(&self, m: &Mask, n: u32) -> Mask {
        self.morphology(m, n, &[MorphOp::Erode])
    }

    fn dilate(&self, m: &Mask, n: u32) -> Mask {
        self.morphology(m, n, &[MorphOp::Dilate])
    }

    /// Both passes in one submission: the intermediate mask never leaves the GPU.
    fn open(&self, m: &Mask, n: u32) -> Mask {
        self.morphology(m, n, &[MorphOp::Erode, MorphOp::Dilate])
    }

    fn close(&self, m: &Mask, n: u32) -> Mask {
        self.morphology(m, n, &[MorphOp::Dilate, MorphOp::Erode])
    }

    fn median(&self, p: &Plane, n: u32) -> Plane {
        let fallback = || cpu::median::median(p, n);
        let radius = n / 2;
        if radius == 0 {
            return p.clone();
        }
        let Some(px) = pixels(p.width, p.height, p.data.len()) else {
            return fallback();
        };
        if radius > MEDIAN_MAX_RADIUS {
            // Outside the contract (n <= 7) but the twin handles it; so do we, on the CPU.
            return fallback();
        }
        self.run(
            "median",
            |job| {
                let src = job.upload_f32("median_src", &[&p.data])?;
                let dst = job.storage("median_dst", px * 4)?;
                let u = job.uniform(&[p.width, p.height, radius, 0])?;
                let bind = job.bind(&self.programs.median, &[&u, &src, &dst]);
                let groups = job.groups_2d(p.width, p.height)?;
                job.dispatch(self.programs.median.pipeline("main")?, &bind, groups);
                let out = job.read(&[(&dst, px)])?.swap_remove(0);
                Ok(Plane::from_vec(p.width, p.height, words_to_f32(out)))
            },
            fallback,
        )
    }

    fn frame_difference(
        &self,
        prev: &Plane,
        cur: &Plane,
        cam: &CameraMotion,
        threshold: f32,
    ) -> Mask {
        let fallback = || cpu::frame_diff::frame_difference(prev, cur, cam, threshold);
        let (Some(n), Some(_)) = (
            pixels(cur.width, cur.height, cur.data.len()),
            pixels(prev.width, prev.height, prev.data.len()),
        ) else {
            return fallback();
        };
        self.run(
            "frame_difference",
            |job| {
                // The twin's own f32 sin_cos, so only per-pixel rounding can differ.
                let (s, c) = cam.theta.sin_cos();
                let identity = cam.alpha == 0.0 && cam.gamma == 0.0;
                let prev_buf = job.upload_f32("diff_prev", &[&prev.data])?;
                let cur_buf = job.upload_f32("diff_cur", &[&cur.data])?;
                let out = job.storage("diff_out", n * 4)?;
                let u = job.uniform(&[
                    cur.width,
                    cur.height,
                    prev.width,
                    prev.height,
                    identity as u32,
                    cam.f.to_bits(),
                    cam.gamma.to_bits(),
                    (cam.alpha * s).to_bits(),
                    (cam.alpha * c).to_bits(),
                    cam.cx.to_bits(),
                    cam.cy.to_bits(),
                    threshold.to_bits(),
                ])?;
                let prog = &self.programs.frame_diff;
                let bind = job.bind(prog, &[&u, &prev_buf, &cur_buf, &out]);
                let groups = job.groups_2d(cur.width, cur.height)?;
                job.dispatch(prog.pipeline("main")?, &bind, groups);
                let words = job.read(&[(&out, n)])?.swap_remove(0);
                Ok(words_to_mask(cur.width, cur.height, &words))
            },
            fallback,
        )
    }

    fn integral_projections(&self, p: &Plane, window: Rect) -> (Vec<f32>, Vec<f32>) {
        let fallback = || cpu::projections::integral_projections(p, window);
        let r = window.clamp_to(p.width, p.height);
        if r.is_empty() {
            return (Vec::new(), Vec::new());
        }
        if pixels(p.width, p.height, p.data.len()).is_none() {
            return fallback();
        }
        let (ww, wh) = (r.width() as u32, r.height() as u32);
        self.run(
            "integral_projections",
            |job| {
                let src = job.upload_f32("proj_src", &[&p.data])?;
                let out = job.storage("proj_out", (ww as u64 + wh as u64) * 4)?;
                let u =
                    job.uniform(&[p.width, p.height, r.left as u32, r.top as u32, ww, wh, 0, 0])?;
                let prog = &self.programs.projections;
                let bind = job.bind(prog, &[&u, &src, &out]);
                let (gr, gc) = (wh.div_ceil(WG_1D), ww.div_ceil(WG_1D));
                job.check_groups(gr.max(gc))?;
                job.dispatch(prog.pipeline("rows")?, &bind, (gr, 1));
                job.dispatch(prog.pipeline("cols")?, &bind, (gc, 1));
                let mut words = job.read(&[(&out, ww as u64 + wh as u64)])?.swap_remove(0);
                let cols = words.split_off(wh as usize);
                Ok((words_to_f32(words), words_to_f32(cols)))
            },
            fallback,
        )
    }

    fn grow_mask(&self, planes: &ColorPlanes, params: &GrowParams, roi: Option<&Mask>) -> Mask {
        let fallback = || cpu::grow::grow_mask(planes, params, roi);
        let (w, h) = (planes.y.width, planes.y.height);
        let len = planes.y.data.len();
        let Some(n) = pixels(w, h, len) else {
            return fallback();
        };
        if planes.u.data.len() != len || planes.v.data.len() != len {
            return fallback();
        }
        self.run(
            "grow_mask",
            |job| {
                let yuv = job.upload_f32(
                    "grow_yuv",
                    &[&planes.y.data, &planes.u.data, &planes.v.data],
                )?;
                let roi_buf = match roi {
                    // Like the twin: ROI pixels beyond a mismatched mask's own data count as 0.
                    Some(r) => {
                        let words: Vec<u32> = (0..n as usize)
                            .map(|i| r.data.get(i).is_some_and(|&b| b != 0) as u32)
                            .collect();
                        job.upload_u32("grow_roi", &words)?
                    }
                    None => job.storage("grow_roi_none", 4)?,
                };
                let out = job.storage("grow_out", n * 4)?;
                let [s0, s1, s2] = params.seed.map(f32::to_bits);
                let [w0, w1, w2] = params.weights.map(f32::to_bits);
                let u = job.uniform(&[
                    w,
                    h,
                    roi.is_some() as u32,
                    0,
                    s0,
                    s1,
                    s2,
                    0,
                    w0,
                    w1,
                    w2,
                    params.threshold.to_bits(),
                ])?;
                let prog = &self.programs.grow;
                let bind = job.bind(prog, &[&u, &yuv, &roi_buf, &out]);
                let groups = job.groups_2d(w, h)?;
                job.dispatch(prog.pipeline("main")?, &bind, groups);
                let words = job.read(&[(&out, n)])?.swap_remove(0);
                Ok(words_to_mask(w, h, &words))
            },
            fallback,
        )
    }

    fn label_components(&self, m: &Mask, eight: bool) -> Components {
        let fallback = || cpu::ccl::label_components(m, eight);
        let Some(n) = pixels(m.width, m.height, m.data.len()) else {
            return fallback();
        };
        self.run(
            "label_components",
            |job| self.ccl(job, m, n, eight),
            fallback,
        )
    }

    fn hough_circles(
        &self,
        p: &Plane,
        window: Rect,
        radii: HoughRadii,
        grad_threshold: f32,
    ) -> Vec<u32> {
        let fallback = || cpu::hough::hough_circles(p, window, radii, grad_threshold);
        let r = window.clamp_to(p.width, p.height);
        if r.is_empty() || radii.count == 0 || pixels(p.width, p.height, p.data.len()).is_none() {
            return fallback();
        }
        let (ww, wh) = (r.width() as u32, r.height() as u32);
        let cells = ww as u64 * wh as u64 * radii.count as u64;
        self.run(
            "hough_circles",
            |job| {
                let src = job.upload_f32("hough_src", &[&p.data])?;
                let acc = job.storage("hough_acc", cells * 4)?;
                job.clear(&acc, cells * 4);
                let u = job.uniform(&[
                    p.width,
                    p.height,
                    r.left as u32,
                    r.top as u32,
                    ww,
                    wh,
                    radii.count,
                    0,
                    radii.r_min.to_bits(),
                    radii.r_step.to_bits(),
                    grad_threshold.to_bits(),
                    0,
                ])?;
                let prog = &self.programs.hough;
                let bind = job.bind(prog, &[&u, &src, &acc]);
                let groups = job.groups_2d(ww, wh)?;
                job.dispatch(prog.pipeline("vote")?, &bind, groups);
                Ok(job.read(&[(&acc, cells)])?.swap_remove(0))
            },
            fallback,
        )
    }

    fn score_probes(&self, fields: &FieldStack, batch: &ProbeBatch) -> Vec<SlotSum> {
        let fallback = || cpu::probes::score_probes(fields, batch);
        let n = batch.candidates();
        let consistent = fields.width > 0
            && fields.height > 0
            && fields.data.len() == (fields.width * fields.height * fields.layers) as usize
            && batch.slots > 0
            && batch.slots <= crate::gpu::types::MAX_SLOTS
            && batch.starts.windows(2).all(|w| w[0] <= w[1])
            && batch
                .starts
                .last()
                .is_some_and(|&e| e as usize == batch.probes.len());
        if n == 0 || batch.probes.is_empty() || !consistent {
            return fallback();
        }
        let slots = batch.slots as u64;
        let words = n as u64 * slots * 3;
        self.run(
            "score_probes",
            |job| {
                let f = job.upload_f32("probe_fields", &[&fields.data])?;
                let pr = job.upload("probe_list", &[bytemuck::cast_slice(&batch.probes)])?;
                let st = job.upload_u32("probe_starts", &batch.starts)?;
                let out = job.storage("probe_out", words * 4)?;
                let limit = job.max_groups();
                let prog = &self.programs.probes;
                let mut first = 0u32;
                // One uniform a call: batches over the per-dimension group limit go as
                // separate submissions.
                let mut result = Vec::with_capacity(words as usize);
                while (first as usize) < n {
                    let count = ((n - first as usize) as u32).min(limit);
                    let u = job.uniform(&[
                        fields.width,
                        fields.height,
                        fields.layers,
                        batch.slots,
                        n as u32,
                        first,
                        0,
                        0,
                    ])?;
                    let bind = job.bind(prog, &[&u, &f, &pr, &st, &out]);
                    job.dispatch(prog.pipeline("main")?, &bind, (count, 1));
                    let part = job.read(&[(&out, words)])?.swap_remove(0);
                    let a = first as usize * batch.slots as usize * 3;
                    let b = (first as usize + count as usize) * batch.slots as usize * 3;
                    result.extend_from_slice(&part[a..b]);
                    first += count;
                }
                Ok(result
                    .chunks_exact(3)
                    .map(|t| SlotSum {
                        n: f32::from_bits(t[0]),
                        sum: f32::from_bits(t[1]),
                        sum_sq: f32::from_bits(t[2]),
                    })
                    .collect())
            },
            fallback,
        )
    }

    fn relax_dm(&self, mesh: &SpringMesh, params: &DmParams) -> Relaxed {
        let fallback = || cpu::relax::dm(mesh, params);
        if mesh.is_empty() || !mesh.is_consistent() {
            return fallback();
        }
        let mut u = relax_uniform(mesh, params.k1, params.k2, params.max_steps, 0);
        u[8] = params.mass.to_bits();
        u[9] = params.damping.to_bits();
        u[10] = params.dt.to_bits();
        u[11] = params.v_threshold.to_bits();
        u[12] = params.a_threshold.to_bits();
        self.run(
            "relax_dm",
            |job| self.relax(job, mesh, &mesh.positions, &[], &u, "dm_main"),
            fallback,
        )
    }

    fn relax_eom(
        &self,
        mesh: &SpringMesh,
        start: &[[f32; 2]],
        colours: &ColourSets,
        params: &EomParams,
    ) -> Relaxed {
        let fallback =
            || cpu::relax::eom_coloured(mesh, start, &colours.offsets, &colours.order, params);
        let n = mesh.len();
        let in_range = colours.order.iter().all(|&i| (i as usize) < n)
            && colours.offsets.windows(2).all(|w| w[0] <= w[1])
            && colours.offsets.last().map(|&e| e as usize) == Some(colours.order.len());
        if mesh.is_empty() || !mesh.is_consistent() || start.len() != n || !in_range {
            return fallback();
        }
        let c = colours.offsets.len().saturating_sub(1) as u32;
        let mut u = relax_uniform(mesh, params.k1, params.k2, params.max_rounds, c);
        u[13] = params.force_threshold.to_bits();
        u[14] = params.max_step.to_bits();
        let list = [&colours.offsets[..], &colours.order[..]].concat();
        self.run(
            "relax_eom",
            |job| self.relax(job, mesh, start, &list, &u, "eom_main"),
            fallback,
        )
    }

    fn warp_texture(
        &self,
        rgba: &[u8],
        width: u32,
        height: u32,
        vertices: &[[f32; 2]],
        samples: &[WarpSample],
    ) -> Vec<[f32; 3]> {
        let fallback = || cpu::texture::warp_texture(rgba, width, height, vertices, samples);
        let n = width as u64 * height as u64;
        let words = samples.len() as u64 * 3;
        // An empty or short frame blanks every sample: the twin's answer, no dispatch needed.
        if samples.is_empty()
            || n == 0
            || n >= u32::MAX as u64
            || (rgba.len() as u64) < n * 4
            || words >= u32::MAX as u64
            || vertices.len() as u64 >= u32::MAX as u64
        {
            return fallback();
        }
        self.run(
            "warp_texture",
            |job| {
                let frame = job.upload("warp_rgba", &[&rgba[..n as usize * 4]])?;
                let verts = job.upload("warp_vertices", &[bytemuck::cast_slice(vertices)])?;
                let table = job.upload("warp_samples", &[bytemuck::cast_slice(samples)])?;
                let out = job.storage("warp_out", words * 4)?;
                let u =
                    job.uniform(&[width, height, samples.len() as u32, vertices.len() as u32])?;
                // 1-D workgroups on a 2-D grid (see `warp.wgsl`).
                let groups = (samples.len() as u64).div_ceil(WG_1D as u64);
                let gx = groups.min(job.max_groups() as u64);
                let gy = groups.div_ceil(gx);
                job.check_groups(gy.min(u32::MAX as u64) as u32)?;
                let prog = &self.programs.warp;
                let bind = job.bind(prog, &[&u, &frame, &verts, &table, &out]);
                job.dispatch(prog.pipeline("main")?, &bind, (gx as u32, gy as u32));
                let out = job.read(&[(&out, words)])?.swap_remove(0);
                Ok(out
                    .chunks_exact(3)
                    .map(|t| [t[0], t[1], t[2]].map(f32::from_bits))
                    .collect())
            },
            fallback,
        )
    }

    fn blend_patches(
        &self,
        base: &[u8],
        width: u32,
        height: u32,
        patches: &[Patch],
        params: &BlendParams,
    ) -> Vec<u8> {
        let fallback = || cpu::texture::blend_patches(base, width, height, patches, params);
        let valid: Vec<&Patch> = patches
            .iter()
            .filter(|p| cpu::texture::patch_is_valid(p))
            .collect();
        let texel_count: u64 = valid.iter().map(|p| p.rgb.len() as u64).sum();
        // A mismatched base comes back as is, and without a valid patch nothing is touched:
        // the twin answers those without a dispatch.
        if pixels(width, height, base.len() / 4).is_none()
            || !base.len().is_multiple_of(4)
            || valid.is_empty()
            || texel_count * 3 >= u32::MAX as u64
        {
            return fallback();
        }
        let mut headers = Vec::with_capacity(valid.len() * 8);
        let mut offset = 0u32;
        for p in &valid {
            let [x0, y0, x1, y1] = p.rect.map(f32::to_bits);
            headers.extend_from_slice(&[x0, y0, x1, y1, p.size[0], p.size[1], offset, 0]);
            offset += p.rgb.len() as u32;
        }
        let smooth = params.gaussian && params.smooth_border;
        // Only the patches' reach can change (as in the twin): dispatch and read back that.
        let (xs, ys) = cpu::texture::reach_box(&valid, width, height, params);
        let (bw, bh) = (xs.len() as u32, ys.len() as u32);
        if bw == 0 || bh == 0 {
            return fallback();
        }
        let nb = bw as u64 * bh as u64;
        self.run(
            "blend_patches",
            |job| {
                let src = job.upload("blend_base", &[base])?;
                let head = job.upload_u32("blend_headers", &headers)?;
                let parts: Vec<&[u8]> = valid
                    .iter()
                    .map(|p| bytemuck::cast_slice(&p.rgb[..]))
                    .collect();
                let tex = job.upload("blend_texels", &parts)?;
                let mid = job.storage("blend_mid", nb * 4)?;
                let band = job.storage("blend_band", nb * 4)?;
                // Written only by the smoothing pass; a placeholder binding without it.
                let out = if smooth {
                    job.storage("blend_out", nb * 4)?
                } else {
                    job.storage("blend_out_none", 4)?
                };
                let u = job.uniform(&[
                    width,
                    height,
                    valid.len() as u32,
                    params.gaussian as u32,
                    params.sigma.to_bits(),
                    params.c.to_bits(),
                    params.band.to_bits(),
                    params.spread.to_bits(),
                    xs.start,
                    ys.start,
                    bw,
                    bh,
                ])?;
                let prog = &self.programs.blend;
                let bind = job.bind(prog, &[&u, &src, &head, &tex, &mid, &band, &out]);
                let groups = job.groups_2d(bw, bh)?;
                job.dispatch(prog.pipeline("blend_main")?, &bind, groups);
                let result = if smooth {
                    job.dispatch(prog.pipeline("smooth_band")?, &bind, groups);
                    &out
                } else {
                    &mid
                };
                let words = job.read(&[(result, nb)])?.swap_remove(0);
                let boxed: &[u8] = bytemuck::cast_slice::<u32, u8>(&words);
                let mut px = base.to_vec();
                let row = bw as usize * 4;
                for (j, y) in ys.clone().enumerate() {
                    let at = (y as usize * width as usize + xs.start as usize) * 4;
                    px[at..at + row].copy_from_slice(&boxed[j * row..(j + 1) * row]);
                }
                Ok(px)
            },
            fallback,
        )
    }

    /// The whole graph in one submission (`net_dispatch`); the weights are uploaded on the
    /// graph's first call and kept.
    fn run_net(&self, net: &Graph, input: &[f32]) -> anyhow::Result<Vec<Vec<f32>>> {
        let want = net.input_shape().len();
        anyhow::ensure!(
            input.len() == want,
            "network input has {} values, expected {want}",
            input.len()
        );
        let nets = || self.nets.lock().unwrap_or_else(|e| e.into_inner());
        self.run(
            "run_net",
            |job| {
                let cached = nets().get(&net.id()).cloned();
                let gpu_net = match cached {
                    Some(n) => n,
                    None => {
                        let n = Arc::new(NetOnGpu::load(&self.ctx, &self.programs.net, net)?);
                        nets().insert(net.id(), n.clone());
                        n
                    }
                };
                gpu_net.record(&self.ctx.queue, &mut job.encoder, input)?;
                let words = job.read(&gpu_net.outputs())?;
                Ok(Ok(words.into_iter().map(words_to_f32).collect()))
            },
            || {
                // A failed call may have left the graph's buffers half written or its upload
                // incomplete: the next call uploads it again.
                nets().remove(&net.id());
                net.run(input)
            },
        )
    }
}

/// The 16 words of `relax.wgsl`'s Params, DM/EOM-specific ones zero.
fn relax_uniform(mesh: &SpringMesh, k1: f32, k2: f32, rounds: u32, colours: u32) -> Vec<u32> {
    let mut u = vec![0u32; 20];
    u[0] = mesh.len() as u32;
    u[1] = mesh.field.width;
    u[2] = mesh.field.height;
    u[3] = rounds;
    u[4] = mesh.field_origin[0].to_bits();
    u[5] = mesh.field_origin[1].to_bits();
    u[6] = k1.to_bits();
    u[7] = k2.to_bits();
    u[15] = colours;
    u
}

impl GpuKernels {
    /// One relaxation dispatch: a single workgroup runs every step (see `relax.wgsl`).
    #[allow(clippy::too_many_arguments)]
    fn relax(
        &self,
        job: &mut Job,
        mesh: &SpringMesh,
        start: &[[f32; 2]],
        list: &[u32],
        uniform: &[u32],
        entry: &str,
    ) -> Result<Relaxed, GpuError> {
        let n = mesh.len() as u64;
        // Zero-length bindings are invalid; the DM reads no colour list.
        let list = if list.is_empty() { &[0u32][..] } else { list };
        let prog = &self.programs.relax;
        let u = job.uniform(uniform)?;
        let pos = job.upload("relax_pos", &[bytemuck::cast_slice(start)])?;
        let scratch = job.storage("relax_scratch", n * 8)?;
        let vel = job.upload_u32("relax_vel", &vec![0u32; 2 * n as usize])?;
        let fixed = job.upload_u32("relax_fixed", &mesh.fixed)?;
        let offsets = job.upload_u32("relax_offsets", &mesh.offsets)?;
        let nbr = job.upload_u32("relax_nbr", &mesh.neighbours)?;
        let rest = job.upload_f32("relax_rest", &[&mesh.rest])?;
        let dist = job.upload_f32("relax_dist", &[&mesh.feature_distance])?;
        let field = job.upload_f32("relax_field", &[&mesh.field.data])?;
        let colour = job.upload_u32("relax_colours", list)?;
        let st = job.upload_u32("relax_stats", &[0, 0])?;
        // x, y, stiffness, padding: a vec4 a node.
        let anchors: Vec<f32> = mesh
            .anchors
            .iter()
            .zip(&mesh.anchor_stiffness)
            .flat_map(|(a, &k)| [a[0], a[1], k, 0.0])
            .collect();
        let anchors = job.upload_f32("relax_anchors", &[&anchors])?;
        let bind = job.bind(
            prog,
            &[
                &u, &pos, &scratch, &vel, &fixed, &offsets, &nbr, &rest, &dist, &field, &colour,
                &st, &anchors,
            ],
        );
        job.dispatch(prog.pipeline(entry)?, &bind, (1, 1));
        let mut out = job.read(&[(&pos, 2 * n), (&st, 2)])?;
        let words = std::mem::take(&mut out[0]);
        let positions = words
            .chunks_exact(2)
            .map(|w| [f32::from_bits(w[0]), f32::from_bits(w[1])])
            .collect();
        Ok(Relaxed {
            positions,
            iterations: out[1].first().copied().unwrap_or(0),
            moves: out[1].get(1).copied().unwrap_or(0),
        })
    }

    fn ccl(&self, job: &mut Job, m: &Mask, n: u64, eight: bool) -> Result<Components, GpuError> {
        let prog = &self.programs.ccl;
        let (w, h) = (m.width, m.height);
        let mask = job.upload_u32("ccl_mask", &mask_words(m))?;
        let labels = job.storage("ccl_labels", n * 4)?;
        let ctl = job.storage("ccl_ctl", 3 * 4)?;
        let stats = job.storage("ccl_stats", n * CCL_STRIDE * 4)?;
        // Sized after the root count is known; a placeholder binding until then.
        let mut records = job.storage("ccl_records_none", 4)?;
        let params = |capacity: u32| [w, h, eight as u32, capacity];
        let u = job.uniform(&params(0))?;
        let groups = job.groups_2d(w, h)?;
        let mut bind = job.bind(prog, &[&u, &mask, &labels, &ctl, &stats, &records]);

        job.dispatch(prog.pipeline("init")?, &bind, groups);
        // Every round moves a component's minimum at least one pixel further, so n rounds
        // always suffice; the cap only guards against a broken device looping forever.
        let cap = n + 2;
        let (mut rounds, mut batch) = (0u64, 2u64);
        loop {
            for _ in 1..batch {
                job.dispatch(prog.pipeline("propagate")?, &bind, groups);
                job.dispatch(prog.pipeline("jump")?, &bind, groups);
            }
            // Only the batch's last round reports: if it changed nothing, it is a fixed point.
            job.clear(&ctl, 4);
            job.dispatch(prog.pipeline("propagate")?, &bind, groups);
            job.dispatch(prog.pipeline("jump")?, &bind, groups);
            rounds += batch;
            let flag = job.read(&[(&ctl, 1)])?;
            if flag[0][0] == 0 {
                break;
            }
            if rounds >= cap {
                return Err(GpuError::NoConvergence(rounds));
            }
            batch = (batch * 2).min(CCL_MAX_BATCH).min(cap - rounds).max(1);
        }
        tracing::trace!("gpu ccl {w}x{h}: {rounds} rounds");

        job.clear(&ctl, 3 * 4);
        job.dispatch(prog.pipeline("stats_init")?, &bind, groups);
        job.dispatch(prog.pipeline("accumulate")?, &bind, groups);
        let roots = job.read(&[(&ctl, 3)])?[0][1];

        let mut blobs = Vec::with_capacity(roots as usize);
        let label_words = if roots == 0 {
            job.read(&[(&labels, n)])?.swap_remove(0)
        } else {
            records = job.storage("ccl_records", roots as u64 * CCL_RECORD as u64 * 4)?;
            let u = job.uniform(&params(roots))?;
            bind = job.bind(prog, &[&u, &mask, &labels, &ctl, &stats, &records]);
            job.dispatch(prog.pipeline("compact")?, &bind, groups);
            let mut out = job.read(&[
                (&labels, n),
                (&records, roots as u64 * CCL_RECORD as u64),
                (&ctl, 3),
            ])?;
            if out[2][2] != roots {
                return Err(GpuError::Internal(format!(
                    "ccl compaction wrote {} of {roots} roots",
                    out[2][2]
                )));
            }
            for r in out[1].chunks_exact(CCL_RECORD) {
                let area = r[1];
                let sx = r[2] as u64 | (r[3] as u64) << 32;
                let sy = r[4] as u64 | (r[5] as u64) << 32;
                blobs.push(Blob {
                    label: r[0],
                    area,
                    cx: (sx as f64 / area as f64) as f32,
                    cy: (sy as f64 / area as f64) as f32,
                    bbox: Rect::new(r[6] as i32, r[7] as i32, r[8] as i32, r[9] as i32),
                });
            }
            out.swap_remove(0)
        };
        blobs.sort_unstable_by_key(|b| b.label);
        Ok(Components {
            width: w,
            height: h,
            labels: label_words,
            blobs,
        })
    }
}
