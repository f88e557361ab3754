//! Figures, PNG via plotters: the experiment's success rate versus horizon L (one line per
//! method, per demo count when there are several, 95% intervals as error bars), the
//! manipulation experiment's success per task and method (grouped bars), a filmstrip
//! of an episode's frames (and its frames captioned for a video), and an episode's labels over
//! time with its events. Text is drawn
//! with DejaVu Sans, shipped in `data/fonts/` so that no system font is needed.

use std::path::Path;

use plotters::coord::{CoordTranslate, Shift};
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};
use wksp_operators::vision::RgbImage;
use wksp_operators::{Error, Result};

use crate::experiments::manipulation::{ManipulationReport, PAPER_AVERAGES};
use crate::experiments::point_goal::Report;

static FONT: &[u8] = include_bytes!("../../data/fonts/DejaVuSans.ttf");
const COLORS: [RGBColor; 4] = [RGBColor(128, 128, 128), RGBColor(31, 119, 180), RGBColor(200, 0, 200), RGBColor(214, 39, 40)];

fn plot_err(e: impl std::fmt::Display) -> Error {
    Error::Internal(format!("plot: {e}"))
}

/// Registers the shipped font (again is harmless: the same bytes).
fn register_shipped_font() {
    let _ = register_font("sans-serif", FontStyle::Normal, FONT);
}

/// The series' legend, boxed, at `position`.
fn draw_legend<'a, CT: CoordTranslate>(chart: &mut ChartContext<'a, BitMapBackend<'a>, CT>, position: SeriesLabelPosition) -> Result<()> {
    chart
        .configure_series_labels()
        .label_font(("sans-serif", 16))
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .position(position)
        .draw()
        .map_err(plot_err)
}

/// A `size` PNG at `path` (its directory made): `draw` paints on a white root, into a file next to `path` that is
/// then renamed into place, so a reader never sees a half-written figure.
fn write_png(path: &Path, size: (u32, u32), draw: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> Result<()>) -> Result<()> {
    register_shipped_font();
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let tmp = path.with_extension("png.tmp.png");
    {
        let root = BitMapBackend::new(&tmp, size).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        draw(&root)?;
        root.present().map_err(plot_err)?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Draws `report` into the PNG `path` (written next to it, then renamed into place).
pub fn success_vs_horizon(report: &Report, path: &Path) -> Result<()> {
    write_png(path, (900, 560), |root| {
        let horizons = &report.config.horizons;
        let (lo, hi) = (*horizons.iter().min().unwrap_or(&1) as f64, *horizons.iter().max().unwrap_or(&1) as f64);
        let mut chart = ChartBuilder::on(root)
            .caption("PointGoal: success vs. horizon L", ("sans-serif", 26))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d((lo * 0.8).log2()..(hi * 1.25).log2(), 0.0f64..1.05)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("horizon L (log scale)")
            .y_desc("success rate")
            .x_labels(horizons.len())
            .x_label_formatter(&|v| format!("{:.0}", v.exp2()))
            .y_label_formatter(&|v| format!("{:.0}%", v * 100.0))
            .label_style(("sans-serif", 16))
            .draw()
            .map_err(plot_err)?;
        let many = report.config.demos.len() > 1;
        for (mi, method) in report.config.methods.iter().enumerate() {
            for (ni, &n) in report.config.demos.iter().enumerate() {
                let color = COLORS[mi % COLORS.len()].mix(1.0 - 0.6 * ni as f64 / report.config.demos.len().max(1) as f64);
                let mut points: Vec<(f64, f64, [f64; 2])> = report
                    .cells
                    .iter()
                    .filter(|c| &c.method == method && c.demos == n)
                    .map(|c| ((c.horizon as f64).log2(), c.eval.success_rate, c.eval.interval))
                    .collect();
                points.sort_by(|a, b| a.0.total_cmp(&b.0));
                let label = if many { format!("{method} (N={n})") } else { method.clone() };
                chart
                    .draw_series(LineSeries::new(points.iter().map(|p| (p.0, p.1)), color.stroke_width(3)))
                    .map_err(plot_err)?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3)));
                chart.draw_series(points.iter().map(|p| Circle::new((p.0, p.1), 4, color.filled()))).map_err(plot_err)?;
                chart.draw_series(points.iter().map(|p| PathElement::new(vec![(p.0, p.2[0]), (p.0, p.2[1])], color.stroke_width(1)))).map_err(plot_err)?;
            }
        }
        draw_legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
        Ok(())
    })
}

