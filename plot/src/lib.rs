//! Figures with plotters, regenerated from run logs (PNG and SVG): average return per 10
//! episodes, steps per successful episode (several runs overlaid), and a 3D path diagram of one
//! episode with the obstacles' tracks. Checkpoints run through `auv-policy`, so plotting needs
//! no libtorch. [`cli`] holds `auv plot`'s arguments and entry point.

pub mod cli;
pub mod error;

pub use error::{PlotError, Result};

use auv_bridge::episode::record_episode;
use auv_bridge::eval::{policy_by_name, prepare_world, Policy};
use auv_bridge::SimConfig;
use auv_plugins::seed::episode_seed;
use auv_policy::eval::load_scene;
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::Deserialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Deserialize)]
pub struct EpisodeLine {
    #[serde(rename = "return")]
    pub ret: f64,
    pub length: u32,
    pub outcome: String,
}

/// One run's episode log and its label.
pub struct RunLog {
    pub label: String,
    pub episodes: Vec<EpisodeLine>,
}

pub fn read_run(dir: &Path) -> Result<RunLog> {
    let p = dir.join("episodes.jsonl");
    let text = std::fs::read_to_string(&p).map_err(|e| PlotError::io(&p, e))?;
    let mut episodes = Vec::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let e: EpisodeLine = serde_json::from_str(line)
            .map_err(|e| PlotError::Other(format!("{}:{}: {e}", p.display(), i + 1)))?;
        episodes.push(e);
    }
    // Label: the algorithm from config.json if present, else the directory name.
    let name = dir
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| dir.display().to_string());
    let cfg_path = dir.join("config.json");
    let algo = match std::fs::read_to_string(&cfg_path) {
        Ok(t) => {
            let v: serde_json::Value =
                serde_json::from_str(&t).map_err(|e| PlotError::json(&cfg_path, e))?;
            v.get("algo").and_then(|a| a.as_str()).map(str::to_string)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(PlotError::io(&cfg_path, e)),
    };
    let label = match algo {
        Some(a) if a != name => format!("{name} ({a})"),
        _ => name,
    };
    Ok(RunLog { label, episodes })
}

/// Mean return of consecutive blocks of `block` episodes: (block index × block, mean).
pub fn block_means(eps: &[EpisodeLine], block: usize) -> Vec<(f64, f64)> {
    eps.chunks(block)
        .enumerate()
        .filter(|(_, c)| c.len() == block)
        .map(|(i, c)| {
            (
                ((i + 1) * block) as f64,
                c.iter().map(|e| e.ret).sum::<f64>() / block as f64,
            )
        })
        .collect()
}

/// (episode index, length) of successful episodes.
pub fn success_lengths(eps: &[EpisodeLine]) -> Vec<(f64, f64)> {
    eps.iter()
        .enumerate()
        .filter(|(_, e)| e.outcome == "success")
        .map(|(i, e)| (i as f64, e.length as f64))
        .collect()
}

fn err<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError::Other(format!("plot: {e}"))
}

type Series = (String, Vec<(f64, f64)>);

