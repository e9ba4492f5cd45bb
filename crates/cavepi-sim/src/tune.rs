//! Gain sweeps in the twin: the paper's grid search, and any other.
//!
//! A sweep is a list of gain pairs (heading or depth loop, Kp, Kd) times a list of seeds,
//! each job a full mission. Jobs are numbered in a fixed order, so a sweep can be split
//! into shards (`i/n` takes the jobs whose number is `i` modulo `n`), run anywhere, and
//! merged: the merged report is the same as one run's. Missions are deterministic, so the
//! results do not depend on how the jobs were spread over threads or machines.
//!
//! Table statistics, per gain pair: the mean over seeds of each mission's mean error, the
//! mean over seeds of each mission's standard deviation (the paper's "sd" column is the
//! spread within trials), and the standard deviation of the per-seed means (how much the
//! seed matters).

use crate::runner::{run, ConfigError, RunConfig, Summary};
use crate::world::{World, WorldError};
use serde::{Deserialize, Serialize};

/// Which loop a pair tunes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Loop {
    /// `autopilot.heading_kp` / `heading_kd`; scored by the tracking error.
    Heading,
    /// `autopilot.depth_kp` / `depth_kd`; scored by the depth error.
    Depth,
}

/// One gain pair, with the paper's result for it when it is one of the paper's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GainPair {
    /// The loop.
    pub loop_kind: Loop,
    /// Proportional gain.
    pub kp: f64,
    /// Derivative gain.
    pub kd: f64,
    /// The paper's (mean, sd) in cm, if reported.
    pub paper_cm: Option<[f64; 2]>,
}

/// The paper's heading grid (facts section 7): Kp, Kd, mean tracking error, sd (cm).
pub const PAPER_HEADING: [[f64; 4]; 10] = [
    [1.0, 0.0, 19.8, 26.5],
    [2.0, 0.0, 17.2, 24.1],
    [3.0, 0.0, 15.9, 22.3],
    [3.0, 0.5, 14.7, 21.6],
    [3.5, 0.5, 14.1, 20.9],
    [3.5, 0.7, 13.9, 21.2],
    [3.4, 0.7, 13.6, 20.3],
    [3.4, 0.9, 13.1, 19.8],
    [3.5, 0.9, 13.4, 21.5],
    [3.4, 1.0, 13.3, 20.0],
];

/// The paper's depth grid (facts section 7): Kp, Kd, mean depth error, sd (cm).
pub const PAPER_DEPTH: [[f64; 4]; 10] = [
    [500.0, 0.0, 3.09, 2.14],
    [500.0, 10.0, 2.98, 1.97],
    [550.0, 10.0, 2.47, 1.72],
    [600.0, 10.0, 2.39, 1.63],
    [600.0, 20.0, 2.06, 1.38],
    [600.0, 30.0, 2.61, 1.84],
    [600.0, 50.0, 1.91, 1.38],
    [600.0, 100.0, 1.80, 1.70],
    [650.0, 200.0, 2.98, 2.02],
    [720.0, 300.0, 1.92, 1.44],
];

/// The paper's pairs for a loop.
pub fn paper_pairs(loop_kind: Loop) -> Vec<GainPair> {
    let table = match loop_kind {
        Loop::Heading => &PAPER_HEADING,
        Loop::Depth => &PAPER_DEPTH,
    };
    table.iter().map(|r| GainPair { loop_kind, kp: r[0], kd: r[1], paper_cm: Some([r[2], r[3]]) }).collect()
}

/// A grid string that could not be read.
#[derive(Debug, thiserror::Error)]
#[error("grid `{grid}`: {why}")]
pub struct GridError {
    /// The grid as given.
    pub grid: String,
    /// What is wrong.
    pub why: String,
}

/// Parses `"kp=1,2,3;kd=0,0.5"` into the cartesian product of the values (Kp major), or
/// `"paper"` into the paper's pairs. Both keys are required.
pub fn parse_grid(loop_kind: Loop, grid: &str) -> Result<Vec<GainPair>, GridError> {
    let err = |why: &str| GridError { grid: grid.to_string(), why: why.to_string() };
    if grid.trim() == "paper" {
        return Ok(paper_pairs(loop_kind));
    }
    let (mut kps, mut kds) = (None, None);
    for part in grid.split(';').filter(|p| !p.trim().is_empty()) {
        let (k, vals) = part.split_once('=').ok_or_else(|| err("expected key=v1,v2,... separated by ';'"))?;
        let vals: Result<Vec<f64>, _> = vals.split(',').map(|v| v.trim().parse::<f64>()).collect();
        let vals = vals.map_err(|_| err("values must be numbers"))?;
        if vals.is_empty() || vals.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(err("values must be finite and >= 0"));
        }
        match k.trim() {
            "kp" => kps = Some(vals),
            "kd" => kds = Some(vals),
            other => return Err(err(&format!("unknown key `{other}` (expected kp and kd)"))),
        }
    }
    let (kps, kds) = (kps.ok_or_else(|| err("missing kp="))?, kds.ok_or_else(|| err("missing kd="))?);
    let mut out = Vec::new();
    for &kp in &kps {
        for &kd in &kds {
            let paper = match loop_kind {
                Loop::Heading => &PAPER_HEADING,
                Loop::Depth => &PAPER_DEPTH,
            }
            .iter()
            .find(|r| r[0] == kp && r[1] == kd)
            .map(|r| [r[2], r[3]]);
            out.push(GainPair { loop_kind, kp, kd, paper_cm: paper });
        }
    }
    Ok(out)
}