/// One series of [`grouped_success`]: per group, a success rate with the interval its error
/// bar spans (None: no bar), and the paper's number (a black diamond) where it gives one.
#[derive(Debug, Clone)]
pub struct BarSeries {
    /// The legend's name.
    pub name: String,
    /// Per group: (rate, [low, high]).
    pub bars: Vec<Option<(f64, [f64; 2])>>,
    /// Per group: the paper's rate.
    pub paper: Vec<Option<f64>>,
}

/// Grouped bars of success rates: a group per name of `groups`, a bar per series in order,
/// error bars, and the paper's numbers as black diamonds.
pub fn grouped_success(title: &str, groups: &[String], series: &[BarSeries], path: &Path) -> Result<()> {
    let count = groups.len();
    write_png(path, (300 + 170 * count as u32, 560), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 26))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(64)
            // Headroom above 100% for the legend.
            .build_cartesian_2d(0.0..count as f64, 0.0f64..1.3)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(count * 2 + 1)
            .x_label_formatter(&|x| {
                let g = x.floor() as usize;
                if (x - g as f64 - 0.5).abs() < 1e-6 { groups.get(g).cloned().unwrap_or_default() } else { String::new() }
            })
            .y_desc("success rate")
            .y_labels(14)
            .y_label_formatter(&|v| if *v <= 1.0 + 1e-9 { format!("{:.0}%", v * 100.0) } else { String::new() })
            .light_line_style(WHITE)
            .label_style(("sans-serif", 16))
            .draw()
            .map_err(plot_err)?;
        // Bars fill 80% of a group, side by side in series order.
        let width = 0.8 / series.len().max(1) as f64;
        let left = |group: usize, m: usize| group as f64 + 0.1 + m as f64 * width;
        let mut diamonds = Vec::new();
        for (m, one) in series.iter().enumerate() {
            let color = COLORS[m % COLORS.len()];
            let bars: Vec<(usize, f64, [f64; 2])> = one.bars.iter().enumerate().filter_map(|(g, b)| b.map(|(rate, interval)| (g, rate, interval))).collect();
            chart
                .draw_series(bars.iter().map(|&(g, rate, _)| Rectangle::new([(left(g, m), 0.0), (left(g, m) + width * 0.9, rate)], color.filled())))
                .map_err(plot_err)?
                .label(one.name.clone())
                .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 16, y + 6)], color.filled()));
            let centre = |g: usize| left(g, m) + width * 0.45;
            chart
                .draw_series(bars.iter().map(|&(g, _, [lo, hi])| PathElement::new(vec![(centre(g), lo), (centre(g), hi)], BLACK.stroke_width(2))))
                .map_err(plot_err)?;
            diamonds.extend(one.paper.iter().enumerate().filter_map(|(g, p)| p.map(|rate| (centre(g), rate))));
        }
        if !diamonds.is_empty() {
            chart
                .draw_series(diamonds.iter().map(|&(x, y)| Polygon::new(diamond(x, y, width * 0.25), BLACK.filled())))
                .map_err(plot_err)?
                .label("the paper")
                .legend(|(x, y)| Polygon::new(vec![(x + 8, y - 7), (x + 15, y), (x + 8, y + 7), (x + 1, y)], BLACK.filled()));
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperMiddle)?;
        Ok(())
    })
}

