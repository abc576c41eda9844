//! The wgpu textured-mesh renderer (offscreen): `mesh.wgsl` pulls the triangles' vertices from
//! storage buffers, depth-tests with Depth32Float and samples the texture with a linear,
//! clamp-to-edge sampler; the background is uploaded as the target's first contents.

use std::sync::{mpsc, Arc};
use std::time::Duration;

use image::RgbaImage;

use super::{MeshDraw, Rendered};
use crate::gpu::{GpuContext, GpuError};

const SHADER: &str = include_str!("mesh.wgsl");
const COLOR: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const DEPTH: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

pub struct MeshRenderer {
    ctx: Arc<GpuContext>,
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
}

impl std::fmt::Debug for MeshRenderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MeshRenderer")
            .field("adapter", &self.ctx.adapter_info.name)
            .finish_non_exhaustive()
    }
}

impl MeshRenderer {
    pub fn new(ctx: Arc<GpuContext>) -> Result<Self, GpuError> {
        let (built, error) =
            crate::gpu::dispatch::capture_errors(&ctx.device, || Self::build(&ctx.device));
        if let Some(e) = error {
            return Err(e.into());
        }
        let (pipeline, layout, sampler) = built;
        Ok(Self {
            ctx,
            pipeline,
            layout,
            sampler,
        })
    }

    fn build(
        device: &wgpu::Device,
    ) -> (wgpu::RenderPipeline, wgpu::BindGroupLayout, wgpu::Sampler) {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("mesh.wgsl"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let storage = |binding| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::VERTEX,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only: true },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("mesh"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::VERTEX,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
                storage(1),
                storage(2),
                storage(3),
                texture_entry(4),
                sampler_entry(5),
            ],
        });
        let depth = wgpu::DepthStencilState {
            format: DEPTH,
            depth_write_enabled: Some(true),
            depth_compare: Some(wgpu::CompareFunction::Less),
            stencil: Default::default(),
            bias: Default::default(),
        };
        let pipeline = pipeline(device, "mesh", &module, &layout, COLOR, Some(depth));
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("mesh texture"),
            address_mode_u: wgpu::AddressMode::ClampToEdge,
            address_mode_v: wgpu::AddressMode::ClampToEdge,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        (pipeline, layout, sampler)
    }

    /// Draws `mesh` textured with `texture` over `background`; blocking.
    pub fn render(
        &self,
        mesh: &MeshDraw,
        texture: &RgbaImage,
        background: &RgbaImage,
    ) -> Result<Rendered, GpuError> {
        let device = &self.ctx.device;
        let (w, h) = background.dimensions();
        let max = self.ctx.limits.max_texture_dimension_2d;
        if w == 0 || h == 0 || w > max || h > max || texture.width() > max || texture.height() > max
        {
            return Err(GpuError::Internal(format!(
                "render target {w}x{h} or texture {}x{} outside 1..={max}",
                texture.width(),
                texture.height()
            )));
        }
        let indices: Vec<u32> = mesh.valid_triangles().flatten().copied().collect();
        let (submitted, error) = crate::gpu::dispatch::capture_errors(device, || {
            self.record(mesh, texture, background, &indices, (w, h))
        });
        if let Some(e) = error {
            return Err(e.into());
        }
        let (submission, staging, row) = submitted;
        self.finish(background, submission, staging, row)
    }

    fn record(
        &self,
        mesh: &MeshDraw,
        texture: &RgbaImage,
        background: &RgbaImage,
        indices: &[u32],
        (w, h): (u32, u32),
    ) -> (wgpu::SubmissionIndex, wgpu::Buffer, u32) {
        let device = &self.ctx.device;
        let queue = &self.ctx.queue;
        let mut bg = background.clone();
        for p in bg.pixels_mut() {
            p.0[3] = 0;
        }
        let target = upload_texture(
            device,
            queue,
            &bg,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
        );
        let mut encoder = device.create_command_encoder(&Default::default());
        self.draw_pass(&mut encoder, mesh, texture, indices, &target);
        let row = (w * 4).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
            * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let staging = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("mesh readback"),
            size: row as u64 * h as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        encoder.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &target,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &staging,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(row),
                    rows_per_image: Some(h),
                },
            },
            wgpu::Extent3d {
                width: w,
                height: h,
                depth_or_array_layers: 1,
            },
        );
        let submission = queue.submit([encoder.finish()]);
        (submission, staging, row)
    }

    /// Records the mesh drawn over what `target` already holds (Rgba8Unorm, a render
    /// attachment of the frame's size) into `encoder`: no read-back. What the window's paint
    /// callback and the offscreen render share.
    pub fn draw_pass(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        mesh: &MeshDraw,
        texture: &RgbaImage,
        indices: &[u32],
        target: &wgpu::Texture,
    ) {
        let device = &self.ctx.device;
        let queue = &self.ctx.queue;
        let (w, h) = (target.width(), target.height());
        let storage = |label, bytes: &[u8]| {
            use wgpu::util::DeviceExt;
            // Zero-length storage bindings are invalid; pad to one word.
            let pad = [0u8; 16];
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: if bytes.is_empty() { &pad } else { bytes },
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::UNIFORM,
            })
        };
        let positions: Vec<[f32; 4]> = mesh
            .positions
            .iter()
            .map(|p| [p.x, p.y, p.z, 1.0])
            .collect();
        let uvs: Vec<[f32; 2]> = mesh.uvs.iter().map(|t| [t.x, t.y]).collect();
        let params = [w as f32, h as f32, mesh.depth_scale(), 0.0];
        let params = storage("mesh params", bytemuck::cast_slice(&params));
        let pos = storage("mesh positions", bytemuck::cast_slice(&positions));
        let uv = storage("mesh uvs", bytemuck::cast_slice(&uvs));
        let idx = storage("mesh indices", bytemuck::cast_slice(indices));
        let tex = upload_texture(device, queue, texture, wgpu::TextureUsages::TEXTURE_BINDING);
        let depth = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("mesh depth"),
            size: wgpu::Extent3d {
                width: w,
                height: h,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: DEPTH,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
            view_formats: &[],
        });
        let tex_view = tex.create_view(&Default::default());
        let target_view = target.create_view(&Default::default());
        let depth_view = depth.create_view(&Default::default());
        let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("mesh"),
            layout: &self.layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: params.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: pos.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: uv.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: idx.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
                    resource: wgpu::BindingResource::TextureView(&tex_view),
                },
                wgpu::BindGroupEntry {
                    binding: 5,
                    resource: wgpu::BindingResource::Sampler(&self.sampler),
                },
            ],
        });
        {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("mesh"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &target_view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Load,
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if !indices.is_empty() {
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &bind, &[]);
                pass.draw(0..indices.len() as u32, 0..1);
            }
        }
    }

    fn finish(
        &self,
        background: &RgbaImage,
        submission: wgpu::SubmissionIndex,
        staging: wgpu::Buffer,
        row: u32,
    ) -> Result<Rendered, GpuError> {
        let device = &self.ctx.device;
        let (w, h) = background.dimensions();
        let (tx, rx) = mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(submission),
                timeout: Some(Duration::from_secs(60)),
            })
            .map_err(|e| GpuError::Poll(e.to_string()))?;
        match rx.try_recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(GpuError::Map(e.to_string())),
            Err(_) => return Err(GpuError::Map("map callback did not run".into())),
        }
        let mut image = RgbaImage::new(w, h);
        let mut coverage = vec![false; (w * h) as usize];
        {
            let view = staging
                .get_mapped_range(..)
                .map_err(|e| GpuError::Map(e.to_string()))?;
            for y in 0..h {
                let line = &view[(y * row) as usize..(y * row + w * 4) as usize];
                for x in 0..w {
                    let p = &line[(x * 4) as usize..(x * 4 + 4) as usize];
                    let k = (y * w + x) as usize;
                    coverage[k] = p[3] > 127;
                    let a = background.get_pixel(x, y).0[3];
                    image.put_pixel(x, y, image::Rgba([p[0], p[1], p[2], a.max(p[3])]));
                }
            }
        }
        staging.unmap();
        Ok(Rendered { image, coverage })
    }
}

