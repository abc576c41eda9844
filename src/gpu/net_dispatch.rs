//! A tensor graph (`cpu::net::Graph`, the face-mesh network) on the WGSL kernels
//! `net_conv`, `net_depthwise`, `net_eltwise` and `net_pool`.
//!
//! Everything a crop does not change is made once per graph (`NetOnGpu::load`): the weights
//! in one storage buffer, every operator's parameters in one uniform buffer, the activations
//! in buffers assigned by liveness as the CPU graph reuses its own (a tensor's buffer is free
//! again once its `last_use` operator has run), and one bind group per operator. A crop is
//! then one upload, one compute pass of all the operators in order, and one read-back of the
//! outputs.

use std::num::NonZeroU64;

use super::context::{GpuContext, GpuError};
use super::cpu::net::graph::{Kernel, Op};
use super::cpu::net::{Graph, Shape};
use super::dispatch::{Bind, Program};

/// Output channels one `net_conv.wgsl` invocation computes (two vec4s); the weights' output
/// axis is padded to a multiple of this.
const CONV_OC: usize = 8;
/// Output pixels one `net_conv.wgsl` invocation computes.
const CONV_PX: usize = 4;
/// Invocations per workgroup of `net_conv.wgsl`.
const WG: u32 = 64;
/// Words of one operator's parameters (the largest `Params` struct is 12).
const PARAM_WORDS: usize = 16;

/// The net shaders' pipelines, compiled with the other kernels.
pub(super) struct NetPrograms {
    conv: Program,
    depthwise: Program,
    eltwise: Program,
    pool: Program,
}

impl NetPrograms {
    pub(super) fn new(device: &wgpu::Device) -> Self {
        use Bind::{Read as R, ReadWrite as W, Uniform as U};
        Self {
            conv: Program::new(
                device,
                "net_conv.wgsl",
                include_str!("shaders/net_conv.wgsl"),
                &[U, R, R, R, R, R, W],
                &["main"],
            ),
            depthwise: Program::new(
                device,
                "net_depthwise.wgsl",
                include_str!("shaders/net_depthwise.wgsl"),
                &[U, R, R, R, W],
                &["main"],
            ),
            eltwise: Program::new(
                device,
                "net_eltwise.wgsl",
                include_str!("shaders/net_eltwise.wgsl"),
                &[U, R, R, W],
                &["prelu", "add", "pad_channels"],
            ),
            pool: Program::new(
                device,
                "net_pool.wgsl",
                include_str!("shaders/net_pool.wgsl"),
                &[U, R, W],
                &["maxpool"],
            ),
        }
    }
}

/// One operator, ready to dispatch.
struct Step {
    pipeline: wgpu::ComputePipeline,
    bind: wgpu::BindGroup,
    groups: (u32, u32, u32),
}

/// A graph's weights, buffers and bind groups on one device.
pub(super) struct NetOnGpu {
    input: wgpu::Buffer,
    input_len: usize,
    steps: Vec<Step>,
    /// The graph's outputs in file order: buffer and value count.
    outputs: Vec<(wgpu::Buffer, u64)>,
}

/// Where an operator's binding points: an activation buffer, or a range (offset, values) of
/// the weight arena.
#[derive(Clone, Copy)]
enum Src {
    Slot(usize),
    Arena(usize, usize),
}

/// Values laid out back to back for one buffer, each part starting at a binding-aligned
/// offset.
struct Arena<T> {
    data: Vec<T>,
    /// Alignment in values.
    align: usize,
}

impl<T: Copy + Default> Arena<T> {
    fn new(align_bytes: u32) -> Self {
        let align = (align_bytes as usize / std::mem::size_of::<T>()).max(1);
        Self {
            data: Vec::new(),
            align,
        }
    }

    /// Appends `values` (padded with defaults to `len`, at least one); their (offset, len).
    fn push(&mut self, values: &[T], len: usize) -> (usize, usize) {
        let len = len.max(values.len()).max(1);
        let at = self.data.len().div_ceil(self.align) * self.align;
        self.data.resize(at, T::default());
        self.data.extend_from_slice(values);
        self.data.resize(at + len, T::default());
        (at, len)
    }
}

