//! The dive's cave survey as files: `survey.svx` (Survex), `survey.csv` (the stations), and in
//! the twin its error against the ground truth. `cavepi sim` and `cavepi run` write them into
//! their run folders; `cavepi survey RECORD` makes them from any host's dive record
//! (docs/survey.md).

use anyhow::{Context, Result};
use cavepi_autonomy::survey::{DistanceSource, Station, Survey, VisualStats};
use cavepi_autonomy::{Decision, Observed, StepObserver, SurveyConfig, Tick};
use cavepi_core::messages::{DiverCommand, SensorFrame};
use cavepi_core::messages::{LineObservation, RgbImage};
use cavepi_ros2::record::read_dive;
use cavepi_sim::runner::{RunConfig, RunObserver};
use cavepi_sim::twin::Truth;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Where the distance along the track comes from, in words.
pub fn distance_text(d: DistanceSource) -> &'static str {
    match d {
        DistanceSource::Visual => {
            "visual odometry on the down camera (phase correlation, scaled by the sonar's height)"
        }
        DistanceSource::SurgeModel => "surge model (commanded thrust through the T200 curve and the surge drag model)",
    }
}

/// The survey against the twin's ground truth: both tracks start at the first station (the
/// survey's positions are relative), the true one is the down camera's nadir.
#[derive(Debug, Clone, Serialize)]
pub struct TruthCheck {
    /// The true horizontal distance the camera travelled from the first station to the last, m.
    pub true_length_m: f64,
    /// The survey's horizontal length (dead-reckoned), m.
    pub length_m: f64,
    /// The horizontal distance between the last station and the true end, m.
    pub end_error_m: f64,
    /// `end_error_m` as a percentage of `true_length_m`.
    pub end_error_pct: f64,
    /// The largest horizontal error of any station, m.
    pub max_station_error_m: f64,
    /// The largest depth error of any station, m.
    pub max_depth_error_m: f64,
}

/// What summary.json's `survey` key holds.
#[derive(Debug, Clone, Serialize)]
pub struct SurveySummary {
    /// Number of stations.
    pub stations: usize,
    /// The survey's horizontal length, m.
    pub length_m: f64,
    /// The settings.
    pub config: SurveyConfig,
    /// Where the distance comes from.
    pub distance: &'static str,
    /// Visual odometry: the frame intervals it measured and those the surge model bridged.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub visual: Option<VisualStats>,
    /// Against the ground truth (the twin).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth: Option<TruthCheck>,
}

/// Each station's true position (north, east, depth), and the survey's errors.
pub type Checked = (Vec<[f64; 3]>, TruthCheck);

/// A survey made while the twin runs, with the truth kept to check it.
pub struct SimSurvey {
    survey: Survey,
    /// (t, camera NED) at each log instant.
    truth: Vec<(f64, [f64; 3])>,
}

impl SimSurvey {
    /// An empty survey for `cfg`'s vehicle.
    pub fn new(cfg: &RunConfig) -> Self {
        Self { survey: new_survey(cfg), truth: Vec::new() }
    }

    /// The survey, its stations, and against the truth.
    pub fn finish(&self) -> (&Survey, Vec<Station>, Option<Checked>) {
        let st = self.survey.stations();
        let check = check(&st, &self.truth);
        (&self.survey, st, check)
    }
}

/// Nice 19 for the calling thread (on Linux a thread's nice value is its own): below
/// everything at the default priority, but never starved. A failure leaves it as it was.
fn nice_19() {
    #[cfg(target_os = "linux")]
    // SAFETY: setpriority reads no memory of ours; who = 0 is the calling thread
    unsafe {
        libc::setpriority(libc::PRIO_PROCESS, 0, 19);
    }
}

/// SCHED_IDLE for the calling thread (Linux): it runs only on a core nothing else wants. A
/// failure leaves the priority as it was.
fn idle_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: sched_setscheduler only reads the parameter passed; pid 0 is the calling thread
    unsafe {
        let param = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(0, libc::SCHED_IDLE, &param);
    }
}

/// A [`Tick`] with its parts owned, to cross to the survey's thread.
struct OwnedTick {
    t_s: f64,
    delivered: Vec<Observed>,
    sensors: Option<SensorFrame>,
    diver: DiverCommand,
    decision: Decision,
}

