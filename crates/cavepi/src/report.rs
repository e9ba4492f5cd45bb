//! Running a mission with a progress bar and writing what it produced.

use crate::survey::{print_survey, write_survey, BackgroundSurvey, Both, SurveySummary};
use anyhow::{Context, Result};
use cavepi_autonomy::{StepObserver, Tick};
use cavepi_core::messages::{LineObservation, RgbImage};
use cavepi_eval::plots::{time_series, top_view, Series, TopView};
use cavepi_ros2::record::{FrameFormat, LiveView, Outputs, RecordMeta, RecordStats, Recorder, Source};
use cavepi_sim::runner::{run_observed, Outcome, RunConfig, RunObserver, Segmentation, Summary};
use cavepi_sim::twin::Truth;
use cavepi_sim::world::World;
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::Path;
use std::time::Instant;

/// A mission's dive record (`--mcap`), with the twin's ground truth.
struct SimRecorder(Recorder);

impl StepObserver for SimRecorder {
    fn frame(&mut self, t_s: f64, image: &RgbImage, obs: &LineObservation) {
        self.0.frame(t_s, image, obs);
    }

    fn tick(&mut self, tick: &Tick) {
        self.0.tick(tick);
    }
}

impl RunObserver for SimRecorder {
    fn truth(&mut self, truth: &Truth, camera_ned_m: [f64; 3]) {
        self.0.with(|r| r.truth(truth.t_s, truth, camera_ned_m, truth.tracking_error_cm));
    }
}

/// The world's guide line as laid (NED, m), a loop closed by its first point.
pub fn caveline_ned_m(world: &World) -> Vec<[f64; 3]> {
    let c = &world.caveline;
    let mut points = c.points.clone();
    if c.closed {
        points.extend(c.points.first().copied());
    }
    points
}

/// The faults `cfg` injects, for the twin's record (`/truth/faults`).
pub fn injected_faults(cfg: &RunConfig) -> Vec<cavepi_ros2::record::InjectedFault> {
    cfg.faults
        .iter()
        .map(|f| cavepi_ros2::record::InjectedFault {
            spec: serde_json::to_value(f).unwrap_or_default(),
            from_s: f.at_s,
            to_s: f.duration_s.map(|d| f.at_s + d),
        })
        .collect()
}

/// Where a host's record goes: a rosbag2 directory, a live Foxglove view, or both.
#[derive(Debug, Clone, Default)]
pub struct RecordArgs {
    /// The rosbag2 directory.
    pub dir: Option<std::path::PathBuf>,
    /// How frames are stored.
    pub frames: FrameFormat,
    /// `HOST:PORT` of the live view.
    pub foxglove: Option<String>,
    /// Wait this long for a live-view client to subscribe before starting, s.
    pub foxglove_wait_s: f64,
    /// What the host writes: the live view advertises these topics from the start.
    pub sources: &'static [Source],
    /// Drop messages rather than wait when the writer falls behind (a vehicle).
    pub lossy: bool,
}

impl RecordArgs {
    /// The outputs, with the live view started (its address printed, and a client waited
    /// for); `None` when there is nothing to record.
    pub fn outputs(&self) -> Result<Option<Outputs>> {
        if self.dir.is_none() && self.foxglove.is_none() {
            return Ok(None);
        }
        let live = match &self.foxglove {
            Some(addr) => {
                let live = LiveView::start(addr, self.sources)?;
                eprintln!("live view: {} (Foxglove: Open connection, Foxglove WebSocket)", live.url());
                if self.foxglove_wait_s > 0.0 {
                    eprintln!("waiting up to {} s for a live-view client to subscribe", self.foxglove_wait_s);
                    if !live.wait_for_subscriber(std::time::Duration::from_secs_f64(self.foxglove_wait_s)) {
                        eprintln!("no live-view client subscribed; starting anyway");
                    }
                }
                Some(live)
            }
            None => None,
        };
        Ok(Some(Outputs { dir: self.dir.clone(), live, lossy: self.lossy }))
    }
}