fn line_chart<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    points: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    let all = series.iter().flat_map(|s| s.1.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in all {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    let pad = ((y1 - y0) * 0.05).max(1e-6);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1.max(x0 + 1.0), (y0 - pad)..(y1 + pad))
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .draw()
        .map_err(err)?;
    for (i, (label, pts)) in series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        if points {
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 2, color.filled())))
                .map_err(err)?
                .label(label.as_str())
                .legend(move |(x, y)| Circle::new((x + 10, y), 3, color.filled()));
        } else {
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
                .map_err(err)?
                .label(label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// Draws the same figure into `stem.png` and `stem.svg`.
macro_rules! render {
    ($out:expr, $stem:expr, $w:expr, $h:expr, |$root:ident| $body:expr) => {{
        let png = $out.join(format!("{}.png", $stem));
        let svg = $out.join(format!("{}.svg", $stem));
        {
            let $root = BitMapBackend::new(&png, ($w, $h)).into_drawing_area();
            $body?;
        }
        {
            let $root = SVGBackend::new(&svg, ($w, $h)).into_drawing_area();
            $body?;
        }
        vec![png, svg]
    }};
}

/// Learning-curve figures for one or more runs; returns the files written.
pub fn plot_runs(runs: &[PathBuf], out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).map_err(|e| PlotError::io(out, e))?;
    let logs = runs
        .iter()
        .map(|r| read_run(r))
        .collect::<Result<Vec<_>>>()?;
    let reward: Vec<Series> = logs
        .iter()
        .map(|l| (l.label.clone(), block_means(&l.episodes, 10)))
        .collect();
    let steps: Vec<Series> = logs
        .iter()
        .map(|l| (l.label.clone(), success_lengths(&l.episodes)))
        .collect();
    let mut files = render!(out, "reward_per_10_episodes", 900, 560, |root| line_chart(
        root,
        "Average return per 10 episodes",
        "episode",
        "mean return",
        &reward,
        false
    ));
    files.extend(render!(
        out,
        "steps_per_successful_episode",
        900,
        560,
        |root| line_chart(
            root,
            "Steps per successful episode",
            "episode",
            "steps",
            &steps,
            true
        )
    ));
    Ok(files)
}

/// One point of a robustness curve: the pooled counts of the evaluations at `x`.
#[derive(Debug, Clone, PartialEq)]
pub struct RatePoint {
    pub x: f64,
    pub episodes: u64,
    pub success: u64,
    pub collision: u64,
}

/// One policy's robustness curve.
#[derive(Debug, Clone)]
pub struct RateSeries {
    pub label: String,
    pub points: Vec<RatePoint>,
}

/// One panel of [`plot_rate_curves`]: a rate in percent with its Wilson 95 % interval.
fn rate_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    series: &[RateSeries],
    count: fn(&RatePoint) -> u64,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let pct = |k: u64, n: u64| 100.0 * k as f64 / n.max(1) as f64;
    let ci = |p: &RatePoint| {
        let [lo, hi] = auv_bridge::eval::wilson95(count(p), p.episodes);
        (100.0 * lo, 100.0 * hi)
    };
    let pts = || series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1) = (f64::MAX, f64::MIN);
    let (mut y0, mut y1) = (f64::MAX, f64::MIN);
    for p in pts() {
        let (lo, hi) = ci(p);
        x0 = x0.min(p.x);
        x1 = x1.max(p.x);
        y0 = y0.min(lo);
        y1 = y1.max(hi);
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 100.0);
    }
    let xpad = ((x1 - x0) * 0.06).max(1e-3);
    let ypad = ((y1 - y0) * 0.05).max(0.5);
    let (y0, y1) = ((y0 - ypad).max(0.0), (y1 + ypad).min(100.0));
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d((x0 - xpad)..(x1 + xpad), y0..y1.max(y0 + 1.0))
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc("% of episodes (Wilson 95 % CI)")
        .draw()
        .map_err(err)?;
    let n = series.len() as f64;
    for (i, s) in series.iter().enumerate() {
        let color = CURVE_COLORS[i % CURVE_COLORS.len()];
        // Each series is shifted a little along x so that the intervals do not hide each other.
        let dx = (x1 - x0).max(1e-3) * 0.008 * (i as f64 - (n - 1.0) / 2.0);
        let mut pts: Vec<&RatePoint> = s.points.iter().collect();
        pts.sort_by(|a, b| a.x.total_cmp(&b.x));
        let line = pts.iter().map(|p| (p.x + dx, pct(count(p), p.episodes)));
        if dashed(i) {
            chart
                .draw_series(DashedLineSeries::new(line, 8, 5, color.stroke_width(2)))
                .map_err(err)?;
        } else {
            chart
                .draw_series(LineSeries::new(line, color.stroke_width(2)))
                .map_err(err)?;
        }
        chart
            .draw_series(pts.iter().map(|p| {
                let (lo, hi) = ci(p);
                ErrorBar::new_vertical(
                    p.x + dx,
                    lo,
                    pct(count(p), p.episodes),
                    hi,
                    color.filled(),
                    6,
                )
            }))
            .map_err(err)?;
    }
    Ok(())
}

