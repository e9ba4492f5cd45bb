//! `cavepi report RUN_DIR`: one self-contained HTML page of a run (docs/report.md): the
//! numbers of summary.json, the autopilot's phases, the events, plots of the tracking error,
//! depth and heading error, a contact sheet of key frames with the perception's overlay, and
//! the survey's plan view. Everything is inline (images as `data:` URIs, plots as SVG): the
//! page opens anywhere, from a mail attachment too. The same run folder gives the same page,
//! byte for byte.

use anyhow::{anyhow, bail, Context, Result};
use base64::Engine;
use cavepi_autonomy::Decision;
use cavepi_core::messages::{LineObservation, RgbImage, TrackingSignal};
use cavepi_eval::plots::axis_range;
use cavepi_ros2::msg::Header;
use cavepi_ros2::record::{jpeg, overlay_markers, read_dive, Dive, ImageMarker};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::Value;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// `cavepi report`'s arguments.
#[derive(clap::Args)]
pub(crate) struct ReportArgs {
    /// The run's folder (`sim --out`, `run --out`, a node's `--out`): summary.json,
    /// samples.csv, the plots, dive/ (the record, for frames, phases, heading error and
    /// events), survey.csv and survey.json, whichever are there.
    run_dir: PathBuf,
    /// The page to write (default: RUN_DIR/report.html).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Key frames on the contact sheet (the events' frames first, then evenly spaced).
    #[arg(long, default_value_t = 12)]
    frames: usize,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

/// The PNG plots `cavepi sim` writes, embedded as they are.
const PLOT_FILES: &[(&str, &str)] = &[("trajectory.png", "Top view (twin truth): the line, the walls and the path")];

/// One row of samples.csv (the twin's truth at the control rate).
struct SampleRow {
    t_s: f64,
    depth_m: f64,
    depth_target_m: f64,
    tracking_error_cm: f64,
    yaw_deg: f64,
    phase: String,
    tracking: String,
}

/// One station of survey.csv.
struct StationRow {
    n_m: f64,
    e_m: f64,
    truth_ne_m: Option<(f64, f64)>,
}

/// What a run folder holds.
struct RunDir {
    dir: PathBuf,
    summary: Option<Value>,
    /// A vehicle's survey numbers (`cavepi run`, `cavepi survey`); the twin's are in summary.json.
    survey: Option<Value>,
    samples: Vec<SampleRow>,
    dive: Option<Dive>,
    decisions: Vec<(f64, Decision)>,
    stations: Vec<StationRow>,
    plots: Vec<(String, String, Vec<u8>)>,
}

/// One event of the run, for the table and the key frames.
struct EventRow {
    t_s: f64,
    what: String,
}

/// `cavepi report RUN_DIR`.
pub(crate) fn report(a: ReportArgs) -> Result<()> {
    if a.frames > 200 {
        bail!("--frames {}: at most 200 key frames", a.frames);
    }
    let run = load(&a.run_dir)?;
    let out = a.out.clone().unwrap_or_else(|| a.run_dir.join("report.html"));
    let pb = if a.quiet { ProgressBar::hidden() } else { ProgressBar::new(a.frames as u64) };
    pb.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} key frames")
            .expect("template")
            .progress_chars("=> "),
    );
    let html = page(&run, a.frames, &pb)?;
    pb.finish_and_clear();
    std::fs::write(&out, &html).with_context(|| format!("cannot write {}", out.display()))?;
    println!("wrote {} ({} kB)", out.display(), html.len().div_ceil(1000));
    Ok(())
}

fn load(dir: &Path) -> Result<RunDir> {
    if !dir.is_dir() {
        bail!("{}: not a folder (give the run's --out folder)", dir.display());
    }
    let read_json = |name: &str| -> Result<Option<Value>> {
        let p = dir.join(name);
        if !p.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
        Ok(Some(serde_json::from_str(&text).with_context(|| format!("{}: not JSON", p.display()))?))
    };
    let summary = read_json("summary.json")?;
    let survey = read_json("survey.json")?;
    let samples = match dir.join("samples.csv") {
        p if p.exists() => read_samples(&p)?,
        _ => Vec::new(),
    };
    let dive_dir = dir.join("dive");
    let dive = if dive_dir.exists() { Some(read_dive(&dive_dir)?) } else { None };
    let mut decisions = Vec::new();
    for (inputs, d) in dive.iter().flat_map(|d| &d.ticks) {
        let decision: Decision = serde_json::from_value(d.clone())
            .with_context(|| format!("{}: the decision at {:.2} s", dive_dir.display(), inputs.t_s))?;
        decisions.push((inputs.t_s, decision));
    }
    let stations = match dir.join("survey.csv") {
        p if p.exists() => read_stations(&p)?,
        _ => Vec::new(),
    };
    let mut plots = Vec::new();
    for (file, caption) in PLOT_FILES {
        let p = dir.join(file);
        if p.exists() {
            let bytes = std::fs::read(&p).with_context(|| format!("cannot read {}", p.display()))?;
            if !bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
                bail!("{}: not a PNG file", p.display());
            }
            plots.push((file.to_string(), caption.to_string(), bytes));
        }
    }
    if summary.is_none() && samples.is_empty() && dive.is_none() && stations.is_empty() {
        bail!(
            "{}: not a run folder: no summary.json, samples.csv, survey.csv or dive/ (a record: `--mcap` on sim, run and the nodes)",
            dir.display()
        );
    }
    Ok(RunDir { dir: dir.to_path_buf(), summary, survey, samples, dive, decisions, stations, plots })
}