/// Closes a vehicle's or a node's record (shared with its threads) and says what it holds; a
/// write error is reported, not returned: the run's own end matters more.
pub fn finish_record(who: &str, recorder: Option<std::sync::Arc<std::sync::Mutex<Recorder>>>) {
    if let Some(r) = recorder {
        match r.lock().unwrap_or_else(|p| p.into_inner()).finish() {
            Ok(Some(s)) => print_record(&s),
            Ok(None) => {}
            Err(e) => eprintln!("{who}: {e:#}"),
        }
    }
}

/// The line `sim`, `run` and the nodes print for a finished record.
pub fn print_record(stats: &RecordStats) {
    let n: u64 = stats.topics.iter().map(|t| t.messages).sum();
    println!(
        "dive record: {} ({} topics, {n} messages, {:.1} MB{})",
        stats.dir.display(),
        stats.topics.len(),
        stats.bytes as f64 / 1e6,
        if stats.dropped > 0 { format!("; {} dropped: the writer fell behind", stats.dropped) } else { String::new() }
    );
}

/// Runs the mission, prints the summary table and writes the files into `out`. `net`: a
/// segmenter replacing the classical detector, and its description for the logs and
/// summary.json's `perception` key. `record`: write a dive record (rosbag2 directory with an
/// MCAP file) there.
#[allow(clippy::too_many_arguments)]
pub fn run_and_report(
    world: &World,
    cfg: &RunConfig,
    seed: u64,
    out: &Path,
    plots: bool,
    bar: bool,
    net: Option<(&mut dyn Segmentation, String)>,
    record: &RecordArgs,
) -> Result<()> {
    let perception =
        net.as_ref().map_or_else(|| cfg.autonomy.perception.classical_detector().describe(), |(_, d)| d.clone());
    let duration = cfg.duration_s.unwrap_or(world.spec.mission.duration_s);
    eprintln!(
        "cavepi sim: world {} | seed {seed} | planner {} | controller {} | {duration:.0} s | perception {:.1} Hz, latency {:.3} s | camera {}x{} | heading PID ({}, {}, {}) | depth PID ({}, {}, {}) | target {:.3} m",
        world.spec.name,
        cfg.autonomy.planner.label(),
        cfg.autonomy.controller.as_str(),
        cfg.perception_rate_hz,
        cfg.perception_latency_s,
        cfg.sensors.down_camera.width_px,
        cfg.sensors.down_camera.height_px,
        cfg.autonomy.autopilot.heading_kp,
        cfg.autonomy.autopilot.heading_ki,
        cfg.autonomy.autopilot.heading_kd,
        cfg.autonomy.autopilot.depth_kp,
        cfg.autonomy.autopilot.depth_ki,
        cfg.autonomy.autopilot.depth_kd,
        cfg.target_depth_m.unwrap_or(world.spec.mission.target_depth_m),
    );
    eprintln!("perception: {perception}");
    let pb = if bar { ProgressBar::new(duration.ceil() as u64) } else { ProgressBar::hidden() };
    pb.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} sim s ({per_sec}, eta {eta})")
            .expect("template")
            .progress_chars("=> "),
    );
    let mut recording = match record.outputs()? {
        Some(outputs) => {
            let mut effective = cfg.clone();
            let target = cfg.target_depth_m.unwrap_or(world.spec.mission.target_depth_m);
            effective.target_depth_m = Some(target);
            effective.autonomy.autopilot.depth_target_m = target;
            let meta = RecordMeta {
                host: "sim".into(),
                config: serde_json::to_value(&effective)?,
                perception: perception.clone(),
                frames: record.frames,
            };
            let mut r = Recorder::create_with(outputs, 0.0, &meta)?;
            r.with(|r| {
                r.set_caveline(&caveline_ned_m(world));
                r.set_faults(injected_faults(cfg));
                Ok(())
            });
            Some(SimRecorder(r))
        }
        None => None,
    };
    let mut survey = BackgroundSurvey::start(cfg, false)?;
    let mut both;
    let observer: &mut dyn RunObserver = match recording.as_mut() {
        Some(r) => {
            both = Both(r, &mut survey);
            &mut both
        }
        None => &mut survey,
    };
    let wall = Instant::now();
    let mut outcome =
        run_observed(world, cfg, seed, &mut |t| pb.set_position(t as u64), net.map(|(s, _)| s), observer)?;
    let stats = recording.map_or(Ok(None), |mut r| r.0.finish());
    pb.finish_and_clear();
    outcome.summary.wall_time_s = wall.elapsed().as_secs_f64();
    // the survey only looks: if its thread failed, that is reported and the mission's own
    // files are still written
    let survey = survey.finish().map_err(|e| eprintln!("cavepi sim: {e:#}: no survey written")).ok();
    let survey = survey.as_ref().map(|s| s.finish());
    let summary = survey
        .as_ref()
        .map(|(sv, stations, truth)| crate::survey::summary(sv, stations, truth.as_ref().map(|t| t.1.clone())));
    write_outputs(world, &outcome, out, plots, &perception, summary.as_ref())?;
    if let Some((_, stations, truth)) = survey.as_ref().filter(|s| !s.1.is_empty()) {
        let header = vec![format!(
            "cavepi sim: world {}, seed {seed}, controller {}",
            world.spec.name,
            cfg.autonomy.controller.as_str()
        )];
        let d = cfg.autonomy.survey.distance;
        write_survey(out, &world.spec.name, &header, d, stations, truth.as_ref().map(|t| t.0.as_slice()))?;
    }
    print_table(&outcome.summary);
    if let Some(s) = &summary {
        print_survey(s);
    }
    println!("wrote {}", out.display());
    if let Some(s) = stats? {
        print_record(&s);
    }
    Ok(())
}

