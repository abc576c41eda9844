//! The desktop app (eframe on its wgpu renderer): state and panels only. Capture, analysis,
//! coding and the network run in `live`'s sessions; the renderer in `render` knows nothing of
//! egui's state.

pub mod app;
pub mod plots;
pub mod settings;
pub mod view;

use std::sync::Arc;

pub use app::{AppOptions, FacecallApp, Start};

/// The window's wgpu setup: with `software`, only a CPU adapter (lavapipe) is taken.
pub fn wgpu_setup(software: bool) -> egui_wgpu::WgpuSetup {
    let mut setup = egui_wgpu::WgpuSetupCreateNew::without_display_handle();
    setup
        .instance_descriptor
        .backends
        .remove(wgpu::Backends::BROWSER_WEBGPU);
    if software {
        setup.native_adapter_selector = Some(Arc::new(|adapters, _surface| {
            adapters
                .iter()
                .find(|a| a.get_info().device_type == wgpu::DeviceType::Cpu)
                .cloned()
                .ok_or_else(|| {
                    "no software adapter (lavapipe): install mesa-vulkan-drivers".to_string()
                })
        }));
    }
    egui_wgpu::WgpuSetup::CreateNew(setup)
}

/// Opens the window and runs until it is closed; prints the run's summary line on exit.
pub fn run(opts: AppOptions, software: bool, size: Option<[f32; 2]>) -> anyhow::Result<()> {
    let native = eframe::NativeOptions {
        renderer: eframe::Renderer::Wgpu,
        viewport: egui::ViewportBuilder::default()
            .with_title("facecall")
            .with_inner_size(size.unwrap_or([1280.0, 800.0]))
            .with_min_inner_size([640.0, 480.0]),
        wgpu_options: egui_wgpu::WgpuConfiguration {
            wgpu_setup: wgpu_setup(software),
            // wgpu's own frame latency: with one frame in flight (egui's low-latency default)
            // the UI thread waits for each frame's rasterization, on lavapipe half the rate.
            surface: egui_wgpu::SurfaceConfig {
                present_mode: wgpu::PresentMode::AutoVsync,
                desired_maximum_frame_latency: None,
            },
            ..Default::default()
        },
        // A fresh run neither restores nor overwrites what the person's runs remember (the
        // window's size included, so scripted screenshots are comparable).
        persistence_path: opts.fresh.then(|| {
            std::env::temp_dir().join(format!("facecall-fresh-{}.ron", std::process::id()))
        }),
        // egui's dithering is a noise term in every fragment; the window has no gradients for
        // it to smooth, and on lavapipe it halves the frame rate (11 against 24 UI fps at
        // 1280x800 with the preview running).
        dithering: false,
        ..Default::default()
    };
    let summary = Arc::new(std::sync::Mutex::new(None::<serde_json::Value>));
    let out = summary.clone();
    eframe::run_native(
        "facecall",
        native,
        Box::new(move |cc| {
            Ok(Box::new(Summarised {
                app: FacecallApp::new(cc, opts),
                out,
            }))
        }),
    )
    .map_err(|e| anyhow::anyhow!("the window did not open: {e}"))?;
    if let Some(s) = summary.lock().ok().and_then(|s| s.clone()) {
        println!("{s}");
    }
    Ok(())
}

/// The app, keeping its summary for the command line on the way out.
struct Summarised {
    app: FacecallApp,
    out: Arc<std::sync::Mutex<Option<serde_json::Value>>>,
}

impl eframe::App for Summarised {
    fn ui(&mut self, ui: &mut egui::Ui, frame: &mut eframe::Frame) {
        self.app.ui(ui, frame);
    }

    fn on_exit(&mut self) {
        if let Ok(mut s) = self.out.lock() {
            *s = Some(self.app.summary());
        }
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        self.app.save(storage);
    }

    fn clear_color(&self, visuals: &egui::Visuals) -> [f32; 4] {
        self.app.clear_color(visuals)
    }
}
