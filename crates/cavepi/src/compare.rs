//! `cavepi compare`: line followers side by side in the twin, over worlds, cross-currents,
//! perception latencies and seeds, with a progress bar; writes compare.json and compare.md.
//!
//! Every mission is the same as `cavepi sim` with `controller = <c>`, the world's water
//! current replaced by `--currents` m/s across the line (the direction perpendicular to the
//! world's longest line segment, rotated 90 deg to starboard of it, unless `--current-dir-deg`
//! says otherwise) and `perception_latency_s` by `--latencies`. Per controller x world x
//! current x latency the table gives, over the seeds, the mean and the standard deviation of
//! the missions' mean tracking errors, the mean of their 95th percentiles, the line-loss
//! events (mean per mission), the first lap time (mean over the missions that lapped, and how
//! many did), the mean depth error and the collisions (mean per mission).

use anyhow::{bail, Context, Result};
use cavepi_sim::runner::{run, RunConfig, Summary};
use cavepi_sim::world::{World, WorldSpec};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Arguments of `cavepi compare`.
#[derive(clap::Args)]
pub struct CompareArgs {
    /// Controllers (`paper`, `ours`), comma separated.
    #[arg(long, value_delimiter = ',', default_value = "paper,ours")]
    controllers: Vec<String>,
    /// Worlds (built-in names or TOML files), comma separated.
    #[arg(long, value_delimiter = ',', default_value = cavepi_sim::world::DEFAULT_WORLD)]
    worlds: Vec<String>,
    /// Seeds: `1..5` (inclusive) or a list `1,2,3`.
    #[arg(long, default_value = "1..5")]
    seeds: String,
    /// Water current speeds across the line, m/s, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    currents: Vec<f64>,
    /// Current direction, deg from north (default: 90 deg to starboard of the longest line segment).
    #[arg(long, allow_negative_numbers = true)]
    current_dir_deg: Option<f64>,
    /// Perception latencies, s, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "0.275")]
    latencies: Vec<f64>,
    /// Mission length, simulated seconds (140 s: start-up plus one lap of the tank).
    #[arg(long, default_value_t = 140.0)]
    duration: f64,
    /// Parallel missions (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Output folder.
    #[arg(long, default_value = "runs/compare")]
    out: PathBuf,
    /// The configuration every mission starts from.
    #[command(flatten)]
    config: crate::ConfigArgs,
}

/// One mission's numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MissionResult {
    /// Controller.
    pub controller: String,
    /// World name.
    pub world: String,
    /// Current speed across the line, m/s.
    pub current_mps: f64,
    /// Current direction, deg from north.
    pub current_dir_deg: f64,
    /// Perception latency, s.
    pub latency_s: f64,
    /// Seed.
    pub seed: u64,
    /// Mean |tracking error| over the follow phase, cm.
    pub tracking_mean_cm: f64,
    /// 95th percentile of |tracking error|, cm.
    pub tracking_p95_cm: f64,
    /// Line-loss events.
    pub lost_events: u32,
    /// Completed laps.
    pub laps: u32,
    /// First lap time, s.
    pub first_lap_s: Option<f64>,
    /// Mean depth error, cm.
    pub depth_mean_cm: f64,
    /// Collisions.
    pub collisions: u32,
    /// Progress along the line, m.
    pub progress_m: f64,
}

impl MissionResult {
    fn of(controller: &str, current_mps: f64, current_dir_deg: f64, latency_s: f64, s: &Summary) -> Self {
        Self {
            controller: controller.to_string(),
            world: s.world.clone(),
            current_mps,
            current_dir_deg,
            latency_s,
            seed: s.seed,
            tracking_mean_cm: s.tracking_error_cm.mean,
            tracking_p95_cm: s.tracking_error_cm.p95,
            lost_events: s.line_lost_events,
            laps: s.laps,
            first_lap_s: s.lap_time_s.first().copied(),
            depth_mean_cm: s.depth_error_cm.mean,
            collisions: s.collisions,
            progress_m: s.progress_m,
        }
    }
}

