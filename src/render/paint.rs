//! The window's face views: an egui_wgpu paint callback that draws a decoder's
//! [`FaceScene`] with the [`MeshRenderer`] on the window's own device, into an offscreen
//! picture kept per view, and copies that into the callback's rectangle (`blit.wgsl`). The
//! decoded face goes from the mesh to the screen without a trip through the CPU. The UI only
//! hands over scenes; nothing here knows the app's state.

use std::collections::HashMap;
use std::sync::Arc;

use super::gpu::{pipeline, sampler_entry, texture_entry, upload_texture, write_picture};
use super::{FaceScene, MeshRenderer};
use crate::gpu::{GpuContext, GpuError};

const BLIT: &str = include_str!("blit.wgsl");

/// The callback's GPU state, kept in egui_wgpu's callback resources.
pub struct PaintResources {
    renderer: MeshRenderer,
    blit: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    params: wgpu::Buffer,
    views: HashMap<u64, Target>,
}

/// One view's offscreen picture and the scene it holds.
struct Target {
    scene: Arc<FaceScene>,
    texture: wgpu::Texture,
    bind: wgpu::BindGroup,
}

impl PaintResources {
    /// Builds the pipelines on the window's device and keeps them where the callbacks find
    /// them. `target_format` is the window's.
    pub fn install(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        info: wgpu::AdapterInfo,
        target_format: wgpu::TextureFormat,
        resources: &mut egui_wgpu::CallbackResources,
    ) -> Result<(), GpuError> {
        let ctx = GpuContext::from_parts(device.clone(), queue.clone(), info);
        let renderer = MeshRenderer::new(Arc::new(ctx))?;
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("blit.wgsl"),
            source: wgpu::ShaderSource::Wgsl(BLIT.into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("face blit"),
            entries: &[
                texture_entry(0),
                sampler_entry(1),
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
            ],
        });
        let blit = pipeline(device, "face blit", &module, &layout, target_format, None);
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("face blit"),
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        use wgpu::util::DeviceExt;
        let srgb = if target_format.is_srgb() { 1.0f32 } else { 0.0 };
        let params = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("face blit params"),
            contents: bytemuck::cast_slice(&[srgb, 0.0, 0.0, 0.0]),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        resources.insert(PaintResources {
            renderer,
            blit,
            layout,
            sampler,
            params,
            views: HashMap::new(),
        });
        Ok(())
    }

    /// Draws `scene` into view `id`'s picture unless it holds that scene already.
    fn prepare(
        &mut self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        encoder: &mut wgpu::CommandEncoder,
        id: u64,
        scene: &Arc<FaceScene>,
    ) {
        let (w, h) = scene.background.dimensions();
        if w == 0 || h == 0 {
            return;
        }
        if let Some(t) = self.views.get(&id) {
            if Arc::ptr_eq(&t.scene, scene) {
                return;
            }
        }
        let fits = self
            .views
            .get(&id)
            .is_some_and(|t| t.texture.width() == w && t.texture.height() == h);
        if fits {
            if let Some(t) = self.views.get_mut(&id) {
                write_picture(queue, &t.texture, &scene.background);
                t.scene = scene.clone();
            }
        } else {
            let texture = upload_texture(
                device,
                queue,
                &scene.background,
                wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING,
            );
            let view = texture.create_view(&Default::default());
            let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("face blit"),
                layout: &self.layout,
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: wgpu::BindingResource::TextureView(&view),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: wgpu::BindingResource::Sampler(&self.sampler),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: self.params.as_entire_binding(),
                    },
                ],
            });
            self.views.insert(
                id,
                Target {
                    scene: scene.clone(),
                    texture,
                    bind,
                },
            );
        }
        let Some(t) = self.views.get(&id) else {
            return;
        };
        if scene.positions.is_empty() {
            return;
        }
        let draw = scene.draw();
        let indices: Vec<u32> = draw.valid_triangles().flatten().copied().collect();
        self.renderer
            .draw_pass(encoder, &draw, &scene.texture, &indices, &t.texture);
    }
}

/// A face view's paint callback: view `id` shows `scene`.
pub struct FacePaint {
    pub id: u64,
    pub scene: Arc<FaceScene>,
}

impl egui_wgpu::CallbackTrait for FacePaint {
    fn prepare(
        &self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        _screen: &egui_wgpu::ScreenDescriptor,
        encoder: &mut wgpu::CommandEncoder,
        resources: &mut egui_wgpu::CallbackResources,
    ) -> Vec<wgpu::CommandBuffer> {
        if let Some(r) = resources.get_mut::<PaintResources>() {
            r.prepare(device, queue, encoder, self.id, &self.scene);
        }
        Vec::new()
    }

    fn paint(
        &self,
        _info: egui::PaintCallbackInfo,
        pass: &mut wgpu::RenderPass<'static>,
        resources: &egui_wgpu::CallbackResources,
    ) {
        let Some(r) = resources.get::<PaintResources>() else {
            return;
        };
        if let Some(t) = r.views.get(&self.id) {
            pass.set_pipeline(&r.blit);
            pass.set_bind_group(0, &t.bind, &[]);
            pass.draw(0..3, 0..1);
        }
    }
}