/// Activation buffers by liveness: each tensor takes a free buffer (the smallest that holds
/// it, else the largest, grown) when its operator runs, and gives it back after its last
/// reader, never before its own writer has taken its output, so no operator reads the buffer
/// it writes.
fn plan_slots(graph: &Graph) -> (Vec<usize>, Vec<usize>) {
    let shapes = graph.shapes();
    let last_use = graph.last_use();
    let mut slot_of = vec![usize::MAX; shapes.len()];
    let mut sizes: Vec<usize> = Vec::new();
    let mut free: Vec<usize> = Vec::new();
    let take = |len: usize, sizes: &mut Vec<usize>, free: &mut Vec<usize>| {
        let fits = free
            .iter()
            .copied()
            .filter(|&s| sizes[s] >= len)
            .min_by_key(|&s| sizes[s]);
        let largest = free.iter().copied().max_by_key(|&s| sizes[s]);
        match fits.or(largest) {
            Some(s) => {
                free.retain(|&f| f != s);
                sizes[s] = sizes[s].max(len);
                s
            }
            None => {
                sizes.push(len);
                sizes.len() - 1
            }
        }
    };
    slot_of[graph.input()] = take(shapes[graph.input()].len(), &mut sizes, &mut free);
    for (n, op) in graph.ops().iter().enumerate() {
        let done: Vec<usize> = op
            .inputs()
            .filter(|&t| last_use[t] == n)
            .map(|t| slot_of[t])
            .collect();
        let out = op.output();
        slot_of[out] = take(shapes[out].len(), &mut sizes, &mut free);
        for s in done {
            if !free.contains(&s) {
                free.push(s);
            }
        }
    }
    (slot_of, sizes)
}

/// How an operator's invocations are laid out.
#[derive(Clone, Copy)]
enum Invocations {
    /// One dimension, folded into a second past the device's per-dimension limit (the
    /// shader indexes `x + y * groups.x * 64`).
    Linear(usize),
    /// One a value of this shape, as (channel, column, row) in 16 x 4 x 1 workgroups.
    Grid(Shape),
    /// One per 4 channels x 4 columns of this shape, as (channel quad, column quad, row) in
    /// 8 x 8 x 1 workgroups.
    Quads(Shape),
}
use Invocations::{Grid, Linear, Quads};

fn groups(inv: Invocations, max: u32) -> Result<(u32, u32, u32), GpuError> {
    let max = max.max(1) as usize;
    let g = match inv {
        Linear(n) => {
            let n = n.div_ceil(WG as usize).max(1);
            if n <= max {
                (n, 1, 1)
            } else {
                (max, n.div_ceil(max), 1)
            }
        }
        Grid(s) => (s.c.div_ceil(16), s.w.div_ceil(4), s.h),
        Quads(s) => (s.c.div_ceil(4 * 8), s.w.div_ceil(4 * 8), s.h),
    };
    let largest = g.0.max(g.1).max(g.2);
    if largest > max {
        return Err(GpuError::TooLarge {
            what: "net workgroup count",
            bytes: largest as u64,
            limit: max as u64,
        });
    }
    Ok((g.0 as u32, g.1 as u32, g.2 as u32))
}

/// A conv's weights as `net_conv.wgsl` reads them: [tap][in][out_pad], bias padded too.
fn conv_weights(kn: &Kernel, cin: usize, cout: usize) -> (Vec<f32>, Vec<f32>, usize) {
    let pad = cout.div_ceil(CONV_OC) * CONV_OC;
    let rows = kn.k * kn.k * cin;
    let mut w = vec![0f32; rows * pad];
    for (r, src) in kn.w.chunks_exact(cout).enumerate().take(rows) {
        w[r * pad..r * pad + cout].copy_from_slice(src);
    }
    let mut b = kn.b.clone();
    b.resize(pad, 0.0);
    (w, b, pad)
}

/// `len` 32-bit values of `buffer` from value `offset`, as a binding.
fn range(buffer: &wgpu::Buffer, offset: usize, len: usize) -> wgpu::BindingResource<'_> {
    wgpu::BindingResource::Buffer(wgpu::BufferBinding {
        buffer,
        offset: (offset * 4) as u64,
        size: NonZeroU64::new((len * 4) as u64),
    })
}

fn padded(v: &[f32], len: usize) -> Vec<f32> {
    let mut v = v.to_vec();
    v.resize(len, 0.0);
    v
}

