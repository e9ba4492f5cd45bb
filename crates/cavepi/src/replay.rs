//! `cavepi replay RECORD`: a dive record's frames and sensors, open loop, through the current
//! perception and autonomy (the run's configuration with `--set` on top, or another detector),
//! and where the decisions differ from the logged ones (docs/record.md).
//!
//! Every recorded frame goes through [`Perception::observe`] in capture order with its logged
//! capture and delivery times; every logged tick is stepped again ([`Autonomy::step`]) with its
//! logged sensor frame, diver command and the delivered frames' attitude and bottom range, and
//! the observations perception makes now. The decision is compared with the logged one field
//! by field. Nothing here decides anything: a host like the twin's runner and `cavepi run`.

use crate::perception::ModelArgs;
use anyhow::{Context, Result};
use cavepi_autonomy::{Observed, Segmentation, StepObserver, Tick};
use cavepi_core::messages::LineObservation;
use cavepi_ros2::record::{read_dive, RecordMeta, Recorder};
use cavepi_sim::runner::RunConfig;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

/// `cavepi replay`'s arguments.
#[derive(clap::Args)]
pub(crate) struct ReplayArgs {
    /// The record: its directory (`<run>/dive`) or its MCAP file.
    record: PathBuf,
    #[command(flatten)]
    model: ModelArgs,
    /// Override one key of the run's configuration (repeatable; see `cavepi config`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Output folder for replay.json and the replay's own record (`dive/`) (default: `replay`
    /// beside the record's directory).
    #[arg(long)]
    out: Option<PathBuf>,
    /// List at most this many differences in replay.json and on the terminal.
    #[arg(long, default_value_t = 50)]
    max_listed: usize,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

/// One field of one tick whose replayed value is not the logged one.
#[derive(Debug, Clone, Serialize)]
struct Difference {
    t_s: f64,
    field: String,
    logged: Value,
    replayed: Value,
}

/// The fields compared, from a decision's JSON, each leaf by its path: the autopilot's phase
/// and tracking, the command (`command.manual.x`, `command.arm`, ...), each guidance step's
/// psi and direction (`psi_deg[0]`), the events.
fn fields(d: &Value) -> BTreeMap<String, Value> {
    let mut f = BTreeMap::new();
    f.insert("phase".into(), d["status"]["phase"].clone());
    f.insert("tracking".into(), d["status"]["tracking"].clone());
    leaves("command", &d["command"], &mut f);
    let steps = d["guidance"].as_array().cloned().unwrap_or_default();
    f.insert("guidance_steps".into(), json!(steps.len()));
    for (i, g) in steps.iter().enumerate() {
        f.insert(format!("psi_deg[{i}]"), g["guidance"]["psi_deg"].clone());
        f.insert(format!("state[{i}]"), g["guidance"]["direction"].clone());
    }
    f.insert("events".into(), d["events"].clone());
    f
}

/// The leaves of `v` under `path` (objects by key; anything else is a leaf).
fn leaves(path: &str, v: &Value, out: &mut BTreeMap<String, Value>) {
    match v.as_object() {
        Some(m) if !m.is_empty() => {
            for (k, x) in m {
                leaves(&format!("{path}.{k}"), x, out);
            }
        }
        _ => {
            out.insert(path.to_string(), v.clone());
        }
    }
}

pub(crate) fn replay(a: ReplayArgs) -> Result<()> {
    let dive = read_dive(&a.record)?;
    let base: RunConfig = serde_json::from_value(dive.meta.config.clone())
        .with_context(|| format!("{}: the recorded configuration", a.record.display()))?;
    let cfg = base.with_overrides(&a.sets)?;
    let (detector, mut perception, mut segmenter) = crate::run::perception_from(&cfg, &a.model)?;
    let (mut autonomy, _) = crate::run::autonomy_from(&cfg, None, 0.0, true, true);
    let record_dir =
        if a.record.is_dir() { a.record.clone() } else { a.record.parent().map(PathBuf::from).unwrap_or_default() };
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| record_dir.parent().map(|p| p.join("replay")).unwrap_or_else(|| "replay".into()));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    eprintln!(
        "cavepi replay: {} ({}, {} frames as {}, {} ticks) | recorded perception: {} | replayed: {detector}{}",
        a.record.display(),
        dive.meta.host,
        dive.frames.len(),
        dive.meta.frames.as_str(),
        dive.ticks.len(),
        dive.meta.perception,
        if a.sets.is_empty() { String::new() } else { format!(" | --set {}", a.sets.join(" ")) },
    );
    let meta = RecordMeta {
        host: "replay".into(),
        config: serde_json::to_value(&cfg)?,
        perception: detector.clone(),
        frames: dive.meta.frames,
    };
    let mut rec = Recorder::create(&out.join("dive"), 0.0, &meta)?;

    let pb =
        if a.quiet { ProgressBar::hidden() } else { ProgressBar::new((dive.frames.len() + dive.ticks.len()) as u64) };
    pb.set_style(ProgressStyle::with_template(
        "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames + ticks (eta {eta})",
    )?);