/// The columns of a CSV file by name, checked.
fn csv_rows(path: &Path, want: &[&str]) -> Result<Vec<Vec<String>>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let idx: Vec<usize> = want
        .iter()
        .map(|w| header.iter().position(|h| h == w).ok_or_else(|| anyhow!("{}: no column `{w}`", path.display())))
        .collect::<Result<_>>()?;
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let cells: Vec<&str> = line.split(',').collect();
        if cells.len() < header.len() {
            bail!("{} line {}: {} cells, the header has {}", path.display(), i + 2, cells.len(), header.len());
        }
        rows.push(idx.iter().map(|&k| cells[k].to_string()).collect());
    }
    Ok(rows)
}

fn num(path: &Path, row: usize, col: &str, cell: &str) -> Result<f64> {
    cell.parse().map_err(|_| anyhow!("{} row {}: `{col}` = {cell:?} is not a number", path.display(), row + 1))
}

fn read_samples(path: &Path) -> Result<Vec<SampleRow>> {
    let cols = ["t_s", "depth_m", "depth_target_m", "tracking_error_cm", "yaw_deg", "phase", "tracking"];
    let mut out = Vec::new();
    for (i, r) in csv_rows(path, &cols)?.into_iter().enumerate() {
        let n = |k: usize| num(path, i, cols[k], &r[k]);
        out.push(SampleRow {
            t_s: n(0)?,
            depth_m: n(1)?,
            depth_target_m: n(2)?,
            tracking_error_cm: n(3)?,
            yaw_deg: n(4)?,
            phase: r[5].clone(),
            tracking: r[6].clone(),
        });
    }
    Ok(out)
}

fn read_stations(path: &Path) -> Result<Vec<StationRow>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let truth = text.lines().next().is_some_and(|h| h.split(',').any(|c| c == "true_n_m"));
    let cols: &[&str] = if truth { &["n_m", "e_m", "true_n_m", "true_e_m"] } else { &["n_m", "e_m"] };
    let mut out = Vec::new();
    for (i, r) in csv_rows(path, cols)?.into_iter().enumerate() {
        let n = |k: usize| num(path, i, cols[k], &r[k]);
        let truth_ne_m = if truth { Some((n(2)?, n(3)?)) } else { None };
        out.push(StationRow { n_m: n(0)?, e_m: n(1)?, truth_ne_m });
    }
    Ok(out)
}

/// `DepthHold` (samples.csv, Rust's names) as `depth_hold` (the record's, serde's).
fn snake_case(s: &str) -> String {
    let mut o = String::new();
    for (i, c) in s.chars().enumerate() {
        if c.is_uppercase() && i > 0 {
            o.push('_');
        }
        o.extend(c.to_lowercase());
    }
    o
}

/// `&`, `<`, `>` and `"` as entities.
fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            c => o.push(c),
        }
    }
    o
}

fn data_uri(mime: &str, bytes: &[u8]) -> String {
    format!("data:{mime};base64,{}", base64::engine::general_purpose::STANDARD.encode(bytes))
}

/// The autopilot's phase over time: (start, end, phase), from the record's decisions or
/// samples.csv.
fn phases(run: &RunDir) -> Vec<(f64, f64, String)> {
    let points: Vec<(f64, String)> = if !run.decisions.is_empty() {
        run.decisions
            .iter()
            .map(|(t, d)| (*t, serde_json::to_value(d.status.phase).ok().and_then(|v| v.as_str().map(str::to_string))))
            .map(|(t, p)| (t, p.unwrap_or_else(|| "unknown".into())))
            .collect()
    } else {
        run.samples.iter().map(|s| (s.t_s, snake_case(&s.phase))).collect()
    };
    let mut spans: Vec<(f64, f64, String)> = Vec::new();
    for (t, p) in points {
        match spans.last_mut() {
            Some(last) if last.2 == p => last.1 = t,
            Some(last) => {
                last.1 = t;
                spans.push((t, t, p));
            }
            None => spans.push((t, t, p)),
        }
    }
    spans
}

/// Phase changes, the line lost and found again, and the safety layer's events.
fn events(run: &RunDir, phases: &[(f64, f64, String)]) -> Vec<EventRow> {
    let mut ev: Vec<EventRow> =
        phases.iter().map(|(t0, _, p)| EventRow { t_s: *t0, what: format!("phase: {p}") }).collect();
    let mut lost = false;
    let mut mark = |t_s: f64, now_lost: bool, ev: &mut Vec<EventRow>| {
        if now_lost != lost {
            lost = now_lost;
            ev.push(EventRow { t_s, what: if now_lost { "line lost".into() } else { "line found again".into() } });
        }
    };
    if !run.decisions.is_empty() {
        for (t, d) in &run.decisions {
            for g in &d.guidance {
                mark(*t, g.guidance.direction == TrackingSignal::Lost, &mut ev);
            }
            for e in &d.events {
                let kind = serde_json::to_value(e.kind).ok().and_then(|v| v.as_str().map(str::to_string));
                ev.push(EventRow { t_s: e.t_s, what: format!("safety: {}", kind.unwrap_or_default()) });
            }
        }
    } else {
        for s in &run.samples {
            mark(s.t_s, s.tracking == "Lost", &mut ev);
        }
    }
    ev.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    ev
}

/// Intervals with the line lost, for shading the plots.
fn lost_spans(events: &[EventRow], t_end: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut from = None;
    for e in events {
        match e.what.as_str() {
            "line lost" => from = Some(e.t_s),
            "line found again" => {
                if let Some(a) = from.take() {
                    out.push((a, e.t_s));
                }
            }
            _ => {}
        }
    }
    if let Some(a) = from {
        out.push((a, t_end));
    }
    out
}