/// One row of the table: a controller x world x current x latency over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Controller.
    pub controller: String,
    /// World.
    pub world: String,
    /// Current across the line, m/s.
    pub current_mps: f64,
    /// Current direction, deg from north.
    pub current_dir_deg: f64,
    /// Perception latency, s.
    pub latency_s: f64,
    /// Missions (seeds).
    pub n: usize,
    /// Mean over seeds of the mean tracking error, cm.
    pub tracking_mean_cm: f64,
    /// Standard deviation over seeds of the mean tracking error, cm.
    pub tracking_mean_sd_cm: f64,
    /// Mean over seeds of the 95th percentile, cm.
    pub tracking_p95_cm: f64,
    /// Line-loss events per mission.
    pub lost_events: f64,
    /// Missions with at least one line loss.
    pub missions_lost: usize,
    /// Mean first lap time over the missions that lapped, s.
    pub lap_time_s: Option<f64>,
    /// Standard deviation of those lap times, s.
    pub lap_time_sd_s: Option<f64>,
    /// Missions that lapped.
    pub lapped: usize,
    /// Mean depth error, cm.
    pub depth_mean_cm: f64,
    /// Collisions per mission.
    pub collisions: f64,
    /// Progress along the line per mission, m.
    pub progress_m: f64,
}

/// What compare.json holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CompareReport {
    /// Mission length, s.
    pub duration_s: f64,
    /// Every mission.
    pub missions: Vec<MissionResult>,
    /// The table.
    pub rows: Vec<Row>,
}

fn mean_sd(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 { xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (m, var.sqrt())
}

/// Groups missions by controller x world x current x latency (in the order first seen) and
/// aggregates over seeds (sample standard deviations, n - 1).
pub fn aggregate(missions: &[MissionResult]) -> Vec<Row> {
    let key =
        |m: &MissionResult| (m.controller.clone(), m.world.clone(), m.current_mps.to_bits(), m.latency_s.to_bits());
    let mut keys = Vec::new();
    for m in missions {
        if !keys.contains(&key(m)) {
            keys.push(key(m));
        }
    }
    keys.iter()
        .map(|k| {
            let g: Vec<&MissionResult> = missions.iter().filter(|m| key(m) == *k).collect();
            let col = |f: &dyn Fn(&MissionResult) -> f64| g.iter().map(|m| f(m)).collect::<Vec<f64>>();
            let (tm, tsd) = mean_sd(&col(&|m| m.tracking_mean_cm));
            let laps: Vec<f64> = g.iter().filter_map(|m| m.first_lap_s).collect();
            let (lm, lsd) = mean_sd(&laps);
            Row {
                controller: g[0].controller.clone(),
                world: g[0].world.clone(),
                current_mps: g[0].current_mps,
                current_dir_deg: g[0].current_dir_deg,
                latency_s: g[0].latency_s,
                n: g.len(),
                tracking_mean_cm: tm,
                tracking_mean_sd_cm: tsd,
                tracking_p95_cm: mean_sd(&col(&|m| m.tracking_p95_cm)).0,
                lost_events: mean_sd(&col(&|m| m.lost_events as f64)).0,
                missions_lost: g.iter().filter(|m| m.lost_events > 0).count(),
                lap_time_s: (!laps.is_empty()).then_some(lm),
                lap_time_sd_s: (!laps.is_empty()).then_some(lsd),
                lapped: laps.len(),
                depth_mean_cm: mean_sd(&col(&|m| m.depth_mean_cm)).0,
                collisions: mean_sd(&col(&|m| m.collisions as f64)).0,
                progress_m: mean_sd(&col(&|m| m.progress_m)).0,
            }
        })
        .collect()
}

/// The markdown table; "vs paper" is the change of the mean tracking error against the
/// `paper` row of the same world, current and latency.
pub fn markdown(r: &CompareReport) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "{} missions of {} s; per row the mean over seeds (sd over seeds of the missions' means); lap: first lap, \
         mean over the missions that lapped (lapped/n).\n\n",
        r.missions.len(),
        r.duration_s
    ));
    s.push_str(
        "| world | current (m/s, dir) | latency (s) | controller | n | tracking mean (cm) | vs paper | p95 (cm) | \
         line-loss events (missions) | lap (s) | depth error (cm) | collisions | progress (m) |\n",
    );
    s.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for row in &r.rows {
        let paper = r.rows.iter().find(|p| {
            p.controller == "paper"
                && p.world == row.world
                && p.current_mps == row.current_mps
                && p.latency_s == row.latency_s
        });
        let vs = match paper {
            Some(p) if row.controller != "paper" && p.tracking_mean_cm > 0.0 => {
                format!("{:+.0} %", 100.0 * (row.tracking_mean_cm / p.tracking_mean_cm - 1.0))
            }
            _ => "-".into(),
        };
        let lap = match (row.lap_time_s, row.lap_time_sd_s) {
            (Some(m), Some(sd)) => format!("{m:.1} ({sd:.1}) {}/{}", row.lapped, row.n),
            _ => format!("- 0/{}", row.n),
        };
        s.push_str(&format!(
            "| {} | {:.2}, {:.0} deg | {:.3} | {} | {} | {:.2} ({:.2}) | {} | {:.1} | {:.1} ({}) | {} | {:.2} | {:.1} | {:.2} |\n",
            row.world,
            row.current_mps,
            row.current_dir_deg,
            row.latency_s,
            row.controller,
            row.n,
            row.tracking_mean_cm,
            row.tracking_mean_sd_cm,
            vs,
            row.tracking_p95_cm,
            row.lost_events,
            row.missions_lost,
            lap,
            row.depth_mean_cm,
            row.collisions,
            row.progress_m,
        ));
    }
    s
}

