//! The one wgpu device of a headless run: a hardware adapter by default, or Mesa's lavapipe
//! (`--software-adapter`) so the WGSL kernels can run, and be tested, on machines without a GPU.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Why the GPU path could not start or a dispatch failed. Kernel calls never surface these
/// (they fall back to the CPU twin); constructors and the CLI do.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error("no GPU adapter found (try --software-adapter, or --cpu)")]
    NoAdapter,
    #[error("software adapter (lavapipe) not found: install mesa-vulkan-drivers")]
    NoSoftwareAdapter,
    #[error("could not open the GPU device on {adapter}: {reason}")]
    RequestDevice { adapter: String, reason: String },
    #[error("the GPU device was lost")]
    DeviceLost,
    #[error("GPU validation error: {0}")]
    Validation(String),
    #[error("GPU out of memory: {0}")]
    OutOfMemory(String),
    #[error("GPU internal error: {0}")]
    Internal(String),
    #[error("reading a GPU buffer back failed: {0}")]
    Map(String),
    #[error("waiting for the GPU failed: {0}")]
    Poll(String),
    #[error("{what} needs {bytes} bytes, over the device limit of {limit}")]
    TooLarge {
        what: &'static str,
        bytes: u64,
        limit: u64,
    },
    #[error("GPU kernel did not converge within {0} iterations")]
    NoConvergence(u64),
}

impl From<wgpu::Error> for GpuError {
    fn from(e: wgpu::Error) -> Self {
        match e {
            wgpu::Error::OutOfMemory { .. } => GpuError::OutOfMemory(e.to_string()),
            wgpu::Error::Validation { description, .. } => GpuError::Validation(description),
            wgpu::Error::Internal { description, .. } => GpuError::Internal(description),
        }
    }
}

pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_info: wgpu::AdapterInfo,
    /// The limits the device was opened with (the adapter's own, not the WebGPU defaults, so
    /// large frames fit in one storage binding where the hardware allows it).
    pub limits: wgpu::Limits,
    pub software: bool,
    lost: Arc<AtomicBool>,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.adapter_info.name)
            .field("backend", &self.adapter_info.backend)
            .field("software", &self.software)
            .finish_non_exhaustive()
    }
}

impl GpuContext {
    /// Opens a device. `software = false`: the best hardware adapter (HighPerformance, CPU
    /// adapters rejected, so a user who asked for the GPU is not silently given llvmpipe).
    /// `software = true`: Mesa's lavapipe on Vulkan. `WGPU_BACKEND` still narrows the backends.
    pub fn new(software: bool) -> Result<Self, GpuError> {
        pollster::block_on(Self::new_async(software))
    }

    async fn new_async(software: bool) -> Result<Self, GpuError> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = if software {
            wgpu::Backends::VULKAN
        } else {
            wgpu::Backends::VULKAN | wgpu::Backends::GL
        };
        let instance = wgpu::Instance::new(desc.with_env());

        let adapter = if software {
            Self::software_adapter(&instance).await?
        } else {
            let adapter = instance
                .request_adapter(&wgpu::RequestAdapterOptions {
                    power_preference: wgpu::PowerPreference::HighPerformance,
                    force_fallback_adapter: false,
                    compatible_surface: None,
                    apply_limit_buckets: false,
                })
                .await
                .map_err(|_| GpuError::NoAdapter)?;
            if adapter.get_info().device_type == wgpu::DeviceType::Cpu {
                return Err(GpuError::NoAdapter);
            }
            adapter
        };