/// Whether curve `i` is dashed: the colours repeat after ten curves, the line style tells them apart.
fn dashed(i: usize) -> bool {
    (i / CURVE_COLORS.len()) % 2 == 1
}

/// Colours of the robustness curves (Tableau 10): distinct on white, in print and on screen.
const CURVE_COLORS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Success rate and collision rate against a sonar parameter, side by side, one line per
/// series with the Wilson 95 % interval of each point: `stem.png` and `stem.svg` in `out`.
pub fn plot_rate_curves(
    out: &Path,
    stem: &str,
    title: &str,
    x_label: &str,
    series: &[RateSeries],
) -> Result<Vec<PathBuf>> {
    if series.iter().all(|s| s.points.is_empty()) {
        return Err(PlotError::Other(format!("{stem}: no points to draw")));
    }
    std::fs::create_dir_all(out).map_err(|e| PlotError::io(out, e))?;
    let png = out.join(format!("{stem}.png"));
    let svg = out.join(format!("{stem}.svg"));
    const WIDTH: u32 = 1400;
    let (_, lines) = legend_layout(WIDTH, series);
    // The panels keep their height whatever the legend takes below them.
    let size = (WIDTH, 530 + 26 * lines);
    draw_rates(
        BitMapBackend::new(&png, size).into_drawing_area(),
        title,
        x_label,
        series,
    )?;
    draw_rates(
        SVGBackend::new(&svg, size).into_drawing_area(),
        title,
        x_label,
        series,
    )?;
    Ok(vec![png, svg])
}

/// Legend entries a line (up to four, as many as the longest label leaves room for at about
/// 9 px a character) and the lines they take, for a figure `width` pixels wide.
fn legend_layout(width: u32, series: &[RateSeries]) -> (i32, u32) {
    let longest = series
        .iter()
        .map(|s| s.label.chars().count())
        .max()
        .unwrap_or(0);
    let entry = 36 + 9 * longest as i32 + 24;
    let per_line = ((width as i32 - 80) / entry).clamp(1, 4);
    (per_line, series.len().div_ceil(per_line as usize) as u32)
}

fn draw_rates<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    series: &[RateSeries],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(err)?;
    // The legend below the panels, so that it hides no point.
    let (w, h) = root.dim_in_pixel();
    let (per_line, lines) = legend_layout(w, series);
    let (charts, legend) = root.split_vertically(h.saturating_sub(12 + 26 * lines));
    let panels = charts.split_evenly((1, 2));
    rate_panel(&panels[0], "success", x_label, series, |p| p.success)?;
    rate_panel(&panels[1], "collision", x_label, series, |p| p.collision)?;
    let col = (w as i32 - 80) / per_line;
    for (i, s) in series.iter().enumerate() {
        let color = CURVE_COLORS[i % CURVE_COLORS.len()];
        let (x, y) = (
            70 + col * (i as i32 % per_line),
            14 + 26 * (i as i32 / per_line),
        );
        let segments: &[(i32, i32)] = if dashed(i) {
            &[(0, 8), (12, 20), (24, 28)]
        } else {
            &[(0, 28)]
        };
        for &(a, b) in segments {
            legend
                .draw(&PathElement::new(
                    vec![(x + a, y), (x + b, y)],
                    color.stroke_width(3),
                ))
                .map_err(err)?;
        }
        legend
            .draw(&Text::new(
                s.label.as_str(),
                (x + 36, y - 8),
                ("sans-serif", 16),
            ))
            .map_err(err)?;
    }
    root.present().map_err(err)
}