/// `1..5` (inclusive) or `1,2,3`.
pub fn parse_seeds(text: &str) -> Result<Vec<u64>> {
    let t = text.trim();
    let seeds: Vec<u64> = if let Some((a, b)) = t.split_once("..") {
        let (a, b): (u64, u64) = (a.trim().parse()?, b.trim().trim_start_matches('=').parse()?);
        (a..=b).collect()
    } else {
        t.split(',').map(|x| x.trim().parse::<u64>()).collect::<Result<_, _>>()?
    };
    if seeds.is_empty() {
        bail!("--seeds {text}: no seeds");
    }
    Ok(seeds)
}

/// The direction 90 deg to starboard of the world's longest line segment, deg from north.
fn across_line_deg(world: &World) -> f64 {
    let line = &world.caveline;
    let mut best = (0.0, 0.0);
    for i in 0..line.n_segments() {
        let (a, b) = line.segment(i);
        let (dn, de) = (b[0] - a[0], b[1] - a[1]);
        let len = dn.hypot(de);
        if len > best.0 {
            best = (len, de.atan2(dn).to_degrees() + 90.0);
        }
    }
    best.1.rem_euclid(360.0)
}

/// Runs the comparison.
pub fn compare(a: CompareArgs) -> Result<()> {
    use rayon::prelude::*;
    if a.duration.is_nan() || a.duration <= 0.0 {
        bail!("--duration must be > 0 s");
    }
    for c in &a.controllers {
        c.parse::<cavepi_sim::runner::ControllerKind>().map_err(anyhow::Error::msg)?;
    }
    let seeds = parse_seeds(&a.seeds)?;
    let base = a.config.load(&[format!("duration_s={}", a.duration)])?;
    let mut worlds = Vec::new();
    for w in &a.worlds {
        let spec = WorldSpec::load(w).with_context(|| format!("world {w}"))?;
        let dir = a.current_dir_deg.unwrap_or_else(|| across_line_deg(&World::new(spec.clone())));
        for &c in &a.currents {
            if !(c.is_finite() && c.abs() <= 5.0) {
                bail!("--currents: {c} is not a current in m/s");
            }
            let mut s = spec.clone();
            let d = dir.to_radians();
            s.water.current_mps = [c * d.cos(), c * d.sin(), 0.0];
            s.validate(w)?;
            worlds.push((World::new(s), c, dir));
        }
    }
    let mut jobs: Vec<(usize, String, f64, u64)> = Vec::new();
    for wi in 0..worlds.len() {
        for &lat in &a.latencies {
            for c in &a.controllers {
                for &seed in &seeds {
                    jobs.push((wi, c.clone(), lat, seed));
                }
            }
        }
    }
    let configs: Vec<RunConfig> = jobs
        .iter()
        .map(|(_, c, lat, _)| {
            base.with_overrides(&[format!("controller=\"{c}\""), format!("perception_latency_s={lat}")])
        })
        .collect::<Result<_, _>>()?;
    eprintln!(
        "cavepi compare: {} controllers x {} worlds x {} currents x {} latencies x {} seeds = {} missions of {} s",
        a.controllers.len(),
        a.worlds.len(),
        a.currents.len(),
        a.latencies.len(),
        seeds.len(),
        jobs.len(),
        a.duration
    );
    let pb = ProgressBar::new(jobs.len() as u64);
    pb.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} missions (eta {eta})")
            .expect("template"),
    );
    let pool = rayon::ThreadPoolBuilder::new().num_threads(a.jobs.unwrap_or(0)).build()?;
    let missions: Vec<MissionResult> = pool.install(|| {
        jobs.par_iter()
            .zip(configs.par_iter())
            .map(|((wi, c, lat, seed), cfg)| {
                let (world, cur, dir) = &worlds[*wi];
                let s = run(world, cfg, *seed, &mut |_| {})?.summary;
                pb.inc(1);
                Ok(MissionResult::of(c, *cur, *dir, *lat, &s))
            })
            .collect::<Result<Vec<_>, cavepi_sim::runner::ConfigError>>()
    })?;
    pb.finish_and_clear();
    let report = CompareReport { duration_s: a.duration, rows: aggregate(&missions), missions };
    write(&report, &a.out)
}