/// What to sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TuneSpec {
    /// World name or file.
    pub world: String,
    /// Seeds, each pair runs once per seed.
    pub seeds: Vec<u64>,
    /// The pairs.
    pub pairs: Vec<GainPair>,
    /// The run configuration every job starts from.
    pub base: RunConfig,
    /// The summary.json field (dotted) reported beside the table, e.g. `progress_m`.
    pub metric: String,
}

/// One mission's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobResult {
    /// Job number in the sweep's fixed order.
    pub job: usize,
    /// Index into `spec.pairs`.
    pub pair: usize,
    /// Seed.
    pub seed: u64,
    /// Tracking error mean / std, cm.
    pub tracking_cm: [f64; 2],
    /// Depth error mean / std, cm.
    pub depth_cm: [f64; 2],
    /// Laps completed.
    pub laps: u32,
    /// Line-lost events.
    pub lost_events: u32,
    /// The chosen metric's value (NaN if the field is missing or not a number).
    pub metric: f64,
}

/// A sweep's (or a shard's) results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TuneReport {
    /// What was swept.
    pub spec: TuneSpec,
    /// `(i, n)` if this is one shard of n.
    pub shard: Option<(usize, usize)>,
    /// Results in job order.
    pub jobs: Vec<JobResult>,
}

/// A sweep that could not run or merge.
#[derive(Debug, thiserror::Error)]
pub enum TuneError {
    /// The world.
    #[error(transparent)]
    World(#[from] WorldError),
    /// The configuration.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Shards that do not belong together, or a sweep with holes.
    #[error("merge: {0}")]
    Merge(String),
    /// A bad shard argument.
    #[error("--shard {0}: expected i/n with 0 <= i < n")]
    Shard(String),
}

/// Parses `"i/n"`.
pub fn parse_shard(s: &str) -> Result<(usize, usize), TuneError> {
    let bad = || TuneError::Shard(s.to_string());
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let (i, n) = (i.trim().parse::<usize>().map_err(|_| bad())?, n.trim().parse::<usize>().map_err(|_| bad())?);
    if n == 0 || i >= n {
        return Err(bad());
    }
    Ok((i, n))
}

impl TuneSpec {
    /// Number of jobs (pairs x seeds).
    pub fn n_jobs(&self) -> usize {
        self.pairs.len() * self.seeds.len()
    }