/// What the survey's thread is given, in the run's order.
enum Job {
    Frame(f64, RgbImage),
    Tick(Box<OwnedTick>),
    /// The twin's time and the camera's true position (NED).
    Truth(f64, [f64; 3]),
}

/// How the jobs reach the survey's thread.
enum JobSender {
    /// The twin: the mission waits when the thread falls 64 jobs behind.
    Waits(std::sync::mpsc::SyncSender<Job>),
    /// A vehicle: its loops never wait; a frame is dropped while `LOSSY_FRAMES` wait.
    Never(std::sync::mpsc::Sender<Job>),
}

/// A vehicle's survey drops a frame while this many wait for the thread.
const LOSSY_FRAMES: usize = 8;

/// A [`SimSurvey`] on its own thread: the host hands it copies of each frame and tick, in
/// order, so the survey is the same as on the host's thread, and the correlation of the
/// frames runs beside the mission rather than in its time. In the twin it runs at the idle
/// priority (below the record's writer and a live view's clients) and the mission waits when
/// the thread falls 64 jobs behind (nothing is dropped); on a vehicle it runs at nice 19 and
/// nothing waits: a frame that comes while 8 wait is dropped and counted (the next one is
/// correlated with the last one taken, over the longer interval), and ticks always go
/// through.
pub struct BackgroundSurvey {
    tx: Option<JobSender>,
    worker: Option<std::thread::JoinHandle<SimSurvey>>,
    frames: bool,
    /// Frames sent and not yet taken by the thread.
    waiting: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    dropped_frames: u64,
}

impl BackgroundSurvey {
    /// Starts the thread for `cfg`'s survey; `lossy`: a vehicle's (see the type).
    pub fn start(cfg: &RunConfig, lossy: bool) -> Result<Self> {
        let (tx, rx) = if lossy {
            let (tx, rx) = std::sync::mpsc::channel::<Job>();
            (JobSender::Never(tx), rx)
        } else {
            let (tx, rx) = std::sync::mpsc::sync_channel::<Job>(64);
            (JobSender::Waits(tx), rx)
        };
        let waiting = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let taken = waiting.clone();
        let mut s = SimSurvey::new(cfg);
        let worker = std::thread::Builder::new()
            .name("survey".into())
            .spawn(move || {
                if lossy {
                    // a vehicle's survey must end soon after the dive: never starved
                    nice_19();
                } else {
                    // below the record's writer (nice 19) and a live view's clients: only
                    // the time nothing else wants
                    idle_priority();
                }
                for job in rx {
                    match job {
                        Job::Frame(t_s, image) => {
                            s.survey.frame(t_s, &image);
                            taken.fetch_sub(1, std::sync::atomic::Ordering::Relaxed);
                        }
                        Job::Tick(t) => s.survey.tick(&Tick {
                            t_s: t.t_s,
                            delivered: &t.delivered,
                            sensors: t.sensors.as_ref(),
                            diver: t.diver,
                            decision: &t.decision,
                        }),
                        Job::Truth(t_s, cam) => s.truth.push((t_s, cam)),
                    }
                }
                s
            })
            .context("starting the survey's thread")?;
        let frames = cfg.autonomy.survey.distance == DistanceSource::Visual;
        Ok(Self { tx: Some(tx), worker: Some(worker), frames, waiting, dropped_frames: 0 })
    }

    /// Waits for the thread to take every job and returns the survey (once; an error after).
    pub fn finish(&mut self) -> Result<SimSurvey> {
        drop(self.tx.take());
        let worker = self.worker.take().ok_or_else(|| anyhow::anyhow!("the survey was finished before"))?;
        worker.join().map_err(|_| anyhow::anyhow!("the survey's thread panicked"))
    }

    /// Frames a vehicle's survey dropped because the thread was behind.
    pub fn dropped_frames(&self) -> u64 {
        self.dropped_frames
    }

    fn send(&self, job: Job) {
        // a thread that stopped (a panic) is reported by finish
        match &self.tx {
            Some(JobSender::Waits(tx)) => {
                let _ = tx.send(job);
            }
            Some(JobSender::Never(tx)) => {
                let _ = tx.send(job);
            }
            None => {}
        }
    }
}