/// A recorded episode as `auv_bridge::episode::EpisodeRecord` serialises it.
#[derive(Debug, Clone, Deserialize)]
pub struct RecordFile {
    pub outcome: String,
    pub steps: u32,
    pub path: Vec<[f64; 3]>,
    #[serde(default)]
    pub obstacles: Vec<TrackFile>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct TrackFile {
    pub half_extents: [f64; 3],
    pub centers: Vec<[f64; 3]>,
}

fn wire_box(c: [f64; 3], h: [f64; 3]) -> Vec<Vec<(f64, f64, f64)>> {
    let corner = |sx: f64, sy: f64, sz: f64| (c[0] + sx * h[0], c[1] + sy * h[1], c[2] + sz * h[2]);
    let mut edges = Vec::new();
    for &s in &[-1.0, 1.0] {
        for &t in &[-1.0, 1.0] {
            edges.push(vec![corner(-1.0, s, t), corner(1.0, s, t)]);
            edges.push(vec![corner(s, -1.0, t), corner(s, 1.0, t)]);
            edges.push(vec![corner(s, t, -1.0), corner(s, t, 1.0)]);
        }
    }
    edges
}

fn path_chart<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    rec: &RecordFile,
    world: ([f64; 3], [f64; 3]),
    title: &str,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    let (lo, hi) = world;
    // Plot axes: x (right), y (forward, the long axis) drawn as depth, z up.
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(10)
        .build_cartesian_3d(lo[0]..hi[0], lo[2]..hi[2], lo[1]..hi[1])
        .map_err(err)?;
    chart.with_projection(|mut p| {
        p.pitch = 0.45;
        p.yaw = 0.75;
        p.scale = 0.9;
        p.into_matrix()
    });
    chart.configure_axes().draw().map_err(err)?;
    let map = |p: &[f64; 3]| (p[0], p[2], p[1]);
    for (i, t) in rec.obstacles.iter().enumerate() {
        let color = Palette99::pick(i + 1).to_rgba();
        chart
            .draw_series(LineSeries::new(
                t.centers.iter().map(map),
                color.mix(0.6).stroke_width(1),
            ))
            .map_err(err)?;
        // The obstacle at the end of the episode, as a wire box.
        if let Some(c) = t.centers.last() {
            for e in wire_box(*c, t.half_extents) {
                chart
                    .draw_series(LineSeries::new(
                        e.iter().map(|p| (p.0, p.2, p.1)),
                        color.stroke_width(1),
                    ))
                    .map_err(err)?;
            }
        }
    }
    chart
        .draw_series(LineSeries::new(
            rec.path.iter().map(map),
            RED.stroke_width(3),
        ))
        .map_err(err)?
        .label(format!("AUV path ({}, {} steps)", rec.outcome, rec.steps))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(3)));
    if let (Some(s), Some(e)) = (rec.path.first(), rec.path.last()) {
        chart
            .draw_series([
                Circle::new(map(s), 5, GREEN.filled()),
                Circle::new(map(e), 5, BLUE.filled()),
            ])
            .map_err(err)?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// The 3D path diagram of one episode; `world` is the scene's box (min, max).
pub fn plot_path(
    rec: &RecordFile,
    world: ([f64; 3], [f64; 3]),
    out: &Path,
    stem: &str,
    title: &str,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).map_err(|e| PlotError::io(out, e))?;
    if rec.path.is_empty() {
        return Err(PlotError::Other("the episode has no path".into()));
    }
    Ok(render!(out, stem, 900, 800, |root| path_chart(
        root, rec, world, title
    )))
}