/// A filterable 2-D texture read by the fragment stage, at `binding`.
pub(super) fn texture_entry(binding: u32) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::FRAGMENT,
        ty: wgpu::BindingType::Texture {
            sample_type: wgpu::TextureSampleType::Float { filterable: true },
            view_dimension: wgpu::TextureViewDimension::D2,
            multisampled: false,
        },
        count: None,
    }
}

/// Its filtering sampler, at `binding`.
pub(super) fn sampler_entry(binding: u32) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::FRAGMENT,
        ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
        count: None,
    }
}

/// A render pipeline of `module`'s `vs_main` and `fs_main` (vertices pulled from bindings,
/// no vertex buffers), one bind group, one colour target without blending.
pub(super) fn pipeline(
    device: &wgpu::Device,
    label: &str,
    module: &wgpu::ShaderModule,
    layout: &wgpu::BindGroupLayout,
    format: wgpu::TextureFormat,
    depth_stencil: Option<wgpu::DepthStencilState>,
) -> wgpu::RenderPipeline {
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(label),
        bind_group_layouts: &[Some(layout)],
        immediate_size: 0,
    });
    device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
        label: Some(label),
        layout: Some(&pipeline_layout),
        vertex: wgpu::VertexState {
            module,
            entry_point: Some("vs_main"),
            compilation_options: Default::default(),
            buffers: &[],
        },
        primitive: wgpu::PrimitiveState {
            topology: wgpu::PrimitiveTopology::TriangleList,
            cull_mode: None,
            ..Default::default()
        },
        depth_stencil,
        multisample: Default::default(),
        fragment: Some(wgpu::FragmentState {
            module,
            entry_point: Some("fs_main"),
            compilation_options: Default::default(),
            targets: &[Some(wgpu::ColorTargetState {
                format,
                blend: None,
                write_mask: wgpu::ColorWrites::ALL,
            })],
        }),
        multiview_mask: None,
        cache: None,
    })
}

pub(super) fn upload_texture(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    img: &RgbaImage,
    usage: wgpu::TextureUsages,
) -> wgpu::Texture {
    let size = wgpu::Extent3d {
        width: img.width().max(1),
        height: img.height().max(1),
        depth_or_array_layers: 1,
    };
    let tex = device.create_texture(&wgpu::TextureDescriptor {
        label: Some("mesh image"),
        size,
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: COLOR,
        usage: usage | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    if img.width() > 0 && img.height() > 0 {
        write_picture(queue, &tex, img);
    }
    tex
}

/// Replaces `texture`'s contents with `img` (same size, RGBA8).
pub(super) fn write_picture(queue: &wgpu::Queue, texture: &wgpu::Texture, img: &RgbaImage) {
    queue.write_texture(
        wgpu::TexelCopyTextureInfo {
            texture,
            mip_level: 0,
            origin: wgpu::Origin3d::ZERO,
            aspect: wgpu::TextureAspect::All,
        },
        img.as_raw(),
        wgpu::TexelCopyBufferLayout {
            offset: 0,
            bytes_per_row: Some(img.width() * 4),
            rows_per_image: Some(img.height()),
        },
        wgpu::Extent3d {
            width: img.width(),
            height: img.height(),
            depth_or_array_layers: 1,
        },
    );
}