impl StepObserver for BackgroundSurvey {
    fn frame(&mut self, t_s: f64, image: &RgbImage, _obs: &LineObservation) {
        if !self.frames {
            return;
        }
        use std::sync::atomic::Ordering::Relaxed;
        if matches!(self.tx, Some(JobSender::Never(_))) && self.waiting.load(Relaxed) >= LOSSY_FRAMES {
            self.dropped_frames += 1;
            return;
        }
        self.waiting.fetch_add(1, Relaxed);
        self.send(Job::Frame(t_s, image.clone()));
    }

    fn tick(&mut self, tick: &Tick) {
        self.send(Job::Tick(Box::new(OwnedTick {
            t_s: tick.t_s,
            delivered: tick.delivered.to_vec(),
            sensors: tick.sensors.copied(),
            diver: tick.diver,
            decision: tick.decision.clone(),
        })));
    }
}

impl RunObserver for BackgroundSurvey {
    fn truth(&mut self, truth: &Truth, camera_ned_m: [f64; 3]) {
        self.send(Job::Truth(truth.t_s, camera_ned_m));
    }
}

/// The true position of each station (the camera at the station's time, horizontally
/// relative to the true position at the first station; `truth`: (t, camera NED) in time
/// order), and the survey's errors.
pub fn check(st: &[Station], truth: &[(f64, [f64; 3])]) -> Option<Checked> {
    let (first, last) = (st.first()?, st.last()?);
    let at = |t: f64| -> Option<[f64; 3]> {
        let i = truth.partition_point(|x| x.0 < t).clamp(1, truth.len().max(1));
        let (a, b) = (truth.get(i - 1)?, truth.get(i).unwrap_or(truth.get(i - 1)?));
        let w = if b.0 > a.0 { ((t - a.0) / (b.0 - a.0)).clamp(0.0, 1.0) } else { 0.0 };
        Some([0, 1, 2].map(|k| a.1[k] + w * (b.1[k] - a.1[k])))
    };
    let o = at(first.t_s)?;
    let truths: Vec<[f64; 3]> =
        st.iter().map(|s| at(s.t_s).map(|p| [p[0] - o[0], p[1] - o[1], p[2]])).collect::<Option<_>>()?;
    let path: Vec<[f64; 3]> = truth.iter().filter(|x| x.0 >= first.t_s && x.0 <= last.t_s).map(|x| x.1).collect();
    let true_length_m: f64 = path.windows(2).map(|w| hdist(w[0], w[1])).sum();
    let errs: Vec<f64> = st.iter().zip(&truths).map(|(s, t)| hdist([s.n_m, s.e_m, 0.0], *t)).collect();
    let end_error_m = *errs.last()?;
    let check = TruthCheck {
        true_length_m,
        length_m: last.along_m - first.along_m,
        end_error_m,
        end_error_pct: 100.0 * end_error_m / true_length_m.max(1e-9),
        max_station_error_m: errs.iter().copied().fold(0.0, f64::max),
        max_depth_error_m: st.iter().zip(&truths).map(|(s, t)| (s.depth_m - t[2]).abs()).fold(0.0, f64::max),
    };
    Some((truths, check))
}

fn hdist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// The survey a run's configuration asks for.
pub fn new_survey(cfg: &RunConfig) -> Survey {
    Survey::new(cfg.autonomy.survey, cfg.autonomy.follower, cfg.sensors.down_camera.pinhole())
}

/// Two observers as one (a survey and a dive record).
pub struct Both<'a>(pub &'a mut dyn RunObserver, pub &'a mut dyn RunObserver);

impl StepObserver for Both<'_> {
    fn frame(&mut self, t_s: f64, image: &RgbImage, obs: &LineObservation) {
        self.0.frame(t_s, image, obs);
        self.1.frame(t_s, image, obs);
    }

    fn tick(&mut self, tick: &Tick) {
        self.0.tick(tick);
        self.1.tick(tick);
    }
}

impl RunObserver for Both<'_> {
    fn truth(&mut self, truth: &Truth, camera_ned_m: [f64; 3]) {
        self.0.truth(truth, camera_ned_m);
        self.1.truth(truth, camera_ned_m);
    }
}