/// What one operator binds and dispatches: (program, entry point, bindings after the
/// uniform, its parameters' offset, invocations); its weights appended to `arena`.
type Plan<'p> = (&'p Program, &'static str, Vec<Src>, usize, Invocations);

fn plan_op<'p>(
    programs: &'p NetPrograms,
    op: &Op,
    shapes: &[Shape],
    slot_of: &[usize],
    arena: &mut Arena<f32>,
    params: &mut Arena<u32>,
    dummy: (usize, usize),
) -> Plan<'p> {
    let slot = |t: usize| Src::Slot(slot_of[t]);
    let so = shapes[op.output()];
    let mut param = |words: &[u32]| params.push(words, PARAM_WORDS).0;
    match op {
        Op::Conv {
            x,
            kernel,
            residual,
            prelu,
            out,
        } => {
            let si = shapes[*x];
            let (w, b, pad) = conv_weights(kernel, si.c, so.c);
            let (wo, wl) = arena.push(&w, w.len());
            let (bo, bl) = arena.push(&b, pad);
            let alpha = match prelu {
                Some(a) => {
                    let (o, l) = arena.push(&padded(a, pad), pad);
                    Src::Arena(o, l)
                }
                None => Src::Arena(dummy.0, dummy.1),
            };
            let res = residual.map_or(Src::Arena(dummy.0, dummy.1), slot);
            let flags = residual.is_some() as u32 | (prelu.is_some() as u32) << 1;
            let oc_blocks = pad / CONV_OC;
            let words = [
                si.h,
                si.w,
                si.c,
                so.h,
                so.w,
                so.c,
                kernel.k,
                kernel.stride,
                kernel.pad.0,
                kernel.pad.1,
                flags as usize,
                oc_blocks,
            ]
            .map(|v| v as u32);
            let binds = vec![
                slot(*x),
                Src::Arena(wo, wl),
                Src::Arena(bo, bl),
                alpha,
                res,
                slot(*out),
            ];
            let inv = oc_blocks * (so.h * so.w).div_ceil(CONV_PX);
            (&programs.conv, "main", binds, param(&words), Linear(inv))
        }
        Op::DwConv { x, kernel, out } => {
            let si: Shape = shapes[*x];
            let (wo, wl) = arena.push(&kernel.w, kernel.w.len());
            let (bo, bl) = arena.push(&kernel.b, kernel.b.len());
            let words = [
                si.h,
                si.w,
                si.c,
                so.h,
                so.w,
                kernel.k,
                kernel.stride,
                kernel.pad.0,
                kernel.pad.1,
            ]
            .map(|v| v as u32);
            let binds = vec![slot(*x), Src::Arena(wo, wl), Src::Arena(bo, bl), slot(*out)];
            (&programs.depthwise, "main", binds, param(&words), Quads(so))
        }
        Op::Prelu { x, alpha, out } => {
            let (ao, al) = arena.push(alpha, alpha.len());
            let words = [so.c, so.w, so.h, 0, 0].map(|v| v as u32);
            let binds = vec![slot(*x), Src::Arena(ao, al), slot(*out)];
            (&programs.eltwise, "prelu", binds, param(&words), Grid(so))
        }
        Op::Add { a, b, out } => {
            let words = [so.c, so.w, so.h, 0, 0].map(|v| v as u32);
            let binds = vec![slot(*a), slot(*b), slot(*out)];
            (&programs.eltwise, "add", binds, param(&words), Grid(so))
        }
        Op::PadChannels { x, before, out } => {
            let si = shapes[*x];
            let words = [so.c, so.w, so.h, si.c, *before].map(|v| v as u32);
            let binds = vec![slot(*x), Src::Arena(dummy.0, dummy.1), slot(*out)];
            let p = param(&words);
            (&programs.eltwise, "pad_channels", binds, p, Grid(so))
        }
        Op::MaxPool { x, k, stride, out } => {
            let si = shapes[*x];
            let words = [si.w, si.c, so.h, so.w, *k, *stride].map(|v| v as u32);
            let binds = vec![slot(*x), slot(*out)];
            (&programs.pool, "maxpool", binds, param(&words), Grid(so))
        }
    }
}