/// A step of 1, 2 or 5 times a power of ten giving about `n` ticks over `span`.
fn nice_step(span: f64, n: f64) -> f64 {
    let raw = (span / n).max(1e-12);
    let p = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * p).find(|s| *s >= raw).unwrap_or(10.0 * p)
}

/// (x, y) points.
type Series = Vec<(f64, f64)>;

/// One series of a chart: label, CSS colour, dashed, points.
struct Line<'a> {
    label: &'a str,
    color: &'a str,
    dashed: bool,
    points: Series,
}

/// A line chart as inline SVG (`shade`: x-intervals drawn pale red, e.g. the line lost).
/// `down`: the y axis grows downwards (depth).
#[allow(clippy::too_many_arguments)]
fn svg_chart(
    id: &str,
    title: &str,
    x_label: &str,
    y_label: &str,
    lines: &[Line],
    shade: &[(f64, f64)],
    down: bool,
) -> String {
    let (w, h, ml, mr, mt, mb) = (900.0, 280.0, 64.0, 16.0, 30.0, 40.0);
    let (x0, x1) = axis_range(lines.iter().flat_map(|l| l.points.iter().map(|p| p.0)));
    let (y0, y1) = axis_range(lines.iter().flat_map(|l| l.points.iter().map(|p| p.1)));
    let sx = |x: f64| ml + (x - x0) / (x1 - x0) * (w - ml - mr);
    let sy = |y: f64| {
        let f = (y - y0) / (y1 - y0);
        if down {
            mt + f * (h - mt - mb)
        } else {
            h - mb - f * (h - mt - mb)
        }
    };
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg id="{id}" class="chart" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="{w}" height="{h}" role="img" aria-label="{t}">"#,
        t = esc(title)
    );
    let _ = write!(s, r#"<text x="{}" y="18" class="title">{}</text>"#, w / 2.0, esc(title));
    for &(a, b) in shade {
        let (a, b) = (sx(a.max(x0)), sx(b.min(x1)));
        let _ = write!(
            s,
            r##"<rect x="{a:.1}" y="{mt}" width="{:.1}" height="{}" fill="#ffd7d7"/>"##,
            (b - a).max(0.5),
            h - mt - mb
        );
    }
    let step = nice_step(x1 - x0, 10.0);
    let mut t = (x0 / step).ceil() * step;
    while t <= x1 {
        let _ = write!(
            s,
            r##"<line x1="{0:.1}" x2="{0:.1}" y1="{mt}" y2="{1}" stroke="#e4e4e4"/><text x="{0:.1}" y="{2}" class="tick" text-anchor="middle">{3}</text>"##,
            sx(t),
            h - mb,
            h - mb + 16.0,
            fmt_tick(t, step)
        );
        t += step;
    }
    let step = nice_step(y1 - y0, 5.0);
    let mut t = (y0 / step).ceil() * step;
    while t <= y1 {
        let _ = write!(
            s,
            r##"<line x1="{ml}" x2="{0}" y1="{1:.1}" y2="{1:.1}" stroke="#e4e4e4"/><text x="{2}" y="{3:.1}" class="tick" text-anchor="end">{4}</text>"##,
            w - mr,
            sy(t),
            ml - 6.0,
            sy(t) + 4.0,
            fmt_tick(t, step)
        );
        t += step;
    }
    let _ = write!(
        s,
        r##"<rect x="{ml}" y="{mt}" width="{}" height="{}" fill="none" stroke="#888"/>"##,
        w - ml - mr,
        h - mt - mb
    );
    let _ = write!(
        s,
        r#"<text x="{}" y="{}" class="axis" text-anchor="middle">{}</text>"#,
        (ml + w - mr) / 2.0,
        h - 4.0,
        esc(x_label)
    );
    let _ = write!(
        s,
        r#"<text x="14" y="{0}" class="axis" text-anchor="middle" transform="rotate(-90 14 {0})">{1}</text>"#,
        (mt + h - mb) / 2.0,
        esc(y_label)
    );
    for (k, l) in lines.iter().enumerate() {
        // at most about 2000 points a line: a pixel of the chart holds two
        let every = (l.points.len() / 2000).max(1);
        let mut d = String::new();
        for (i, p) in l.points.iter().enumerate().filter(|(i, p)| i % every == 0 && p.1.is_finite()) {
            let _ = write!(d, "{}{:.1},{:.1}", if i == 0 || d.is_empty() { "M" } else { " L" }, sx(p.0), sy(p.1));
        }
        let dash = if l.dashed { r#" stroke-dasharray="6 4""# } else { "" };
        let _ = write!(s, r#"<path d="{d}" fill="none" stroke="{}" stroke-width="1.6"{dash}/>"#, l.color);
        let lx = ml + 10.0 + 170.0 * k as f64;
        let _ = write!(
            s,
            r#"<line x1="{lx}" x2="{0}" y1="{1}" y2="{1}" stroke="{2}" stroke-width="2"{dash}/><text x="{3}" y="{4}" class="tick">{5}</text>"#,
            lx + 20.0,
            mt + 12.0,
            l.color,
            lx + 24.0,
            mt + 16.0,
            esc(l.label)
        );
    }
    s.push_str("</svg>");
    s
}

fn fmt_tick(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 { 0 } else { (-step.log10().floor()) as usize };
    format!("{:.*}", decimals, if v.abs() < step * 1e-6 { 0.0 } else { v })
}

/// Phase colours (the same phase always the same colour).
fn phase_colour(p: &str) -> &'static str {
    match p {
        "disarmed" => "#9e9e9e",
        "arming" => "#ffb74d",
        "acquire" => "#4fc3f7",
        "depth_hold" => "#9575cd",
        "follow" => "#66bb6a",
        _ => "#e57373",
    }
}

fn svg_phases(spans: &[(f64, f64, String)]) -> String {
    let (w, h, ml, mr) = (900.0, 70.0, 64.0, 16.0);
    let (t0, t1) = match (spans.first(), spans.last()) {
        (Some(a), Some(b)) if b.1 > a.0 => (a.0, b.1),
        _ => (0.0, 1.0),
    };
    let sx = |t: f64| ml + (t - t0) / (t1 - t0) * (w - ml - mr);
    let mut s = format!(
        r#"<svg id="phases" class="chart" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="{w}" height="{h}" role="img" aria-label="autopilot phases">"#
    );
    for (a, b, p) in spans {
        let _ = write!(
            s,
            r#"<rect x="{:.1}" y="8" width="{:.1}" height="26" fill="{}"><title>{} {a:.1}-{b:.1} s</title></rect>"#,
            sx(*a),
            (sx(*b) - sx(*a)).max(0.5),
            phase_colour(p),
            esc(p)
        );
    }
    let mut seen: Vec<&str> = Vec::new();
    for (_, _, p) in spans {
        if !seen.contains(&p.as_str()) {
            seen.push(p);
        }
    }
    for (k, p) in seen.iter().enumerate() {
        let x = ml + 130.0 * k as f64;
        let _ = write!(
            s,
            r#"<rect x="{x}" y="46" width="14" height="14" fill="{}"/><text x="{}" y="58" class="tick">{}</text>"#,
            phase_colour(p),
            x + 18.0,
            esc(p)
        );
    }
    let _ = write!(s, r#"<text x="{}" y="26" class="tick" text-anchor="end">{t0:.0} s</text>"#, ml - 6.0);
    let _ = write!(s, r#"<text x="{}" y="58" class="tick" text-anchor="end">{t1:.0} s</text>"#, w - mr);
    s.push_str("</svg>");
    s
}

/// The survey's stations in plan (east right, north up, equal scales), with the truth.
fn svg_plan(stations: &[StationRow]) -> String {
    let side_px = 560.0;
    let m = 50.0;
    let all = stations.iter().flat_map(|s| std::iter::once((s.n_m, s.e_m)).chain(s.truth_ne_m));
    let (mut n0, mut n1, mut e0, mut e1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for (n, e) in all {
        n0 = n0.min(n);
        n1 = n1.max(n);
        e0 = e0.min(e);
        e1 = e1.max(e);
    }
    let span = (n1 - n0).max(e1 - e0).max(1.0) * 1.1;
    let (nc, ec) = ((n0 + n1) / 2.0, (e0 + e1) / 2.0);
    let sx = |e: f64| m + (e - ec + span / 2.0) / span * side_px;
    let sy = |n: f64| m + (nc + span / 2.0 - n) / span * side_px;
    let total = side_px + 2.0 * m;
    let mut s = format!(
        r#"<svg id="plan" class="chart" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {total} {total}" width="{total}" height="{total}" role="img" aria-label="survey plan view">"#
    );
    let step = nice_step(span, 6.0);
    let mut t = ((ec - span / 2.0) / step).ceil() * step;
    while t <= ec + span / 2.0 {
        let _ = write!(
            s,
            r##"<line x1="{0:.1}" x2="{0:.1}" y1="{m}" y2="{1}" stroke="#e4e4e4"/><text x="{0:.1}" y="{2}" class="tick" text-anchor="middle">{3}</text>"##,
            sx(t),
            m + side_px,
            m + side_px + 16.0,
            fmt_tick(t, step)
        );
        t += step;
    }
    let mut t = ((nc - span / 2.0) / step).ceil() * step;
    while t <= nc + span / 2.0 {
        let _ = write!(
            s,
            r##"<line x1="{m}" x2="{0}" y1="{1:.1}" y2="{1:.1}" stroke="#e4e4e4"/><text x="{2}" y="{3:.1}" class="tick" text-anchor="end">{4}</text>"##,
            m + side_px,
            sy(t),
            m - 6.0,
            sy(t) + 4.0,
            fmt_tick(t, step)
        );
        t += step;
    }
    let _ = write!(s, r##"<rect x="{m}" y="{m}" width="{side_px}" height="{side_px}" fill="none" stroke="#888"/>"##);
    let _ = write!(
        s,
        r#"<text x="{}" y="{}" class="axis" text-anchor="middle">east, m</text>"#,
        m + side_px / 2.0,
        total - 8.0
    );
    let _ = write!(
        s,
        r#"<text x="14" y="{0}" class="axis" text-anchor="middle" transform="rotate(-90 14 {0})">north, m</text>"#,
        m + side_px / 2.0
    );
    let path = |pts: &mut dyn Iterator<Item = (f64, f64)>| {
        let mut d = String::new();
        for (n, e) in pts {
            let _ = write!(d, "{}{:.1},{:.1}", if d.is_empty() { "M" } else { " L" }, sx(e), sy(n));
        }
        d
    };
    if stations.iter().all(|s| s.truth_ne_m.is_some()) && !stations.is_empty() {
        let d = path(&mut stations.iter().filter_map(|s| s.truth_ne_m));
        let _ = write!(s, r##"<path d="{d}" fill="none" stroke="#9e9e9e" stroke-width="2" stroke-dasharray="6 4"/>"##);
        let _ = write!(
            s,
            r##"<line x1="{0}" x2="{1}" y1="{2}" y2="{2}" stroke="#9e9e9e" stroke-width="2" stroke-dasharray="6 4"/><text x="{3}" y="{4}" class="tick">truth (twin)</text>"##,
            m + 8.0,
            m + 28.0,
            m + 14.0,
            m + 32.0,
            m + 18.0
        );
    }
    let d = path(&mut stations.iter().map(|s| (s.n_m, s.e_m)));
    let _ = write!(s, r##"<path d="{d}" fill="none" stroke="#1565c0" stroke-width="2"/>"##);
    for (i, st) in stations.iter().enumerate() {
        let _ = write!(
            s,
            r##"<circle cx="{:.1}" cy="{:.1}" r="3" fill="#1565c0"><title>station {i}</title></circle>"##,
            sx(st.e_m),
            sy(st.n_m)
        );
    }
    let _ = write!(
        s,
        r##"<line x1="{0}" x2="{1}" y1="{2}" y2="{2}" stroke="#1565c0" stroke-width="2"/><text x="{3}" y="{4}" class="tick">survey (the vehicle's estimates)</text>"##,
        m + 8.0,
        m + 28.0,
        m + 32.0,
        m + 32.0,
        m + 36.0
    );
    s.push_str("</svg>");
    s
}

/// A number as a reader wants it: integers whole, others to 3 decimals without trailing
/// zeros (under 0.001 in scientific notation); anything else as JSON.
fn cell(v: &Value) -> String {
    match v {
        Value::Number(n) if n.is_f64() => {
            let x = n.as_f64().unwrap_or(f64::NAN);
            if x != 0.0 && x.abs() < 1e-3 {
                format!("{x:.2e}")
            } else {
                let t = format!("{x:.3}");
                let t = t.trim_end_matches('0').trim_end_matches('.');
                if t == "-0" {
                    "0".into()
                } else {
                    t.into()
                }
            }
        }
        Value::String(s) => s.clone(),
        v => v.to_string(),
    }
}

/// `value` flattened to dotted keys (arrays of numbers as one cell).
fn flatten(prefix: &str, value: &Value, out: &mut Vec<(String, String)>) {
    match value {
        Value::Object(m) => {
            for (k, v) in m {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, v, out);
            }
        }
        Value::Array(a) if a.len() > 12 => out.push((prefix.into(), format!("[{} values]", a.len()))),
        Value::Array(a) if a.is_empty() => out.push((prefix.into(), "none".into())),
        Value::Array(a) => out.push((prefix.into(), a.iter().map(cell).collect::<Vec<_>>().join(", "))),
        Value::String(s) => out.push((prefix.into(), s.clone())),
        Value::Null => out.push((prefix.into(), "none".into())),
        v => out.push((prefix.into(), cell(v))),
    }
}

/// A key frame: the frame at capture `t_s` with its overlay, and what the vehicle did then.
struct KeyFrame {
    t_s: f64,
    why: String,
    jpeg: Vec<u8>,
    caption: String,
}

/// Which frames go on the contact sheet: the first frame at or after each event (phase
/// changes, line lost and found, safety events), then evenly spaced ones, `n` in all, in
/// time order.
fn pick_frames(obs: &[LineObservation], events: &[EventRow], n: usize) -> Vec<(usize, String)> {
    let mut picked: BTreeMap<usize, String> = BTreeMap::new();
    if obs.is_empty() || n == 0 {
        return Vec::new();
    }
    for e in events {
        if picked.len() >= n.div_ceil(2) {
            break;
        }
        if let Some(i) = obs.iter().position(|o| o.t_capture_s >= e.t_s) {
            picked.entry(i).or_insert_with(|| e.what.clone());
        }
    }
    let rest = n.saturating_sub(picked.len());
    for k in 0..rest {
        let i = ((k as f64 + 0.5) / rest as f64 * obs.len() as f64) as usize;
        picked.entry(i.min(obs.len() - 1)).or_default();
    }
    picked.into_iter().take(n).collect()
}

/// Draws the overlay Foxglove shows (the mask's samples green, the fitted segments yellow)
/// and the planner's waypoint (a red cross) into the frame.
fn draw_overlay(img: &mut RgbImage, obs: &LineObservation, waypoint_px: Option<[f64; 2]>) {
    let (w, h) = (img.width as i64, img.height as i64);
    let put = |x: i64, y: i64, c: [u8; 3], img: &mut RgbImage| {
        if (0..w).contains(&x) && (0..h).contains(&y) {
            let k = ((y * w + x) * 3) as usize;
            img.data[k..k + 3].copy_from_slice(&c);
        }
    };
    let line = |a: (f64, f64), b: (f64, f64), c: [u8; 3], r: i64, img: &mut RgbImage| {
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let f = i as f64 / n as f64;
            let (x, y) = ((a.0 + f * (b.0 - a.0)).round() as i64, (a.1 + f * (b.1 - a.1)).round() as i64);
            for dy in -r..=r {
                for dx in -r..=r {
                    put(x + dx, y + dy, c, img);
                }
            }
        }
    };
    for m in overlay_markers(Header::default(), obs) {
        let c = [m.outline_color.r, m.outline_color.g, m.outline_color.b].map(|v| (v * 255.0).round() as u8);
        if m.kind == ImageMarker::POINTS {
            for p in &m.points {
                line((p.x, p.y), (p.x, p.y), c, 1, img);
            }
        } else if m.kind == ImageMarker::LINE_LIST {
            for s in m.points.chunks_exact(2) {
                line((s[0].x, s[0].y), (s[1].x, s[1].y), c, 1, img);
            }
        }
    }
    if let Some([u, v]) = waypoint_px {
        line((u - 9.0, v - 9.0), (u + 9.0, v + 9.0), [230, 30, 30], 1, img);
        line((u - 9.0, v + 9.0), (u + 9.0, v - 9.0), [230, 30, 30], 1, img);
    }
}

/// Half size, each pixel the mean of four.
fn half(img: &RgbImage) -> RgbImage {
    let (w, h) = (img.width / 2, img.height / 2);
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let at = |xx: u32, yy: u32| img.data[((yy * img.width + xx) * 3 + c) as usize] as u32;
                let s = at(2 * x, 2 * y) + at(2 * x + 1, 2 * y) + at(2 * x, 2 * y + 1) + at(2 * x + 1, 2 * y + 1);
                data.push(((s + 2) / 4) as u8);
            }
        }
    }
    RgbImage { width: w, height: h, data }
}

fn key_frames(run: &RunDir, events: &[EventRow], n: usize, pb: &ProgressBar) -> Result<Vec<KeyFrame>> {
    let Some(dive) = &run.dive else { return Ok(Vec::new()) };
    let picks = pick_frames(&dive.observations, events, n.min(dive.frames.len()));
    pb.set_length(picks.len() as u64);
    // what the planner made of each frame, by its capture time
    let mut guidance: BTreeMap<u64, (f64, cavepi_core::messages::Guidance, String)> = BTreeMap::new();
    for ((inputs, _), (t_s, d)) in dive.ticks.iter().zip(&run.decisions) {
        let phase = serde_json::to_value(d.status.phase).ok().and_then(|v| v.as_str().map(str::to_string));
        for (entry, g) in inputs.delivered.iter().zip(&d.guidance) {
            guidance.insert(entry.t_capture_s.to_bits(), (*t_s, g.guidance, phase.clone().unwrap_or_default()));
        }
    }
    let mut out = Vec::new();
    for (i, why) in picks {
        let (frame, obs) = (&dive.frames[i], &dive.observations[i]);
        let mut img = frame.decode().with_context(|| format!("the frame captured at {:.2} s", obs.t_capture_s))?;
        let g = guidance.get(&obs.t_capture_s.to_bits());
        draw_overlay(&mut img, obs, g.and_then(|g| g.1.waypoint_px));
        let small = if img.width >= 480 { half(&img) } else { img };
        let caption = match g {
            Some((t, g, phase)) => {
                format!("delivered {t:.2} s · {phase} · {} · psi {:+.1} deg", g.direction.name(), g.psi_deg)
            }
            None => "not delivered to the planner".into(),
        };
        out.push(KeyFrame { t_s: obs.t_capture_s, why, jpeg: jpeg(&small)?, caption });
        pb.inc(1);
    }
    Ok(out)
}

fn page(run: &RunDir, n_frames: usize, pb: &ProgressBar) -> Result<String> {
    let spans = phases(run);
    let events = events(run, &spans);
    let t_end = spans.last().map_or(0.0, |s| s.1);
    let lost = lost_spans(&events, t_end);
    let title = match (&run.summary, &run.dive) {
        (Some(s), _) => format!(
            "cavepi sim · world {} · seed {}",
            s["world"].as_str().unwrap_or("?"),
            s["seed"].as_u64().map_or("?".into(), |v| v.to_string())
        ),
        (None, Some(d)) => format!("cavepi {} · {}", d.meta.host, run.dir.display()),
        (None, None) => format!("cavepi · {}", run.dir.display()),
    };
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title>\n<style>{CSS}</style></head><body>\n",
        esc(&title)
    );
    let _ = writeln!(h, "<h1>{}</h1>", esc(&title));
    let mut sources = vec![];
    if run.summary.is_some() {
        sources.push("summary.json");
    }
    if !run.samples.is_empty() {
        sources.push("samples.csv");
    }
    if run.dive.is_some() {
        sources.push("dive/ (the record)");
    }
    if !run.stations.is_empty() {
        sources.push("survey.csv");
    }
    let _ = writeln!(h, "<p class=\"from\">From {}: {}.</p>", esc(&run.dir.display().to_string()), sources.join(", "));
    if let Some(d) = &run.dive {
        let _ = writeln!(h, "<p>Perception: {}.</p>", esc(&d.meta.perception));
    } else if let Some(p) = run.summary.as_ref().and_then(|s| s["perception"].as_str()) {
        let _ = writeln!(h, "<p>Perception: {}.</p>", esc(p));
    }

    // the numbers
    h.push_str("<h2 id=\"numbers\">Numbers</h2>\n");
    match &run.summary {
        Some(s) => {
            let mut rows = Vec::new();
            let mut without = s.clone();
            if let Some(m) = without.as_object_mut() {
                m.remove("config");
            }
            flatten("", &without, &mut rows);
            h.push_str("<table id=\"summary\"><tr><th>summary.json</th><th>value</th></tr>\n");
            for (k, v) in rows {
                let _ = writeln!(h, "<tr><td><code>{}</code></td><td>{}</td></tr>", esc(&k), esc(&v));
            }
            h.push_str("</table>\n");
        }
        None => h.push_str("<p>No summary.json (a vehicle's run: the twin's truth is not there).</p>\n"),
    }
    let config =
        run.summary.as_ref().map(|s| s["config"].clone()).or_else(|| run.dive.as_ref().map(|d| d.meta.config.clone()));
    if let Some(c) = config.filter(|c| !c.is_null()) {
        let _ = writeln!(
            h,
            "<details><summary>The effective configuration</summary><pre id=\"config\">{}</pre></details>",
            esc(&serde_json::to_string_pretty(&c)?)
        );
    }

    // phases and events
    h.push_str("<h2 id=\"timeline\">Phases</h2>\n");
    if spans.is_empty() {
        h.push_str("<p>No phases: neither samples.csv nor a record.</p>\n");
    } else {
        h.push_str(&svg_phases(&spans));
        h.push('\n');
    }
    h.push_str("<h2 id=\"events\">Events</h2>\n");
    const MAX_EVENTS: usize = 300;
    h.push_str("<table id=\"event-table\"><tr><th>t, s</th><th>event</th></tr>\n");
    for e in events.iter().take(MAX_EVENTS) {
        let _ = writeln!(h, "<tr><td>{:.2}</td><td>{}</td></tr>", e.t_s, esc(&e.what));
    }
    h.push_str("</table>\n");
    if events.len() > MAX_EVENTS {
        let _ = writeln!(h, "<p>… and {} more.</p>", events.len() - MAX_EVENTS);
    }

    // plots
    h.push_str("<h2 id=\"plots\">Plots</h2>\n<p>Shaded: the line lost.</p>\n");
    if !run.samples.is_empty() {
        let follow: Vec<(f64, f64)> =
            run.samples.iter().filter(|s| s.phase == "Follow").map(|s| (s.t_s, s.tracking_error_cm)).collect();
        if !follow.is_empty() {
            let l = [Line { label: "tracking error (truth)", color: "#c62828", dashed: false, points: follow }];
            h.push_str(&svg_chart("tracking", "Tracking error while following", "t, s", "cm", &l, &lost, false));
            h.push('\n');
        }
    }
    let depth: (Series, Series) = if !run.samples.is_empty() {
        run.samples.iter().map(|s| ((s.t_s, s.depth_m), (s.t_s, s.depth_target_m))).unzip()
    } else {
        run.decisions.iter().map(|(t, d)| ((*t, d.status.depth_m), (*t, d.status.depth_target_m))).unzip()
    };
    if !depth.0.is_empty() {
        let l = [
            Line { label: "depth", color: "#1565c0", dashed: false, points: depth.0 },
            Line { label: "target", color: "#616161", dashed: true, points: depth.1 },
        ];
        h.push_str(&svg_chart("depth", "Depth", "t, s", "m (down)", &l, &lost, true));
        h.push('\n');
    }
    let psi: Vec<(f64, f64)> =
        run.decisions.iter().flat_map(|(t, d)| d.guidance.iter().map(move |g| (*t, g.guidance.psi_deg))).collect();
    if !psi.is_empty() {
        let l = [Line { label: "psi (planner)", color: "#2e7d32", dashed: false, points: psi }];
        h.push_str(&svg_chart("psi", "Heading error psi", "t, s", "deg", &l, &lost, false));
        h.push('\n');
    } else if !run.samples.is_empty() {
        let yaw = run.samples.iter().map(|s| (s.t_s, s.yaw_deg)).collect();
        let l = [Line { label: "heading", color: "#2e7d32", dashed: false, points: yaw }];
        h.push_str(&svg_chart(
            "heading",
            "Heading (no record: the planner's psi is in dive/)",
            "t, s",
            "deg",
            &l,
            &lost,
            false,
        ));
        h.push('\n');
    }
    for (file, caption, bytes) in &run.plots {
        let _ = writeln!(
            h,
            "<figure><img class=\"plot\" src=\"{}\" alt=\"{}\"><figcaption>{} ({})</figcaption></figure>",
            data_uri("image/png", bytes),
            esc(file),
            esc(caption),
            esc(file)
        );
    }

    // key frames
    h.push_str("<h2 id=\"frames\">Key frames</h2>\n");
    let frames = key_frames(run, &events, n_frames, pb)?;
    if frames.is_empty() {
        h.push_str("<p>No frames: run with <code>--mcap</code> to keep them (dive/).</p>\n");
    } else {
        h.push_str(
            "<p>The down camera at each event, then evenly spaced: the mask's samples (green), the fitted segments (yellow), the planner's waypoint (red).</p>\n<div class=\"sheet\">\n",
        );
        for f in &frames {
            let why = if f.why.is_empty() { String::new() } else { format!("<b>{}</b><br>", esc(&f.why)) };
            let _ = writeln!(
                h,
                "<figure class=\"key\"><img src=\"{}\" alt=\"frame captured at {:.2} s\"><figcaption>{why}captured {:.2} s<br>{}</figcaption></figure>",
                data_uri("image/jpeg", &f.jpeg),
                f.t_s,
                f.t_s,
                esc(&f.caption)
            );
        }
        h.push_str("</div>\n");
    }

    // survey
    h.push_str("<h2 id=\"survey\">Survey</h2>\n");
    if run.stations.is_empty() {
        h.push_str("<p>No survey.csv (<code>cavepi survey RECORD</code> makes one from a record).</p>\n");
    } else {
        let numbers = run.summary.as_ref().map(|s| &s["survey"]).filter(|s| !s.is_null()).or(run.survey.as_ref());
        if let Some(s) = numbers {
            let mut line = format!(
                "{} stations, {:.2} m of line, distance from {}",
                s["stations"],
                s["length_m"].as_f64().unwrap_or(f64::NAN),
                s["distance"].as_str().unwrap_or("?")
            );
            if let Some(e) = s["truth"]["end_error_pct"].as_f64() {
                let _ = write!(line, "; the end's horizontal error against the twin's truth: {e:.2} % of the distance");
            }
            let _ = writeln!(h, "<p>{}.</p>", esc(&line));
        }
        h.push_str(&svg_plan(&run.stations));
        h.push('\n');
    }
    h.push_str("</body></html>\n");
    Ok(h)
}

const CSS: &str =
    "body{font-family:sans-serif;margin:24px auto;max-width:1000px;padding:0 12px;box-sizing:border-box;color:#222}\
h1{font-size:22px}h2{font-size:18px;margin-top:28px;border-bottom:1px solid #ddd}\
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ddd;padding:2px 8px;text-align:left}\
.from{color:#666;font-size:13px}svg.chart{display:block;margin:8px 0;background:#fff}\
svg .title{font-size:14px;text-anchor:middle}svg .tick{font-size:11px;fill:#444}svg .axis{font-size:12px}\
img.plot{max-width:100%}.sheet{display:flex;flex-wrap:wrap;gap:6px}\
figure.key{margin:0;width:320px;font-size:11px}figure.key img{width:320px;display:block}\
pre{font-size:11px;max-height:400px;overflow:auto;background:#f6f6f6;padding:8px}";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_one_two_or_five_times_a_power_of_ten() {
        assert_eq!(nice_step(100.0, 10.0), 10.0);
        assert_eq!(nice_step(7.0, 10.0), 1.0);
        assert_eq!(nice_step(1.3, 5.0), 0.5);
        assert_eq!(nice_step(0.03, 5.0), 0.01);
        assert_eq!(fmt_tick(0.5, 0.5), "0.5");
        assert_eq!(fmt_tick(20.0, 10.0), "20");
    }

    #[test]
    fn numbers_are_shown_to_three_decimals_and_integers_whole() {
        let c = |v: Value| cell(&v);
        assert_eq!(c(serde_json::json!(3.1167074813702067)), "3.117");
        assert_eq!(c(serde_json::json!(16.15)), "16.15");
        assert_eq!(c(serde_json::json!(2.0)), "2");
        assert_eq!(c(serde_json::json!(-0.0001)), "-1.00e-4");
        assert_eq!(c(serde_json::json!(-0.0004999)), "-5.00e-4");
        assert_eq!(c(serde_json::json!(0.0)), "0");
        assert_eq!(c(serde_json::json!(1038)), "1038");
        let mut rows = Vec::new();
        flatten("", &serde_json::json!({"a": {"b": [], "c": [1.23456, 2]}, "d": null}), &mut rows);
        assert_eq!(
            rows,
            [("a.b".into(), "none".into()), ("a.c".into(), "1.235, 2".into()), ("d".into(), "none".into())]
        );
    }

    #[test]
    fn text_is_escaped_and_phase_names_are_the_records() {
        assert_eq!(esc("a<b & \"c\">"), "a&lt;b &amp; &quot;c&quot;&gt;");
        assert_eq!(snake_case("DepthHold"), "depth_hold");
        assert_eq!(snake_case("Follow"), "follow");
    }

    #[test]
    fn key_frames_are_the_events_first_then_evenly_spaced() {
        let obs: Vec<LineObservation> = (0..100)
            .map(|i| LineObservation {
                t_capture_s: i as f64 * 0.5,
                t_s: i as f64 * 0.5 + 0.2,
                width_px: 8,
                height_px: 8,
                contours: vec![],
                regions: vec![],
                mask_samples_px: vec![],
            })
            .collect();
        let ev = vec![EventRow { t_s: 10.2, what: "line lost".into() }, EventRow { t_s: 80.0, what: "late".into() }];
        let p = pick_frames(&obs, &ev, 6);
        assert_eq!(p.len(), 6);
        // the first frame at or after 10.2 s: 10.5 s; nothing at or after 80 s
        assert!(p.contains(&(21, "line lost".into())), "{p:?}");
        assert!(p.windows(2).all(|w| w[0].0 < w[1].0), "{p:?}");
        assert!(pick_frames(&[], &ev, 6).is_empty());
    }

    #[test]
    fn phases_become_spans_and_losses_become_shaded_intervals() {
        let ev = vec![
            EventRow { t_s: 1.0, what: "line lost".into() },
            EventRow { t_s: 2.0, what: "line found again".into() },
            EventRow { t_s: 5.0, what: "line lost".into() },
        ];
        assert_eq!(lost_spans(&ev, 9.0), vec![(1.0, 2.0), (5.0, 9.0)]);
    }

    #[test]
    fn a_chart_holds_its_lines_and_a_shaded_interval() {
        let pts: Vec<(f64, f64)> = (0..5000).map(|i| (i as f64 * 0.01, (i as f64 * 0.01).sin())).collect();
        let s = svg_chart(
            "c",
            "T <1>",
            "t, s",
            "m",
            &[Line { label: "a", color: "red", dashed: false, points: pts }],
            &[(1.0, 2.0)],
            false,
        );
        assert!(s.starts_with("<svg id=\"c\"") && s.ends_with("</svg>"));
        assert!(s.contains("T &lt;1&gt;") && s.contains("#ffd7d7"));
        // thinned to about 2000 points
        let path = s.split("<path d=\"").nth(1).unwrap().split('"').next().unwrap();
        let n = path.matches(" L").count() + 1;
        assert!((2000..=2600).contains(&n), "{n}");
    }
}