/// Writes `survey.svx` and `survey.csv` into `out`; `truth`: each station's true position.
pub fn write_survey(
    out: &Path,
    name: &str,
    header: &[String],
    distance: DistanceSource,
    stations: &[Station],
    truth: Option<&[[f64; 3]]>,
) -> Result<()> {
    let mut header = header.to_vec();
    header.push(format!("heading: the IMU's yaw; depth: the Bar30; distance: {}", distance_text(distance)));
    header.push("stations: the down camera's nadir at each; check it with `cavern -q -w survey.svx`".into());
    let svx = cavepi_autonomy::survey::to_svx(stations, name, &header);
    std::fs::write(out.join("survey.svx"), svx).with_context(|| format!("writing {}/survey.svx", out.display()))?;
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(out.join("survey.csv")).with_context(|| format!("{}/survey.csv", out.display()))?,
    );
    write!(csv, "station,t_s,n_m,e_m,depth_m,along_m")?;
    if truth.is_some() {
        write!(csv, ",true_n_m,true_e_m,true_depth_m,error_m")?;
    }
    writeln!(csv)?;
    for (i, s) in stations.iter().enumerate() {
        write!(csv, "{i},{:.3},{:.3},{:.3},{:.3},{:.3}", s.t_s, s.n_m, s.e_m, s.depth_m, s.along_m)?;
        if let Some(t) = truth.and_then(|t| t.get(i)) {
            write!(csv, ",{:.3},{:.3},{:.3},{:.3}", t[0], t[1], t[2], hdist([s.n_m, s.e_m, 0.0], *t))?;
        }
        writeln!(csv)?;
    }
    csv.flush()?;
    Ok(())
}

/// Finishes a vehicle's survey (`cavepi run`) and writes survey.svx, survey.csv and
/// survey.json into `out`; a survey that failed or found nothing is reported, not an error of
/// the run.
pub fn finish_vehicle_survey(who: &str, survey: &mut BackgroundSurvey, out: &Path, header: &[String]) {
    let dropped = survey.dropped_frames();
    let sim = match survey.finish() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("{who}: {e:#}: no survey written");
            return;
        }
    };
    let (sv, stations, _) = sim.finish();
    if stations.is_empty() {
        eprintln!("{who}: the vehicle never followed the line: no survey written");
        return;
    }
    let s = summary(sv, &stations, None);
    let written = write_survey(out, "dive", header, s.config.distance, &stations, None).and_then(|()| {
        std::fs::write(out.join("survey.json"), serde_json::to_string_pretty(&s)? + "\n")
            .with_context(|| format!("writing {}/survey.json", out.display()))
    });
    match written {
        Ok(()) => {
            print_survey(&s);
            if dropped > 0 {
                println!("  {:<28} {dropped} frames dropped while the survey was behind", "");
            }
        }
        Err(e) => eprintln!("{who}: {e:#}"),
    }
}

/// The summary of `stations` (and the truth check).
pub fn summary(survey: &Survey, stations: &[Station], truth: Option<TruthCheck>) -> SurveySummary {
    let cfg = *survey.config();
    let length_m = match (stations.first(), stations.last()) {
        (Some(a), Some(b)) => b.along_m - a.along_m,
        _ => 0.0,
    };
    let visual = (cfg.distance == DistanceSource::Visual).then(|| survey.visual_stats());
    SurveySummary {
        stations: stations.len(),
        length_m,
        config: cfg,
        distance: distance_text(cfg.distance),
        visual,
        truth,
    }
}

/// The survey's line of the summary table.
pub fn print_survey(s: &SurveySummary) {
    match &s.truth {
        Some(t) => println!(
            "  {:<28} {} stations, {:.2} m; end {:.2} m off the truth ({:.1} % of {:.2} m), worst station {:.2} m",
            "survey (survey.svx)",
            s.stations,
            s.length_m,
            t.end_error_m,
            t.end_error_pct,
            t.true_length_m,
            t.max_station_error_m
        ),
        None => println!("  {:<28} {} stations, {:.2} m", "survey (survey.svx)", s.stations, s.length_m),
    }
    if let Some(v) = s.visual {
        println!("  {:<28} {} frame intervals measured, {} bridged by the surge model", "", v.visual, v.bridged);
    }
}

