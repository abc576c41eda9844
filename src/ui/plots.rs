//! The live plots: the last minute of a session's figures (egui_plot).

use std::collections::VecDeque;

use egui_plot::{Legend, Line, Plot, PlotPoints};

use crate::live::Sample;

/// Seconds of history kept.
const SPAN: f64 = 60.0;
/// Points a line is drawn with at most: plotting is most of the window's time on lavapipe.
const POINTS: usize = 120;

#[derive(Default)]
pub struct History {
    samples: VecDeque<Sample>,
    /// (t, UI frames a second).
    ui_fps: VecDeque<[f64; 2]>,
    /// Whether the session scores its output (preview) or reports a network (call).
    pub scored: bool,
}

impl History {
    pub fn clear(&mut self, scored: bool) {
        self.samples.clear();
        self.ui_fps.clear();
        self.scored = scored;
    }

    pub fn push(&mut self, s: Sample) {
        self.samples.push_back(s);
        while self.samples.front().is_some_and(|f| s.t - f.t > SPAN) {
            self.samples.pop_front();
        }
    }

    pub fn push_ui_fps(&mut self, t: f64, fps: f64) {
        self.ui_fps.push_back([t, fps]);
        while self.ui_fps.front().is_some_and(|f| t - f[0] > SPAN) {
            self.ui_fps.pop_front();
        }
    }

    pub fn last(&self) -> Option<&Sample> {
        self.samples.back()
    }

    fn series(&self, f: impl Fn(&Sample) -> Option<f64>) -> PlotPoints<'static> {
        let step = self.samples.len().div_ceil(POINTS).max(1);
        self.samples
            .iter()
            .step_by(step)
            .filter_map(|s| f(s).filter(|v| v.is_finite()).map(|v| [s.t, v]))
            .collect::<Vec<_>>()
            .into()
    }

    /// Four plots side by side: bitrate, frame rates, per-stage times, quality or network.
    pub fn show(&self, ui: &mut egui::Ui) {
        let h = (ui.available_height() - 24.0).clamp(60.0, 220.0);
        let w = ((ui.available_width() - 24.0) / 4.0).max(120.0);
        let plot = |id: &str, title: &str| {
            Plot::new(id.to_string())
                .height(h)
                .width(w)
                .legend(Legend::default())
                .allow_drag(false)
                .allow_zoom(false)
                .allow_scroll(false)
                .include_y(0.0)
                .x_axis_label(title.to_string())
        };
        ui.horizontal(|ui| {
            plot("kbps", "kbit/s").show(ui, |p| {
                p.line(Line::new("sent", self.series(|s| Some(s.kbps_sent))));
                p.line(Line::new(
                    "received",
                    self.series(|s| Some(s.kbps_received)),
                ));
                p.line(Line::new("voice", self.series(|s| s.kbps_voice)));
            });
            plot("fps", "frames/s").show(ui, |p| {
                p.line(Line::new("pipeline", self.series(|s| Some(s.fps_sent))));
                p.line(Line::new("shown", self.series(|s| Some(s.fps_received))));
                p.line(Line::new(
                    "UI",
                    PlotPoints::from(self.ui_fps.iter().copied().collect::<Vec<_>>()),
                ));
            });
            plot("ms", "ms per frame").show(ui, |p| {
                p.line(Line::new("analysis", self.series(|s| Some(s.analysis_ms))));
                p.line(Line::new("encode", self.series(|s| Some(s.encode_ms))));
                p.line(Line::new("decode", self.series(|s| Some(s.decode_ms))));
            });
            if self.scored {
                plot("quality", "face quality").show(ui, |p| {
                    p.line(Line::new("PSNR dB", self.series(|s| s.psnr)));
                    p.line(Line::new(
                        "SSIM x100",
                        self.series(|s| s.ssim.map(|v| 100.0 * v)),
                    ));
                });
            } else {
                plot("network", "network").show(ui, |p| {
                    p.line(Line::new("RTT ms", self.series(|s| Some(s.rtt_ms))));
                    p.line(Line::new("loss %", self.series(|s| Some(100.0 * s.loss))));
                    p.line(Line::new(
                        "concealed",
                        self.series(|s| Some(s.concealed as f64)),
                    ));
                    p.line(Line::new(
                        "dropped",
                        self.series(|s| Some(s.dropped as f64)),
                    ));
                });
            }
        });
    }
}