/// The manipulation experiment's figure (the paper's "real-results"): a group of bars per task
/// and one for the cross-task average, a bar per method, with 95% Wilson intervals (the
/// average: ± one standard error over tasks) and the paper's averages as black diamonds.
pub fn success_by_task(report: &ManipulationReport, path: &Path) -> Result<()> {
    let tasks = &report.config.tasks;
    let groups: Vec<String> = tasks.iter().cloned().chain(["average".to_string()]).collect();
    let series: Vec<BarSeries> = report
        .config
        .methods
        .iter()
        .map(|method| {
            let mut bars: Vec<Option<(f64, [f64; 2])>> = tasks
                .iter()
                .map(|t| report.cells.iter().find(|c| &c.task == t && &c.method == method).map(|c| (c.eval.success_rate, c.eval.interval)))
                .collect();
            let (mean, se) = report.average(method);
            bars.push(Some((mean, [(mean - se).max(0.0), (mean + se).min(1.0)])));
            let mut paper = vec![None; tasks.len()];
            paper.push(PAPER_AVERAGES.iter().find(|(name, ..)| name == method).map(|&(_, mean, _)| mean));
            BarSeries { name: method.clone(), bars, paper }
        })
        .collect();
    grouped_success("Success per task and method", &groups, &series, path)
}

/// `wksp plot manipulation REPORT --out PNG`: [`success_by_task`] from a report.json.
pub fn manipulation_figure(report: &Path, out: &Path) -> Result<String> {
    let text = std::fs::read_to_string(report).map_err(|e| Error::io(report, e))?;
    let parsed: ManipulationReport =
        serde_json::from_str(&text).map_err(|e| Error::data(wksp_operators::Location::file(report), format!("not a manipulation report: {e}")))?;
    success_by_task(&parsed, out)?;
    Ok(format!("{}: {} cells", out.display(), parsed.cells.len()))
}

/// A diamond of half-width `half` (x units) at (x, y), 0.02 tall each way.
fn diamond(x: f64, y: f64, half: f64) -> Vec<(f64, f64)> {
    vec![(x - half, y), (x, y + 0.02), (x + half, y), (x, y - 0.02)]
}

/// One frame of a filmstrip: RGB pixels, its frame index and its marks.
#[derive(Debug, Clone)]
pub struct FilmFrame {
    /// Frame index within the episode.
    pub frame: i64,
    /// `height * width * 3` bytes.
    pub rgb: Vec<u8>,
    /// Pixels.
    pub width: usize,
    /// Pixels.
    pub height: usize,
    /// Text under the frame after the timestep (e.g. "event 2", "yes"); empty for none.
    pub mark: String,
    /// Draw a red border (an event frame).
    pub highlight: bool,
}

/// Draws frames in a grid of `columns`, each scaled to `cell` pixels, with its timestep and
/// mark underneath, into the PNG `path` (written next to it, then renamed into place).
pub fn filmstrip(title: &str, frames: &[FilmFrame], columns: usize, cell: u32, path: &Path) -> Result<()> {
    let columns = columns.max(1);
    let rows = frames.len().div_ceil(columns).max(1);
    let (pad, caption, header) = (6u32, 20u32, 30u32);
    let size = (columns as u32 * (cell + pad) + pad, header + rows as u32 * (cell + caption + pad) + pad);
    write_png(path, size, |root| {
        root.draw(&Text::new(title.to_string(), (pad as i32, 6), ("sans-serif", 18).into_font().color(&BLACK))).map_err(plot_err)?;
        for (i, f) in frames.iter().enumerate() {
            let (c, r) = ((i % columns) as u32, (i / columns) as u32);
            let x0 = (pad + c * (cell + pad)) as i32;
            let y0 = (header + r * (cell + caption + pad)) as i32;
            for py in 0..cell {
                for px in 0..cell {
                    let sx = (px as usize * f.width) / cell as usize;
                    let sy = (py as usize * f.height) / cell as usize;
                    let k = (sy * f.width + sx) * 3;
                    root.draw_pixel((x0 + px as i32, y0 + py as i32), &RGBColor(f.rgb[k], f.rgb[k + 1], f.rgb[k + 2])).map_err(plot_err)?;
                }
            }
            if f.highlight {
                for w in 0..3 {
                    let rect = [(x0 - 1 - w, y0 - 1 - w), (x0 + cell as i32 + w, y0 + cell as i32 + w)];
                    root.draw(&Rectangle::new(rect, RED.stroke_width(1))).map_err(plot_err)?;
                }
            }
            let text = if f.mark.is_empty() { format!("t {}", f.frame) } else { format!("t {}  {}", f.frame, f.mark) };
            let color = if f.highlight { RED } else { BLACK };
            root.draw(&Text::new(text, (x0, y0 + cell as i32 + 3), ("sans-serif", 14).into_font().color(&color))).map_err(plot_err)?;
        }
        Ok(())
    })
}