/// `cavepi survey`'s arguments.
#[derive(clap::Args)]
pub(crate) struct SurveyArgs {
    /// The record: its directory (`<run>/dive`) or its MCAP file.
    record: PathBuf,
    /// Output folder for survey.svx and survey.csv (default: the folder the record is in).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override one key of the run's configuration, e.g. `--set survey.leg_max_m=5` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

/// `cavepi survey RECORD`: the survey of a recorded dive, from its logged ticks (the same
/// [`Survey`] the twin runs live).
pub(crate) fn survey(a: SurveyArgs) -> Result<()> {
    let dive = read_dive(&a.record)?;
    let base: RunConfig = serde_json::from_value(dive.meta.config.clone())
        .with_context(|| format!("{}: the recorded configuration", a.record.display()))?;
    let mut cfg = base.with_overrides(&a.sets)?;
    if cfg.autonomy.survey.distance == DistanceSource::Visual && dive.frames.is_empty() {
        // a control node's record: its frames are in the perception node's
        eprintln!(
            "cavepi survey: {} holds no camera frames: the distance comes from the surge model",
            a.record.display()
        );
        cfg.autonomy.survey.distance = DistanceSource::SurgeModel;
    }
    let record_dir =
        if a.record.is_dir() { a.record.clone() } else { a.record.parent().map(PathBuf::from).unwrap_or_default() };
    let out = a.out.clone().unwrap_or_else(|| record_dir.parent().map(PathBuf::from).unwrap_or_else(|| ".".into()));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    eprintln!(
        "cavepi survey: {} ({}, {} ticks) | leg_max_m {} | leg_tolerance_m {}",
        a.record.display(),
        dive.meta.host,
        dive.ticks.len(),
        cfg.autonomy.survey.leg_max_m,
        cfg.autonomy.survey.leg_tolerance_m
    );
    let sv = survey_of_dive(&cfg, &dive, a.quiet)?;
    let stations = sv.stations();
    anyhow::ensure!(!stations.is_empty(), "{}: the vehicle was never armed: nothing to survey", a.record.display());
    let header = vec![format!("cavepi survey of the dive record {} (host {})", a.record.display(), dive.meta.host)];
    let truth = check(&stations, &dive.truth_camera_ned_m);
    write_survey(
        &out,
        "dive",
        &header,
        cfg.autonomy.survey.distance,
        &stations,
        truth.as_ref().map(|t| t.0.as_slice()),
    )?;
    let s = summary(&sv, &stations, truth.map(|t| t.1));
    std::fs::write(out.join("survey.json"), serde_json::to_string_pretty(&s)? + "\n")
        .with_context(|| format!("writing {}/survey.json", out.display()))?;
    print_survey(&s);
    println!("wrote {}/survey.svx, survey.csv and survey.json", out.display());
    Ok(())
}

/// The survey of a recorded dive: its frames in capture order, each fed before the tick
/// that delivered it, and every tick.
pub fn survey_of_dive(cfg: &RunConfig, dive: &cavepi_ros2::record::Dive, quiet: bool) -> Result<Survey> {
    let mut survey = new_survey(cfg);
    let visual = cfg.autonomy.survey.distance == DistanceSource::Visual;
    let by_capture: HashMap<u64, usize> =
        dive.observations.iter().enumerate().map(|(i, o)| (o.t_capture_s.to_bits(), i)).collect();
    let pb = if quiet { ProgressBar::hidden() } else { ProgressBar::new(dive.ticks.len() as u64) };
    pb.set_style(ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} ticks (eta {eta})")?);
    let mut next_frame = 0usize;
    for (inputs, logged) in &dive.ticks {
        let decision: Decision = serde_json::from_value(logged.clone())
            .with_context(|| format!("the decision logged at {:.3} s", inputs.t_s))?;
        let mut delivered = Vec::with_capacity(inputs.delivered.len());
        for e in &inputs.delivered {
            let Some(&i) = by_capture.get(&e.t_capture_s.to_bits()) else {
                continue; // a frame the record dropped
            };
            // the frames up to this one, in capture order
            while visual && next_frame <= i {
                let obs = &dive.observations[next_frame];
                let image = dive.frames[next_frame].decode()?;
                survey.frame(obs.t_capture_s, &image);
                next_frame += 1;
            }
            let mut obs = dive.observations[i].clone();
            obs.t_s = e.t_s;
            delivered.push(Observed {
                obs,
                attitude_at_capture: e.attitude_at_capture,
                bottom_range_m: e.bottom_range_m,
            });
        }
        survey.tick(&Tick {
            t_s: inputs.t_s,
            delivered: &delivered,
            sensors: inputs.sensors.as_ref(),
            diver: inputs.diver,
            decision: &decision,
        });
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(survey)
}