fn write_outputs(
    world: &World,
    o: &Outcome,
    out: &Path,
    plots: bool,
    perception: &str,
    survey: Option<&SurveySummary>,
) -> Result<()> {
    let s = &o.summary;
    let mut value = serde_json::to_value(s)?;
    value["perception"] = serde_json::Value::String(perception.to_string());
    if let Some(survey) = survey {
        value["survey"] = serde_json::to_value(survey)?;
    }
    let json = serde_json::to_string_pretty(&value)?;
    std::fs::write(out.join("summary.json"), json + "\n").context("writing summary.json")?;
    let cfg: RunConfig = serde_json::from_value(s.config.clone())?;
    std::fs::write(out.join("config.toml"), toml::to_string_pretty(&cfg)?).context("writing config.toml")?;
    let mut csv = std::io::BufWriter::new(std::fs::File::create(out.join("samples.csv")).context("samples.csv")?);
    writeln!(csv, "t_s,cam_n_m,cam_e_m,depth_m,depth_target_m,tracking_error_cm,yaw_deg,phase,tracking,progress_m")?;
    for x in &o.samples {
        writeln!(
            csv,
            "{:.3},{:.4},{:.4},{:.4},{:.4},{:.2},{:.2},{:?},{:?},{:.3}",
            x.t_s,
            x.cam_n_m,
            x.cam_e_m,
            x.depth_m,
            x.depth_target_m,
            x.tracking_error_cm,
            x.yaw_deg,
            x.phase,
            x.tracking,
            x.progress_m
        )?;
    }
    csv.flush()?;
    if !plots {
        return Ok(());
    }
    let follow: Vec<_> = o.samples.iter().filter(|x| x.phase == cavepi_control::autopilot::Phase::Follow).collect();
    let err: Vec<(f64, f64)> = follow.iter().map(|x| (x.t_s, x.tracking_error_cm)).collect();
    time_series(
        &out.join("tracking.png"),
        &format!("{}: tracking error (ground truth, + = right of the line); red: line lost", s.world),
        "time [s]",
        "tracking error [cm]",
        &[Series { label: "camera centre to line", points: &err, color: (30, 80, 200) }],
        &o.lost_intervals,
    )?;
    let depth: Vec<(f64, f64)> = o.samples.iter().map(|x| (x.t_s, x.depth_m)).collect();
    let target: Vec<(f64, f64)> = o.samples.iter().map(|x| (x.t_s, x.depth_target_m)).collect();
    time_series(
        &out.join("depth.png"),
        &format!("{}: depth vs target (deeper is higher on the plot)", s.world),
        "time [s]",
        "depth [m]",
        &[
            Series { label: "depth", points: &depth, color: (30, 80, 200) },
            Series { label: "target", points: &target, color: (200, 40, 40) },
        ],
        &[],
    )?;
    let mut line: Vec<(f64, f64)> = world.caveline.points.iter().map(|p| (p[0], p[1])).collect();
    if world.caveline.closed {
        line.push(line[0]);
    }
    let walls: Vec<_> = world.walls.planes.iter().map(|w| ((w.a[0], w.a[1]), (w.b[0], w.b[1]))).collect();
    let path: Vec<(f64, f64)> = o.samples.iter().map(|x| (x.cam_n_m, x.cam_e_m)).collect();
    let start = path.first().copied().unwrap_or((0.0, 0.0));
    top_view(
        &out.join("trajectory.png"),
        &TopView {
            title: &format!("{}: top view", s.world),
            line: &line,
            walls: &walls,
            path: &path,
            start,
            lost: &o.lost_at,
        },
    )?;
    Ok(())
}