/// `frame` scaled `scale` times (nearest neighbour) above a caption bar with `title` and its
/// timestep and mark, with a red border when it is highlighted: one frame of an episode's
/// video (`wksp render --mp4`, `wksp eval --videos`). Both sides come out even.
pub fn captioned_frame(title: &str, frame: &FilmFrame, scale: u32) -> Result<RgbImage> {
    register_shipped_font();
    let scale = scale.max(1);
    let (w, h) = (frame.width as u32 * scale, frame.height as u32 * scale);
    let (width, bar) = ((w.max(160) + 1) & !1, 34u32);
    let height = (h + bar + 1) & !1;
    let mut pixels = vec![255u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (width, height)).into_drawing_area();
        for py in 0..h {
            for px in 0..w {
                let k = ((py / scale) as usize * frame.width + (px / scale) as usize) * 3;
                root.draw_pixel((px as i32, py as i32), &RGBColor(frame.rgb[k], frame.rgb[k + 1], frame.rgb[k + 2])).map_err(plot_err)?;
            }
        }
        if frame.highlight {
            for i in 0..3 {
                root.draw(&Rectangle::new([(i, i), (w as i32 - 1 - i, h as i32 - 1 - i)], RED.stroke_width(1))).map_err(plot_err)?;
            }
        }
        let text = if frame.mark.is_empty() { format!("t {}", frame.frame) } else { format!("t {}  {}", frame.frame, frame.mark) };
        let color = if frame.highlight { RED } else { BLACK };
        root.draw(&Text::new(title.to_string(), (4, h as i32 + 2), ("sans-serif", 13).into_font().color(&BLACK))).map_err(plot_err)?;
        root.draw(&Text::new(text, (4, h as i32 + 17), ("sans-serif", 13).into_font().color(&color))).map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    Ok(RgbImage { pixels, width: width as usize, height: height as usize })
}

/// One episode's labels over time, for [`event_timeline`].
#[derive(Debug, Clone, Default)]
pub struct EventTimeline {
    /// Frames in the episode.
    pub frames: usize,
    /// The labeler's answers: (frame, yes) on the frames it was asked.
    pub detections: Vec<(i64, bool)>,
    /// The true answer per frame, where the dataset has it (`privileged.event`).
    pub truth: Option<Vec<bool>>,
    /// Post-processed events (frames with `event.index`).
    pub events: Vec<i64>,
}

/// Draws the per-frame detections of an episode over time with the post-processed events
/// marked (the paper's Fig. "generalization", left): a row for the true answer, a row of
/// yes/no answers, and a vertical line per event; PNG at `path` (written next to it, then
/// renamed into place).
pub fn event_timeline(title: &str, timeline: &EventTimeline, path: &Path) -> Result<()> {
    write_png(path, (1000, 320), |root| {
        let n = timeline.frames.max(1) as f64;
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(90)
            .build_cartesian_2d(0.0..n, 0.0f64..3.0)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .disable_y_mesh()
            .x_desc("frame")
            .y_labels(4)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| match v.round() as i64 {
                0 => "".into(),
                1 => "labeler".into(),
                2 => "truth".into(),
                _ => "".into(),
            })
            .label_style(("sans-serif", 15))
            .draw()
            .map_err(plot_err)?;
        if let Some(truth) = &timeline.truth {
            let green = RGBColor(44, 160, 44);
            chart
                .draw_series(
                    truth.iter().enumerate().filter(|(_, t)| **t).map(|(f, _)| Rectangle::new([(f as f64, 1.75), (f as f64 + 1.0, 2.25)], green.filled())),
                )
                .map_err(plot_err)?;
        }
        let (yes, no) = (RGBColor(214, 39, 40), RGBColor(150, 150, 150));
        chart
            .draw_series(
                timeline
                    .detections
                    .iter()
                    .map(|&(f, a)| if a { Circle::new((f as f64 + 0.5, 1.15), 4, yes.filled()) } else { Circle::new((f as f64 + 0.5, 0.85), 2, no.filled()) }),
            )
            .map_err(plot_err)?;
        let blue = RGBColor(31, 119, 180);
        for &e in &timeline.events {
            let x = e as f64 + 0.5;
            chart.draw_series(std::iter::once(PathElement::new(vec![(x, 0.3), (x, 2.7)], blue.stroke_width(2)))).map_err(plot_err)?;
            chart.draw_series(std::iter::once(Text::new(format!("{e}"), (x, 2.9), ("sans-serif", 13).into_font().color(&blue)))).map_err(plot_err)?;
        }
        Ok(())
    })
}