fn write(report: &CompareReport, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(out.join("compare.json"), serde_json::to_string_pretty(report)? + "\n")
        .context("writing compare.json")?;
    let md = markdown(report);
    std::fs::write(out.join("compare.md"), &md).context("writing compare.md")?;
    println!("{md}");
    println!("wrote {}", out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(controller: &str, seed: u64, track: f64, lap: Option<f64>, lost: u32) -> MissionResult {
        MissionResult {
            controller: controller.into(),
            world: "w".into(),
            current_mps: 0.1,
            current_dir_deg: 90.0,
            latency_s: 0.275,
            seed,
            tracking_mean_cm: track,
            tracking_p95_cm: 2.0 * track,
            lost_events: lost,
            laps: lap.is_some() as u32,
            first_lap_s: lap,
            depth_mean_cm: 0.1,
            collisions: 0,
            progress_m: 6.0,
        }
    }

    #[test]
    fn aggregation_over_seeds() {
        let ms = vec![
            m("paper", 1, 4.0, Some(120.0), 0),
            m("ours", 1, 1.0, Some(110.0), 0),
            m("paper", 2, 6.0, None, 2),
            m("ours", 2, 3.0, Some(130.0), 0),
        ];
        let rows = aggregate(&ms);
        assert_eq!(rows.len(), 2);
        let (p, o) = (&rows[0], &rows[1]);
        assert_eq!((p.controller.as_str(), p.n), ("paper", 2));
        assert_eq!(p.tracking_mean_cm, 5.0);
        assert!((p.tracking_mean_sd_cm - 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(p.tracking_p95_cm, 10.0);
        assert_eq!((p.lost_events, p.missions_lost), (1.0, 1));
        assert_eq!((p.lap_time_s, p.lap_time_sd_s, p.lapped), (Some(120.0), Some(0.0), 1));
        assert_eq!(o.tracking_mean_cm, 2.0);
        assert_eq!((o.lap_time_s, o.lapped), (Some(120.0), 2));
        assert!((o.lap_time_sd_s.unwrap() - 200f64.sqrt()).abs() < 1e-12);
        let md = markdown(&CompareReport { duration_s: 140.0, missions: ms, rows });
        assert!(md.contains("| ours | 2 | 2.00 (1.41) | -60 % |"), "{md}");
    }

    #[test]
    fn seeds() {
        assert_eq!(parse_seeds("1..5").unwrap(), vec![1, 2, 3, 4, 5]);
        assert_eq!(parse_seeds("1..=3").unwrap(), vec![1, 2, 3]);
        assert_eq!(parse_seeds("4, 9,17").unwrap(), vec![4, 9, 17]);
        assert!(parse_seeds("x").is_err());
    }

    #[test]
    fn across_the_rectangle() {
        let w = World::load("tank-rectangle").unwrap();
        assert!((across_line_deg(&w) - 90.0).abs() < 1e-9);
    }
}