impl NetOnGpu {
    /// Uploads `graph` and records what each of its operators binds.
    pub(super) fn load(
        ctx: &GpuContext,
        programs: &NetPrograms,
        graph: &Graph,
    ) -> Result<Self, GpuError> {
        let limits = &ctx.limits;
        let shapes = graph.shapes();
        let (slot_of, sizes) = plan_slots(graph);
        let mut arena = Arena::<f32>::new(limits.min_storage_buffer_offset_alignment);
        // What an absent residual or a pad's unused operand binds: never read.
        let dummy = arena.push(&[0.0; 4], 4);
        let mut params = Arena::<u32>::new(limits.min_uniform_buffer_offset_alignment);
        let mut plans: Vec<Plan> = Vec::new();
        for op in graph.ops() {
            let plan = plan_op(
                programs,
                op,
                shapes,
                &slot_of,
                &mut arena,
                &mut params,
                dummy,
            );
            plans.push(plan);
        }

        let device = &ctx.device;
        let check = |what: &'static str, bytes: u64| {
            let limit = limits
                .max_storage_buffer_binding_size
                .min(limits.max_buffer_size);
            if bytes > limit {
                return Err(GpuError::TooLarge { what, bytes, limit });
            }
            Ok(())
        };
        let storage = |label: &'static str, bytes: u64, usage: wgpu::BufferUsages| {
            check(label, bytes)?;
            Ok::<_, GpuError>(device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: bytes.max(16).div_ceil(16) * 16,
                usage: wgpu::BufferUsages::STORAGE | usage,
                mapped_at_creation: false,
            }))
        };
        let weights = storage(
            "net weights",
            (arena.data.len() * 4) as u64,
            wgpu::BufferUsages::COPY_DST,
        )?;
        ctx.queue
            .write_buffer(&weights, 0, bytemuck::cast_slice(&arena.data));
        let uniforms = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("net params"),
            size: ((params.data.len() * 4) as u64).max(16),
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        ctx.queue
            .write_buffer(&uniforms, 0, bytemuck::cast_slice(&params.data));
        let slots = sizes
            .iter()
            .map(|&len| {
                storage(
                    "net activation",
                    (len * 4) as u64,
                    wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
                )
            })
            .collect::<Result<Vec<_>, _>>()?;

        let max = limits.max_compute_workgroups_per_dimension;
        let mut steps = Vec::with_capacity(plans.len());
        for (program, entry, binds, param_at, invocations) in plans {
            let mut entries = vec![wgpu::BindGroupEntry {
                binding: 0,
                resource: range(&uniforms, param_at, PARAM_WORDS),
            }];
            for (i, src) in binds.iter().enumerate() {
                let resource = match *src {
                    Src::Slot(s) => slots[s].as_entire_binding(),
                    Src::Arena(o, l) => range(&weights, o, l),
                };
                entries.push(wgpu::BindGroupEntry {
                    binding: i as u32 + 1,
                    resource,
                });
            }
            let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(entry),
                layout: &program.layout,
                entries: &entries,
            });
            steps.push(Step {
                pipeline: program.pipeline(entry)?.clone(),
                bind,
                groups: groups(invocations, max)?,
            });
        }
        let outputs = graph
            .outputs()
            .iter()
            .map(|&o| (slots[slot_of[o]].clone(), shapes[o].len() as u64))
            .collect();
        Ok(Self {
            input: slots[slot_of[graph.input()]].clone(),
            input_len: shapes[graph.input()].len(),
            steps,
            outputs,
        })
    }

    /// Queues the input's upload and records every operator into `encoder`; the outputs are
    /// then `outputs()`.
    pub(super) fn record(
        &self,
        queue: &wgpu::Queue,
        encoder: &mut wgpu::CommandEncoder,
        input: &[f32],
    ) -> Result<(), GpuError> {
        if input.len() != self.input_len {
            return Err(GpuError::Internal(format!(
                "net input of {} values, expected {}",
                input.len(),
                self.input_len
            )));
        }
        queue.write_buffer(&self.input, 0, bytemuck::cast_slice(input));
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("net"),
            timestamp_writes: None,
        });
        for s in &self.steps {
            pass.set_pipeline(&s.pipeline);
            pass.set_bind_group(0, &s.bind, &[]);
            pass.dispatch_workgroups(s.groups.0, s.groups.1, s.groups.2);
        }
        Ok(())
    }

    /// The output buffers and their value counts, in the graph's file order.
    pub(super) fn outputs(&self) -> Vec<(&wgpu::Buffer, u64)> {
        self.outputs.iter().map(|(b, n)| (b, *n)).collect()
    }
}