fn print_table(s: &Summary) {
    let t = &s.tracking_error_cm;
    let d = &s.depth_error_cm;
    let laps = if s.lap_time_s.is_empty() {
        "-".to_string()
    } else {
        s.lap_time_s.iter().map(|x| format!("{x:.1}")).collect::<Vec<_>>().join(", ")
    };
    println!();
    println!("  {:<28} {}", "world", s.world);
    println!("  {:<28} {}", "planner", s.planner);
    println!("  {:<28} {}", "seed", s.seed);
    println!(
        "  {:<28} {:.1} s sim, {:.1} s wall ({:.1}x real time)",
        "time",
        s.sim_time_s,
        s.wall_time_s,
        s.sim_time_s / s.wall_time_s.max(1e-9)
    );
    println!("  {:<28} {}", "follow phase from", s.follow_start_s.map_or("never".into(), |x| format!("{x:.1} s")));
    println!(
        "  {:<28} mean {:.1}  sd {:.1}  p95 {:.1}  max {:.1}  (n {})",
        "tracking error [cm]", t.mean, t.std, t.p95, t.max, t.n
    );
    let e = &s.tracking_error_estimated_heading_frame_cm;
    let a = &s.estimator_agreement_cm;
    println!(
        "  {:<28} mean {:.1}  (|est - truth| mean {:.1}, max {:.1}; n {})",
        "paper estimator [cm]", e.mean, a.heading_frame_mean, a.heading_frame_max, a.n
    );
    println!("  {:<28} mean {:.1}  sd {:.1}  max {:.1}", "depth error [cm]", d.mean, d.std, d.max);
    println!(
        "  {:<28} {:.2} of {:.2} m ({})",
        "progress along line",
        s.progress_m,
        s.line_length_m,
        if s.line_closed { "loop" } else { "open line" }
    );
    println!("  {:<28} {}  [{laps}] s", "laps", s.laps);
    if s.lost_after_line_end_s > 0.0 {
        println!(
            "  {:<28} {} events, {:.1} s (and {:.1} s after the line's end, not counted)",
            "line lost", s.line_lost_events, s.line_lost_time_s, s.lost_after_line_end_s
        );
    } else {
        println!("  {:<28} {} events, {:.1} s", "line lost", s.line_lost_events, s.line_lost_time_s);
    }
    println!(
        "  {:<28} {} ({:.1} s; under {} m of progress in {} s)",
        "stalls",
        s.stall_events,
        s.stalled_s,
        cavepi_sim::runner::STALL_ADVANCE_M,
        cavepi_sim::runner::STALL_WINDOW_S
    );
    println!("  {:<28} {}", "collisions", s.collisions);
    let sf = &s.safety;
    let stop = sf.safe_stop_s.map_or(String::new(), |t| format!(", safe stop at {t:.1} s"));
    println!(
        "  {:<28} {} breaches (deepest {:.2} m, fastest contact {:.2} m/s, {} events{stop})",
        "safety",
        sf.breaches.len(),
        sf.max_depth_m,
        sf.max_impact_mps,
        sf.events.len()
    );
    for b in &sf.breaches {
        println!("  {:<28} {} at {:.1} s: {}", "  BREACH", b.invariant, b.t_s, b.detail);
    }
    println!("  {:<28} {}", "completed", if s.completed { "yes" } else { "no" });
}