/// Where the episode of a path diagram comes from.
#[derive(Debug, Clone, Copy)]
pub enum PathSource<'a> {
    /// A checkpoint's policy (any algorithm; a checkpoint or run directory).
    Checkpoint(&'a Path),
    /// A scripted policy (any of `auv_bridge::eval::POLICY_NAMES`).
    Policy(&'a str),
    /// An episode recorded as JSON (`EpisodeRecord`).
    Record(&'a Path),
}

/// A path diagram to draw: one episode of `source` on `scene`.
#[derive(Debug, Clone, Copy)]
pub struct PathFigure<'a> {
    pub source: PathSource<'a>,
    /// Default: the checkpoint's own; required for a scripted policy or a record.
    pub scene: Option<&'a str>,
    /// Base seed and episode index: the episode seed is `episode_seed(seed, episode)`.
    pub seed: u64,
    pub episode: u64,
    pub stochastic: bool,
    pub out: &'a Path,
    /// File stem of the figure.
    pub name: &'a str,
}

/// Records (or reads) the episode of `fig` and draws its 3D path diagram.
pub fn plot_episode_path(fig: &PathFigure) -> Result<Vec<PathBuf>> {
    let scene_for = |what: &str| {
        let name = fig
            .scene
            .ok_or_else(|| PlotError::Other(format!("{what} needs a scene (--scene)")))?;
        Ok::<_, PlotError>(load_scene(name)?)
    };
    let (rec, world, label) = match fig.source {
        PathSource::Record(path) => {
            let scene = scene_for("a recorded episode")?;
            let text = std::fs::read_to_string(path).map_err(|e| PlotError::io(path, e))?;
            let rec: RecordFile =
                serde_json::from_str(&text).map_err(|e| PlotError::json(path, e))?;
            (rec, scene.world, path.display().to_string())
        }
        PathSource::Checkpoint(ck) => {
            let mut setup = auv_policy::eval::eval_setup(ck, fig.scene, 1, fig.stochastic)?;
            let rec = record(&setup.sim, fig, setup.policy.as_mut())?;
            (rec, setup.sim.scene.world, ck.display().to_string())
        }
        PathSource::Policy(name) => {
            let mut sim = SimConfig::new(scene_for("a scripted policy")?);
            sim.cpm.action_conditioned = true;
            prepare_world(name, &mut sim).map_err(PlotError::policy("path policy"))?;
            let mut policy =
                policy_by_name(name, &sim, 1).map_err(PlotError::policy("path policy"))?;
            let rec = record(&sim, fig, policy.as_mut())?;
            (rec, sim.scene.world, name.to_string())
        }
    };
    let w = (world.min, world.max);
    let w = ([w.0[0], w.0[1], w.0[2]], [w.1[0], w.1[1], w.1[2]]);
    let title = format!("{label}: {} in {} steps", rec.outcome, rec.steps);
    plot_path(&rec, w, fig.out, fig.name, &title)
}

/// Records the episode of `fig` with `policy`, in the shape of a recorded file.
fn record(sim: &SimConfig, fig: &PathFigure, policy: &mut dyn Policy) -> Result<RecordFile> {
    let seed = episode_seed(fig.seed, fig.episode);
    let r = record_episode(sim, seed, policy, true)?;
    let v = serde_json::to_value(&r).map_err(|e| PlotError::json("recorded episode", e))?;
    serde_json::from_value(v).map_err(|e| PlotError::json("recorded episode", e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_means_and_success_lengths() {
        let eps: Vec<EpisodeLine> = (0..25)
            .map(|i| EpisodeLine {
                ret: i as f64,
                length: 100 + i,
                outcome: if i % 2 == 0 {
                    "success".into()
                } else {
                    "collision".into()
                },
            })
            .collect();
        assert_eq!(block_means(&eps, 10), vec![(10.0, 4.5), (20.0, 14.5)]);
        let s = success_lengths(&eps);
        assert_eq!(s.len(), 13);
        assert_eq!(s[1], (2.0, 102.0));
    }

    #[test]
    fn an_eleventh_curve_takes_the_first_colour_dashed() {
        let series = |n: usize| -> Vec<RateSeries> {
            (0..n)
                .map(|i| RateSeries {
                    label: format!("policy {i}"),
                    points: (0..5)
                        .map(|k| RatePoint {
                            x: k as f64,
                            episodes: 100,
                            success: 90 - 5 * k,
                            collision: (i as u64 + k) % 7,
                        })
                        .collect(),
                })
                .collect()
        };
        let dir = std::env::temp_dir().join(format!("auv-plot-dashed-{}", std::process::id()));
        let first_colour = |n: usize| {
            plot_rate_curves(&dir, &format!("c{n}"), "t", "x", &series(n)).unwrap();
            let svg = std::fs::read_to_string(dir.join(format!("c{n}.svg"))).unwrap();
            svg.matches("#1F77B4").count()
        };
        let (ten, eleven) = (first_colour(10), first_colour(11));
        std::fs::remove_dir_all(&dir).unwrap();
        // The eleventh curve is series 0's colour again, in dashes: many short strokes.
        assert!(eleven > ten + 10, "{ten} -> {eleven}");
        assert!(!dashed(9) && dashed(10) && dashed(19) && !dashed(20));
    }
}