    /// The run configuration of a pair.
    pub fn config_for(&self, pair: &GainPair) -> RunConfig {
        let mut c = self.base.clone();
        match pair.loop_kind {
            Loop::Heading => {
                c.autonomy.autopilot.heading_kp = pair.kp;
                c.autonomy.autopilot.heading_kd = pair.kd;
            }
            Loop::Depth => {
                c.autonomy.autopilot.depth_kp = pair.kp;
                c.autonomy.autopilot.depth_kd = pair.kd;
            }
        }
        c
    }
}

fn metric_of(s: &Summary, path: &str) -> f64 {
    let v = serde_json::to_value(s).unwrap_or_default();
    let mut node = &v;
    for p in path.split('.') {
        match node.get(p) {
            Some(n) => node = n,
            None => return f64::NAN,
        }
    }
    node.as_f64().unwrap_or(f64::NAN)
}

/// Runs the sweep's jobs (all, or one shard's), in parallel on rayon's pool; `done` is
/// called after each mission.
pub fn run_sweep(
    spec: &TuneSpec,
    shard: Option<(usize, usize)>,
    done: &(dyn Fn() + Sync),
) -> Result<TuneReport, TuneError> {
    use rayon::prelude::*;
    let world = World::load(&spec.world)?;
    spec.base.validate()?;
    let jobs: Vec<usize> = (0..spec.n_jobs()).filter(|j| shard.is_none_or(|(i, n)| j % n == i)).collect();
    let results: Result<Vec<JobResult>, ConfigError> = jobs
        .par_iter()
        .map(|&job| {
            let (pair, seed_i) = (job / spec.seeds.len(), job % spec.seeds.len());
            let cfg = spec.config_for(&spec.pairs[pair]);
            let seed = spec.seeds[seed_i];
            let s = run(&world, &cfg, seed, &mut |_| {})?.summary;
            done();
            Ok(JobResult {
                job,
                pair,
                seed,
                tracking_cm: [s.tracking_error_cm.mean, s.tracking_error_cm.std],
                depth_cm: [s.depth_error_cm.mean, s.depth_error_cm.std],
                laps: s.laps,
                lost_events: s.line_lost_events,
                metric: metric_of(&s, &spec.metric),
            })
        })
        .collect();
    Ok(TuneReport { spec: spec.clone(), shard, jobs: results? })
}

/// Merges shards of one sweep into the report one run would have given.
pub fn merge(parts: &[TuneReport]) -> Result<TuneReport, TuneError> {
    let first = parts.first().ok_or_else(|| TuneError::Merge("nothing to merge".into()))?;
    let mut jobs: Vec<Option<JobResult>> = vec![None; first.spec.n_jobs()];
    for p in parts {
        if p.spec != first.spec {
            return Err(TuneError::Merge("the shards come from different sweeps (spec differs)".into()));
        }
        for j in &p.jobs {
            match jobs.get_mut(j.job) {
                Some(slot @ None) => *slot = Some(j.clone()),
                Some(Some(prev)) if prev == j => {}
                Some(Some(_)) => {
                    return Err(TuneError::Merge(format!("job {} appears twice with different results", j.job)))
                }
                None => return Err(TuneError::Merge(format!("job {} is outside the sweep", j.job))),
            }
        }
    }
    let missing: Vec<usize> = jobs.iter().enumerate().filter(|(_, j)| j.is_none()).map(|(i, _)| i).collect();
    if !missing.is_empty() {
        return Err(TuneError::Merge(format!(
            "{} of {} jobs missing (first: {:?})",
            missing.len(),
            jobs.len(),
            &missing[..missing.len().min(5)]
        )));
    }
    Ok(TuneReport { spec: first.spec.clone(), shard: None, jobs: jobs.into_iter().map(Option::unwrap).collect() })
}

/// One table row: a pair's statistics over its seeds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// The pair.
    pub pair: GainPair,
    /// Mean over seeds of the missions' mean error, cm (tracking for heading pairs, depth for depth pairs).
    pub mean_cm: f64,
    /// Mean over seeds of the missions' standard deviation, cm.
    pub sd_cm: f64,
    /// Standard deviation of the per-seed means, cm.
    pub seed_sd_cm: f64,
    /// Mean over seeds of the chosen metric.
    pub metric: f64,
    /// Seeds that ran.
    pub n: usize,
}

/// The table rows of a (complete or partial) report, in pair order.
pub fn rows(report: &TuneReport) -> Vec<Row> {
    report
        .spec
        .pairs
        .iter()
        .enumerate()
        .filter_map(|(i, pair)| {
            let js: Vec<&JobResult> = report.jobs.iter().filter(|j| j.pair == i).collect();
            if js.is_empty() {
                return None;
            }
            let pick = |j: &JobResult| match pair.loop_kind {
                Loop::Heading => j.tracking_cm,
                Loop::Depth => j.depth_cm,
            };
            let n = js.len() as f64;
            let means: Vec<f64> = js.iter().map(|j| pick(j)[0]).collect();
            let mean = means.iter().sum::<f64>() / n;
            let sd = js.iter().map(|j| pick(j)[1]).sum::<f64>() / n;
            let seed_sd = (means.iter().map(|m| (m - mean).powi(2)).sum::<f64>() / n).sqrt();
            let metric = js.iter().map(|j| j.metric).sum::<f64>() / n;
            Some(Row { pair: *pair, mean_cm: mean, sd_cm: sd, seed_sd_cm: seed_sd, metric, n: js.len() })
        })
        .collect()
}