        let adapter_info = adapter.get_info();
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("facecall"),
                required_limits: adapter.limits(),
                ..Default::default()
            })
            .await
            .map_err(|e| GpuError::RequestDevice {
                adapter: adapter_info.name.clone(),
                reason: e.to_string(),
            })?;

        // wgpu's default handler panics; a kernel error must only cost us the GPU path for
        // that call (the dispatcher also captures errors in scopes and falls back to the CPU).
        device.on_uncaptured_error(Arc::new(|e: wgpu::Error| {
            tracing::error!("uncaptured wgpu error: {e}");
        }));
        let lost = Arc::new(AtomicBool::new(false));
        {
            let lost = lost.clone();
            device.set_device_lost_callback(move |reason, msg| {
                // Dropping the device at shutdown also reports here; only a real loss matters.
                if reason != wgpu::DeviceLostReason::Destroyed {
                    tracing::error!("GPU device lost ({reason:?}): {msg}");
                }
                lost.store(true, Ordering::SeqCst);
            });
        }
        let limits = device.limits();
        tracing::info!(
            "GPU adapter: {} ({:?}, {:?})",
            adapter_info.name,
            adapter_info.backend,
            adapter_info.device_type
        );
        Ok(Self {
            device,
            queue,
            adapter_info,
            limits,
            software,
            lost,
        })
    }

    /// Wraps a device someone else opened (the GUI shares eframe's). Its error and
    /// device-lost callbacks stay the owner's: the kernels capture their own errors in scopes,
    /// so they still fall back instead of panicking; `is_lost` stays false, and a lost device
    /// shows up as failing calls instead.
    pub fn from_parts(
        device: wgpu::Device,
        queue: wgpu::Queue,
        adapter_info: wgpu::AdapterInfo,
    ) -> Self {
        let limits = device.limits();
        let software = adapter_info.device_type == wgpu::DeviceType::Cpu;
        Self {
            device,
            queue,
            adapter_info,
            limits,
            software,
            lost: Arc::new(AtomicBool::new(false)),
        }
    }

    async fn software_adapter(instance: &wgpu::Instance) -> Result<wgpu::Adapter, GpuError> {
        let is_soft = |info: &wgpu::AdapterInfo| {
            info.device_type == wgpu::DeviceType::Cpu
                || info.name.to_ascii_lowercase().contains("llvmpipe")
                || info.driver.to_ascii_lowercase().contains("llvmpipe")
        };
        let adapters = instance.enumerate_adapters(wgpu::Backends::VULKAN).await;
        if let Some(a) = adapters.into_iter().find(|a| is_soft(&a.get_info())) {
            return Ok(a);
        }
        // Some loaders only expose the software ICD through the fallback path.
        match instance
            .request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::LowPower,
                force_fallback_adapter: true,
                compatible_surface: None,
                apply_limit_buckets: false,
            })
            .await
        {
            Ok(a) if is_soft(&a.get_info()) => Ok(a),
            _ => Err(GpuError::NoSoftwareAdapter),
        }
    }

    /// True once the device reported itself lost; every later dispatch goes to the CPU.
    pub fn is_lost(&self) -> bool {
        self.lost.load(Ordering::SeqCst)
    }

    /// Multi-line description for `facecall info`.
    pub fn describe(&self) -> String {
        let i = &self.adapter_info;
        let l = &self.limits;
        let driver = if i.driver.is_empty() {
            "-"
        } else {
            i.driver.as_str()
        };
        let driver_info = if i.driver_info.is_empty() {
            "-"
        } else {
            i.driver_info.as_str()
        };
        format!(
            "adapter:      {}\n\
             backend:      {}\n\
             device type:  {:?}{}\n\
             driver:       {} ({})\n\
             vendor/device: {:#06x}/{:#06x}\n\
             limits:\n  \
               max_compute_workgroup_size_x/y: {}/{}\n  \
               max_compute_invocations_per_workgroup: {}\n  \
               max_compute_workgroups_per_dimension: {}\n  \
               max_compute_workgroup_storage_size: {} B\n  \
               max_storage_buffer_binding_size: {}\n  \
               max_buffer_size: {}\n  \
               max_storage_buffers_per_shader_stage: {}",
            i.name,
            i.backend,
            i.device_type,
            if self.software { " (software)" } else { "" },
            driver,
            driver_info,
            i.vendor,
            i.device,
            l.max_compute_workgroup_size_x,
            l.max_compute_workgroup_size_y,
            l.max_compute_invocations_per_workgroup,
            l.max_compute_workgroups_per_dimension,
            l.max_compute_workgroup_storage_size,
            human_bytes(l.max_storage_buffer_binding_size),
            human_bytes(l.max_buffer_size),
            l.max_storage_buffers_per_shader_stage,
        )
    }
}

fn human_bytes(b: u64) -> String {
    const MIB: u64 = 1 << 20;
    if b >= MIB {
        format!("{} B ({} MiB)", b, b / MIB)
    } else {
        format!("{b} B")
    }
}