/// Where an episode's events are, for the workspace figures.
#[derive(Debug, Clone, Default)]
pub struct EpisodeMarks {
    /// Frames in the episode.
    pub frames: usize,
    /// True event onsets (`privileged.event` turning true).
    pub onsets: Vec<i64>,
    /// Post-processed events (frames with `event.index`).
    pub events: Vec<i64>,
}

const ONSET_GREEN: RGBColor = RGBColor(44, 160, 44);
const EVENT_BLUE: RGBColor = RGBColor(31, 119, 180);

/// Each slot's existence probability over the frames (one line per slot), the 0.5 threshold,
/// and the true onsets (green) and post-processed events (blue) as vertical lines (the paper's
/// figure "decoder_firing"); PNG at `path`.
pub fn slot_firing(title: &str, slots: &[Vec<f32>], marks: &EpisodeMarks, path: &Path) -> Result<()> {
    write_png(path, (1000, 420), |root| {
        let n = marks.frames.max(1) as f64;
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..n, 0.0f64..1.05)
            .map_err(plot_err)?;
        chart.configure_mesh().x_desc("frame").y_desc("p(slot exists)").label_style(("sans-serif", 15)).draw().map_err(plot_err)?;
        for (lines, color, label) in [(&marks.onsets, ONSET_GREEN, "true event onset"), (&marks.events, EVENT_BLUE, "post-processed event")] {
            for (i, &e) in lines.iter().enumerate() {
                let x = e as f64;
                let series = chart.draw_series(std::iter::once(PathElement::new(vec![(x, 0.0), (x, 1.05)], color.stroke_width(2)))).map_err(plot_err)?;
                if i == 0 {
                    series.label(label).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
                }
            }
        }
        chart.draw_series(std::iter::once(PathElement::new(vec![(0.0, 0.5), (n, 0.5)], BLACK.mix(0.4)))).map_err(plot_err)?;
        for (k, series) in slots.iter().enumerate() {
            let color = Palette99::pick(k).to_rgba();
            chart
                .draw_series(LineSeries::new(series.iter().enumerate().map(|(t, &p)| (t as f64, f64::from(p))), color.stroke_width(2)))
                .map_err(plot_err)?
                .label(format!("slot {k}"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)
    })
}

/// The encoder's relative attention per layer against the key's offset from the salient step,
/// the true event's share of episodes shaded grey, 1 (no preference) dashed.
pub fn attention_offsets(title: &str, offsets: &[i64], layers: &[Vec<f32>], event_share: &[f32], path: &Path) -> Result<()> {
    write_png(path, (1000, 440), |root| {
        let (lo, hi) = (offsets.first().copied().unwrap_or(0) as f64, offsets.last().copied().unwrap_or(0) as f64);
        let top = layers.iter().flatten().copied().fold(1.0f32, f32::max) as f64 * 1.1;
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(lo..hi.max(lo + 1.0), 0.0f64..top)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("key step - salient step")
            .y_desc("attention / mean at its distance")
            .label_style(("sans-serif", 15))
            .draw()
            .map_err(plot_err)?;
        let shaded = offsets.iter().zip(event_share).filter(|(_, s)| **s > 0.0);
        chart
            .draw_series(shaded.map(|(&d, &s)| Rectangle::new([(d as f64 - 0.5, 0.0), (d as f64 + 0.5, top)], BLACK.mix(0.25 * f64::from(s)).filled())))
            .map_err(plot_err)?
            .label("true event (share of episodes)")
            .legend(|(x, y)| Rectangle::new([(x, y - 6), (x + 16, y + 6)], BLACK.mix(0.25).filled()));
        chart.draw_series(DashedLineSeries::new([(lo, 1.0), (hi, 1.0)], 6, 4, BLACK.mix(0.5).stroke_width(1))).map_err(plot_err)?;
        for (l, series) in layers.iter().enumerate() {
            let color = Palette99::pick(l).to_rgba();
            chart
                .draw_series(LineSeries::new(offsets.iter().zip(series).map(|(&d, &v)| (d as f64, f64::from(v))), color.stroke_width(2)))
                .map_err(plot_err)?
                .label(format!("layer {l}"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)
    })
}

/// A feature's path through its first two principal components over an episode.
#[derive(Debug, Clone)]
pub struct TokenPath {
    /// The feature's name.
    pub name: String,
    /// Per frame, its first two component scores.
    pub points: Vec<[f32; 2]>,
    /// The two components' shares of the variance.
    pub shares: [f64; 2],
}

/// One panel per path: the frames' points joined in time order, coloured from blue (first
/// frame) to red (last), the true onsets (green) and post-processed events (blue) ringed (the
/// paper's figure "generalization", right); PNG at `path`.
pub fn token_paths(title: &str, paths: &[TokenPath], marks: &EpisodeMarks, path: &Path) -> Result<()> {
    let panels = paths.len().max(1);
    write_png(path, (520 * panels as u32, 540), |root| {
        let (header, body) = root.split_vertically(34);
        header.draw(&Text::new(title.to_string(), (10, 8), ("sans-serif", 18).into_font().color(&BLACK))).map_err(plot_err)?;
        for (area, p) in body.split_evenly((1, panels)).iter().zip(paths) {
            let range = |i: usize| {
                let (lo, hi) = p.points.iter().map(|q| f64::from(q[i])).fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
                let pad = ((hi - lo) * 0.08).max(1e-6);
                if lo <= hi { (lo - pad)..(hi + pad) } else { -1.0..1.0 }
            };
            let mut chart = ChartBuilder::on(area)
                .caption(&p.name, ("sans-serif", 16))
                .margin(10)
                .x_label_area_size(36)
                .y_label_area_size(50)
                .build_cartesian_2d(range(0), range(1))
                .map_err(plot_err)?;
            chart
                .configure_mesh()
                .x_desc(format!("PC1 ({:.0}%)", 100.0 * p.shares[0]))
                .y_desc(format!("PC2 ({:.0}%)", 100.0 * p.shares[1]))
                .label_style(("sans-serif", 13))
                .draw()
                .map_err(plot_err)?;
            let n = p.points.len().max(2) as f64 - 1.0;
            let color = |t: usize| HSLColor(0.66 * (1.0 - t as f64 / n), 0.8, 0.45);
            let at = |t: usize| (f64::from(p.points[t][0]), f64::from(p.points[t][1]));
            chart.draw_series((1..p.points.len()).map(|t| PathElement::new(vec![at(t - 1), at(t)], color(t).stroke_width(2)))).map_err(plot_err)?;
            chart.draw_series((0..p.points.len()).map(|t| Circle::new(at(t), 2, color(t).filled()))).map_err(plot_err)?;
            for (frames, ring) in [(&marks.onsets, ONSET_GREEN), (&marks.events, EVENT_BLUE)] {
                let shown = frames.iter().filter_map(|&e| usize::try_from(e).ok()).filter(|&t| t < p.points.len());
                chart.draw_series(shown.map(|t| Circle::new(at(t), 7, ring.stroke_width(2)))).map_err(plot_err)?;
            }
        }
        Ok(())
    })
}