/// Spearman's rank correlation of two equally long samples (average ranks for ties);
/// None when fewer than 3 or either has no spread.
pub fn spearman(a: &[f64], b: &[f64]) -> Option<f64> {
    if a.len() != b.len() || a.len() < 3 {
        return None;
    }
    let rank = |x: &[f64]| -> Vec<f64> {
        let mut idx: Vec<usize> = (0..x.len()).collect();
        idx.sort_by(|&i, &j| x[i].total_cmp(&x[j]));
        let mut r = vec![0.0; x.len()];
        let mut k = 0;
        while k < idx.len() {
            let mut e = k;
            while e + 1 < idx.len() && x[idx[e + 1]] == x[idx[k]] {
                e += 1;
            }
            let avg = (k + e) as f64 / 2.0 + 1.0;
            for &i in &idx[k..=e] {
                r[i] = avg;
            }
            k = e + 1;
        }
        r
    };
    let (ra, rb) = (rank(a), rank(b));
    let n = a.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = ra.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = rb.iter().map(|y| (y - mb).powi(2)).sum();
    if va == 0.0 || vb == 0.0 {
        return None;
    }
    Some(cov / (va * vb).sqrt())
}

/// The report as markdown tables laid out like the paper's, one per loop.
pub fn markdown(report: &TuneReport) -> String {
    let rows = rows(report);
    let mut out = format!(
        "# Gain sweep: world `{}`, seeds {:?}, {} s missions\n\nColumns: the twin's mean error and sd (cm, averaged over seeds), the spread of the per-seed means, the metric `{}`, and the paper's mean and sd for the same pair.\n",
        report.spec.world,
        report.spec.seeds,
        report.spec.base.duration_s.map_or("world's".to_string(), |d| format!("{d}")),
        report.spec.metric
    );
    for (kind, title, err) in
        [(Loop::Heading, "Heading gains", "tracking error"), (Loop::Depth, "Depth gains", "depth error")]
    {
        let rs: Vec<&Row> = rows.iter().filter(|r| r.pair.loop_kind == kind).collect();
        if rs.is_empty() {
            continue;
        }
        out += &format!("\n## {title} ({err})\n\n| Kp | Kd | twin mean | twin sd | seed spread | {} | paper mean | paper sd |\n|---|---|---|---|---|---|---|---|\n", report.spec.metric);
        for r in &rs {
            let (pm, ps) =
                r.pair.paper_cm.map_or(("-".into(), "-".into()), |p| (format!("{:.2}", p[0]), format!("{:.2}", p[1])));
            out += &format!(
                "| {} | {} | {:.2} | {:.2} | {:.2} | {:.3} | {pm} | {ps} |\n",
                r.pair.kp, r.pair.kd, r.mean_cm, r.sd_cm, r.seed_sd_cm, r.metric
            );
        }
        let with_paper: Vec<&&Row> = rs.iter().filter(|r| r.pair.paper_cm.is_some()).collect();
        let twin: Vec<f64> = with_paper.iter().map(|r| r.mean_cm).collect();
        let paper: Vec<f64> = with_paper.iter().map(|r| r.pair.paper_cm.unwrap()[0]).collect();
        match spearman(&twin, &paper) {
            Some(rho) => {
                out += &format!(
                    "\nSpearman rank correlation of the twin's mean with the paper's, over {} pairs: **{rho:.2}**\n",
                    twin.len()
                )
            }
            None => out +=
                "\nRank correlation with the paper: not defined (fewer than 3 of the paper's pairs, or no spread).\n",
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grids() {
        let g = parse_grid(Loop::Heading, "kp=1,2;kd=0,0.5,0.9").unwrap();
        assert_eq!(g.len(), 6);
        assert_eq!((g[1].kp, g[1].kd), (1.0, 0.5));
        assert_eq!(g[0].paper_cm, Some([19.8, 26.5]));
        assert_eq!(g[1].paper_cm, None);
        assert_eq!(parse_grid(Loop::Depth, "paper").unwrap().len(), 10);
        assert!(parse_grid(Loop::Heading, "kp=1").unwrap_err().to_string().contains("kd"));
        assert!(parse_grid(Loop::Heading, "kp=a;kd=0").is_err());
        assert!(parse_grid(Loop::Heading, "ki=1;kd=0").unwrap_err().to_string().contains("ki"));
        assert_eq!(parse_shard("1/3").unwrap(), (1, 3));
        assert!(parse_shard("3/3").is_err() && parse_shard("x").is_err());
    }

    #[test]
    fn spearman_known() {
        assert!((spearman(&[1.0, 2.0, 3.0, 4.0], &[10.0, 20.0, 30.0, 40.0]).unwrap() - 1.0).abs() < 1e-12);
        assert!((spearman(&[1.0, 2.0, 3.0, 4.0], &[4.0, 3.0, 2.0, 1.0]).unwrap() + 1.0).abs() < 1e-12);
        // ties get average ranks: x = (1, 2, 2, 3) -> ranks (1, 2.5, 2.5, 4)
        let r = spearman(&[1.0, 2.0, 2.0, 3.0], &[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert!((r - 0.9486832980505138).abs() < 1e-9, "{r}");
        assert!(spearman(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]).is_none());
    }
}