    // perception, frame by frame in capture order, with the logged times
    let mut observations: Vec<LineObservation> = Vec::with_capacity(dive.frames.len());
    let mut by_capture: HashMap<u64, usize> = HashMap::new();
    let mut perception_diffs = 0usize;
    for (i, (frame, logged)) in dive.frames.iter().zip(&dive.observations).enumerate() {
        let image = frame.decode()?;
        let seg = segmenter.as_mut().map(|s| s.as_mut() as &mut dyn Segmentation);
        let (_, obs) = perception
            .observe(&image, seg, logged.t_capture_s, logged.t_s)
            .map_err(|e| anyhow::anyhow!("frame {i} (captured at {:.3} s): {e}", logged.t_capture_s))?;
        if serde_json::to_value(&obs)? != serde_json::to_value(logged)? {
            perception_diffs += 1;
        }
        rec.frame(logged.t_capture_s, &image, &obs);
        by_capture.insert(logged.t_capture_s.to_bits(), i);
        observations.push(obs);
        pb.inc(1);
    }

    // the autonomy, tick by tick
    let mut diffs: Vec<Difference> = Vec::new();
    let mut by_field: BTreeMap<String, usize> = BTreeMap::new();
    let mut ticks_differing = 0usize;
    let mut frames_missing = 0usize;
    for (inputs, logged) in &dive.ticks {
        // a vehicle's record may have dropped frames (its writer fell behind): the tick is
        // stepped with the frames the record has, and the missing ones are counted
        let delivered: Vec<Observed> = inputs
            .delivered
            .iter()
            .filter_map(|e| {
                let Some(&i) = by_capture.get(&e.t_capture_s.to_bits()) else {
                    frames_missing += 1;
                    return None;
                };
                let mut obs = observations[i].clone();
                obs.t_s = e.t_s;
                Some(Observed { obs, attitude_at_capture: e.attitude_at_capture, bottom_range_m: e.bottom_range_m })
            })
            .collect();
        let decision = autonomy.step(inputs.t_s, &delivered, inputs.sensors.as_ref(), inputs.diver)?;
        rec.tick(&Tick {
            t_s: inputs.t_s,
            delivered: &delivered,
            sensors: inputs.sensors.as_ref(),
            diver: inputs.diver,
            decision: &decision,
        });
        let (theirs, ours) = (fields(logged), fields(&serde_json::to_value(&decision)?));
        let mut differs = false;
        let keys: std::collections::BTreeSet<&String> = theirs.keys().chain(ours.keys()).collect();
        for k in keys {
            let v = theirs.get(k).cloned().unwrap_or(Value::Null);
            if ours.get(k).cloned().unwrap_or(Value::Null) != v {
                differs = true;
                *by_field.entry(k.clone()).or_default() += 1;
                diffs.push(Difference {
                    t_s: inputs.t_s,
                    field: k.clone(),
                    logged: v,
                    replayed: ours.get(k).cloned().unwrap_or(Value::Null),
                });
            }
        }
        ticks_differing += differs as usize;
        pb.inc(1);
    }
    pb.finish_and_clear();
    let stats = rec.finish()?;

    let first = diffs.first().cloned();
    let report = json!({
        "record": a.record,
        "recorded_host": dive.meta.host,
        "recorded_perception": dive.meta.perception,
        "recorded_frames": dive.meta.frames,
        "replayed_perception": detector,
        "sets": a.sets,
        "frames": dive.frames.len(),
        "frames_observed_differently": perception_diffs,
        "ticks": dive.ticks.len(),
        "ticks_differing": ticks_differing,
        "delivered_frames_missing": frames_missing,
        "differences_by_field": by_field,
        "first_difference": first,
        "differences": diffs.iter().take(a.max_listed).collect::<Vec<_>>(),
        "config": cfg,
    });
    let path = out.join("replay.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;

    println!("frames: {} ({} observed differently)", dive.frames.len(), perception_diffs);
    println!("ticks:  {} ({} with a different decision)", dive.ticks.len(), ticks_differing);
    if frames_missing > 0 {
        println!("{frames_missing} delivered frames are not in the record (dropped when its writer fell behind): the replay steps without them");
    }
    if by_field.is_empty() {
        println!("the replay decides as the run did, tick for tick");
    } else {
        println!("{:<20} {:>7}", "field", "ticks");
        for (k, n) in &by_field {
            println!("{k:<20} {n:>7}");
        }
        for d in diffs.iter().take(a.max_listed.min(10)) {
            println!("t {:8.2} s  {:<18} logged {}  replayed {}", d.t_s, d.field, short(&d.logged), short(&d.replayed));
        }
        if dive.meta.frames.as_str() == "jpeg" && perception_diffs > 0 && a.sets.is_empty() && a.model.model.is_none() {
            println!(
                "(the record's frames are JPEG: perception sees the compression's losses; record with --mcap-frames png for an exact replay)"
            );
        }
    }
    if let Some(s) = &stats {
        crate::report::print_record(s);
    }
    println!("wrote {}", path.display());
    Ok(())
}

fn short(v: &Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 60 {
        format!("{}...", s.chars().take(57).collect::<String>())
    } else {
        s
    }
}
