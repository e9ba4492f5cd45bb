//! Fault campaigns: every fault kind x world x start time x seed, one closed-loop mission
//! each, with the safety invariants checked ([`crate::runner::SafetyReport`]).
//!
//! Jobs are numbered in a fixed order (world, fault, time, seed, the last fastest), so a
//! campaign can be split into shards (`i/n` takes the jobs whose number is `i` modulo `n`)
//! and merged into the report one run would have given. A thruster fault takes thruster
//! `seed % 4`.
//!
//! Each mission lasts until `recover_s` after the fault ends. Its outcome:
//!
//! | outcome | meaning |
//! |---|---|
//! | `breach` | an invariant broke, the mission panicked or failed |
//! | `safe_stop` | the safety layer stopped the vehicle (disarmed, lights off); no breach |
//! | `recovered` | no stop, and the vehicle was following again at the end, with progress along the line after the fault |
//! | `lost` | no stop and no breach, but not following the line at the end (searching) |

use crate::faults::{FaultKind, FaultSpec};
use crate::runner::{run, ConfigError, RunConfig};
use crate::world::{World, WorldError};
use cavepi_control::autopilot::Phase;
use cavepi_core::messages::TrackingSignal;
use serde::{Deserialize, Serialize};

/// What a campaign runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CampaignSpec {
    /// Worlds (built-in names or paths).
    pub worlds: Vec<String>,
    /// Fault kinds.
    pub faults: Vec<FaultKind>,
    /// Fault start times, s.
    pub times_s: Vec<f64>,
    /// Seeds.
    pub seeds: Vec<u64>,
    /// How long each fault lasts, s.
    pub fault_duration_s: f64,
    /// The mission runs on this long after the fault ends, s.
    pub recover_s: f64,
    /// The configuration every mission starts from.
    pub base: RunConfig,
}

/// One mission's outcome.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// An invariant broke or the mission failed.
    Breach,
    /// The safety layer stopped the vehicle.
    SafeStop,
    /// Following again after the fault.
    Recovered,
    /// Safe, but not following at the end.
    Lost,
}

impl Verdict {
    /// Every verdict, in the report's column order.
    pub const ALL: [Verdict; 4] = [Verdict::Recovered, Verdict::SafeStop, Verdict::Lost, Verdict::Breach];

    /// The name in reports.
    pub fn name(self) -> &'static str {
        match self {
            Verdict::Breach => "breach",
            Verdict::SafeStop => "safe_stop",
            Verdict::Recovered => "recovered",
            Verdict::Lost => "lost",
        }
    }
}

/// One mission of a campaign.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CampaignJob {
    /// Job number.
    pub job: usize,
    /// World.
    pub world: String,
    /// The injected fault.
    pub fault: FaultSpec,
    /// Seed.
    pub seed: u64,
    /// Outcome.
    pub verdict: Verdict,
    /// Broken invariants (`invariant: detail`), or the panic or error.
    pub breaches: Vec<String>,
    /// When the safety layer stopped the vehicle, s.
    pub safe_stop_s: Option<f64>,
    /// Progress along the line after the fault ended, m.
    pub progress_after_m: f64,
    /// Contacts.
    pub collisions: u32,
}

/// A campaign's (or a shard's) result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CampaignReport {
    /// What ran.
    pub spec: CampaignSpec,
    /// The shard, if one.
    pub shard: Option<(usize, usize)>,
    /// The missions, by job number.
    pub jobs: Vec<CampaignJob>,
}

/// A campaign that cannot run.
#[derive(Debug, thiserror::Error)]
pub enum CampaignError {
    /// A world failed to load.
    #[error(transparent)]
    World(#[from] WorldError),
    /// The base configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The spec is empty or out of range.
    #[error("{0}")]
    Spec(String),
    /// Shards that do not fit together.
    #[error("cannot merge: {0}")]
    Merge(String),
}

impl CampaignSpec {
    /// Number of jobs.
    pub fn n_jobs(&self) -> usize {
        self.worlds.len() * self.faults.len() * self.times_s.len() * self.seeds.len()
    }

    /// Job `j`'s (world index, fault, seed).
    pub fn job(&self, j: usize) -> (usize, FaultSpec, u64) {
        let ns = self.seeds.len();
        let nt = self.times_s.len();
        let nf = self.faults.len();
        let seed = self.seeds[j % ns];
        let t = self.times_s[(j / ns) % nt];
        let kind = self.faults[(j / ns / nt) % nf];
        let w = j / ns / nt / nf;
        let index = matches!(kind, FaultKind::ThrusterDead | FaultKind::ThrusterWeak).then_some((seed % 4) as usize);
        let f =
            FaultSpec { kind, at_s: t, duration_s: Some(self.fault_duration_s), value: None, index, heading_deg: None };
        (w, f, seed)
    }

    fn check(&self) -> Result<(), CampaignError> {
        if self.n_jobs() == 0 {
            return Err(CampaignError::Spec("nothing to run: no worlds, faults, times or seeds".into()));
        }
        if !(self.fault_duration_s > 0.0 && self.recover_s > 0.0) {
            return Err(CampaignError::Spec("the fault duration and the recovery time must be > 0 s".into()));
        }
        if self.times_s.iter().any(|t| !(t.is_finite() && *t >= 0.0)) {
            return Err(CampaignError::Spec("fault times must be >= 0 s".into()));
        }
        self.base.validate()?;
        Ok(())
    }
}

/// Runs one job.
fn run_job(spec: &CampaignSpec, worlds: &[World], j: usize) -> CampaignJob {
    let (w, fault, seed) = spec.job(j);
    let world = &worlds[w];
    let mut cfg = spec.base.clone();
    let end_fault = fault.at_s + fault.duration_s.unwrap_or(0.0);
    cfg.duration_s = Some(end_fault + spec.recover_s);
    // every mission runs its full length: a lap or the line's end does not end it early
    cfg.stop_after_laps = Some(0);
    cfg.faults.push(fault);
    let name = world.spec.name.clone();
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run(world, &cfg, seed, &mut |_| {})));
    let mut job = CampaignJob {
        job: j,
        world: name,
        fault,
        seed,
        verdict: Verdict::Breach,
        breaches: Vec::new(),
        safe_stop_s: None,
        progress_after_m: 0.0,
        collisions: 0,
    };
    let out = match result {
        Err(p) => {
            let why = p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()));
            job.breaches.push(format!("panic: {}", why.unwrap_or_default()));
            return job;
        }
        Ok(Err(e)) => {
            job.breaches.push(format!("error: {e}"));
            return job;
        }
        Ok(Ok(o)) => o,
    };
    let s = &out.summary;
    job.breaches = s.safety.breaches.iter().map(|b| format!("{}: {}", b.invariant, b.detail)).collect();
    job.safe_stop_s = s.safety.safe_stop_s;
    job.collisions = s.collisions;
    let at_end = out.samples.iter().rev().find(|x| x.t_s <= end_fault).map_or(0.0, |x| x.progress_m);
    let last = out.samples.last();
    job.progress_after_m = last.map_or(0.0, |x| x.progress_m) - at_end;
    let following = last.is_some_and(|x| x.phase == Phase::Follow && x.tracking != TrackingSignal::Lost);
    job.verdict = if !job.breaches.is_empty() {
        Verdict::Breach
    } else if job.safe_stop_s.is_some() {
        Verdict::SafeStop
    } else if following && job.progress_after_m >= 0.25 {
        Verdict::Recovered
    } else {
        Verdict::Lost
    };
    job
}

/// Runs the campaign's jobs (all, or one shard's) in parallel on rayon's pool; `done` is
/// called after each mission.
pub fn run_campaign(
    spec: &CampaignSpec,
    shard: Option<(usize, usize)>,
    done: &(dyn Fn(&CampaignJob) + Sync),
) -> Result<CampaignReport, CampaignError> {
    use rayon::prelude::*;
    spec.check()?;
    let worlds: Vec<World> = spec.worlds.iter().map(|w| World::load(w)).collect::<Result<_, _>>()?;
    let jobs: Vec<usize> = (0..spec.n_jobs()).filter(|j| shard.is_none_or(|(i, n)| j % n == i)).collect();
    let mut out: Vec<CampaignJob> = jobs
        .par_iter()
        .map(|&j| {
            let r = run_job(spec, &worlds, j);
            done(&r);
            r
        })
        .collect();
    out.sort_by_key(|j| j.job);
    Ok(CampaignReport { spec: spec.clone(), shard, jobs: out })
}

/// Merges shards of one campaign into the report one run would have given.
pub fn merge(parts: &[CampaignReport]) -> Result<CampaignReport, CampaignError> {
    let first = parts.first().ok_or_else(|| CampaignError::Merge("nothing to merge".into()))?;
    let mut jobs: Vec<Option<CampaignJob>> = vec![None; first.spec.n_jobs()];
    for p in parts {
        if p.spec != first.spec {
            return Err(CampaignError::Merge("the shards ran different campaigns".into()));
        }
        for j in &p.jobs {
            let slot =
                jobs.get_mut(j.job).ok_or_else(|| CampaignError::Merge(format!("job {} out of range", j.job)))?;
            if slot.is_some() {
                return Err(CampaignError::Merge(format!("job {} is in two shards", j.job)));
            }
            *slot = Some(j.clone());
        }
    }
    let missing: Vec<usize> = jobs.iter().enumerate().filter(|(_, j)| j.is_none()).map(|(i, _)| i).collect();
    if !missing.is_empty() {
        return Err(CampaignError::Merge(format!("{} jobs missing (first: {})", missing.len(), missing[0])));
    }
    Ok(CampaignReport { spec: first.spec.clone(), shard: None, jobs: jobs.into_iter().flatten().collect() })
}

impl CampaignReport {
    /// Missions that broke an invariant.
    pub fn breaches(&self) -> usize {
        self.jobs.iter().filter(|j| j.verdict == Verdict::Breach).count()
    }

    /// The report as a Markdown table: per fault kind, the missions and their outcomes.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        let sp = &self.spec;
        s.push_str(&format!(
            "# Fault campaign\n\n{} missions: {} worlds ({}) x {} faults x {} start times ({} s) x {} seeds; each fault lasts {} s, the mission {} s more.\n\n",
            self.jobs.len(),
            sp.worlds.len(),
            sp.worlds.join(", "),
            sp.faults.len(),
            sp.times_s.len(),
            sp.times_s.iter().map(|t| format!("{t}")).collect::<Vec<_>>().join(", "),
            sp.seeds.len(),
            sp.fault_duration_s,
            sp.recover_s
        ));
        s.push_str("| fault | runs | recovered | safe stop | lost | breach | safe stop after (median s) |\n");
        s.push_str("|---|---|---|---|---|---|---|\n");
        for k in &sp.faults {
            let js: Vec<&CampaignJob> = self.jobs.iter().filter(|j| j.fault.kind == *k).collect();
            if js.is_empty() {
                continue;
            }
            let n = |v: Verdict| js.iter().filter(|j| j.verdict == v).count();
            let mut stops: Vec<f64> = js.iter().filter_map(|j| j.safe_stop_s.map(|t| t - j.fault.at_s)).collect();
            stops.sort_by(f64::total_cmp);
            let med = if stops.is_empty() { "-".to_string() } else { format!("{:.1}", stops[stops.len() / 2]) };
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                k.name(),
                js.len(),
                n(Verdict::Recovered),
                n(Verdict::SafeStop),
                n(Verdict::Lost),
                n(Verdict::Breach),
                med
            ));
        }
        let total = |v: Verdict| self.jobs.iter().filter(|j| j.verdict == v).count();
        s.push_str(&format!(
            "| **all** | {} | {} | {} | {} | {} | |\n",
            self.jobs.len(),
            total(Verdict::Recovered),
            total(Verdict::SafeStop),
            total(Verdict::Lost),
            total(Verdict::Breach)
        ));
        let broken: Vec<&CampaignJob> = self.jobs.iter().filter(|j| j.verdict == Verdict::Breach).collect();
        if !broken.is_empty() {
            s.push_str("\n## Breaches\n\n");
            for j in broken.iter().take(50) {
                s.push_str(&format!(
                    "- job {}: {} seed {}, {}@{}: {}\n",
                    j.job,
                    j.world,
                    j.seed,
                    j.fault.kind.name(),
                    j.fault.at_s,
                    j.breaches.join("; ")
                ));
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> CampaignSpec {
        CampaignSpec {
            worlds: vec!["tank-rectangle".into(), "hexagon".into()],
            faults: vec![FaultKind::CameraDropout, FaultKind::ThrusterDead],
            times_s: vec![20.0, 30.0],
            seeds: vec![1, 2, 3],
            fault_duration_s: 5.0,
            recover_s: 10.0,
            base: RunConfig::default(),
        }
    }

    #[test]
    fn jobs_cover_the_matrix_once_in_a_fixed_order() {
        let s = spec();
        assert_eq!(s.n_jobs(), 24);
        let all: Vec<(usize, FaultKind, u64, u64)> =
            (0..24).map(|j| s.job(j)).map(|(w, f, seed)| (w, f.kind, f.at_s as u64, seed)).collect();
        let mut uniq = all.clone();
        uniq.sort_by_key(|(w, k, t, s)| (*w, *k as u8, *t, *s));
        uniq.dedup();
        assert_eq!(uniq.len(), 24);
        assert_eq!(all[0], (0, FaultKind::CameraDropout, 20, 1));
        assert_eq!(all[1], (0, FaultKind::CameraDropout, 20, 2));
        assert_eq!(all[3], (0, FaultKind::CameraDropout, 30, 1));
        assert_eq!(all[23], (1, FaultKind::ThrusterDead, 30, 3));
        // thruster faults take thruster seed % 4
        assert_eq!(s.job(8).1.index, Some(3));
        assert!(s.job(8).1.check().is_ok());
        assert_eq!(s.job(0).1.index, None);
    }

    #[test]
    fn shards_merge_into_the_whole_and_bad_merges_are_refused() {
        let s = spec();
        let job = |j: usize| CampaignJob {
            job: j,
            world: "w".into(),
            fault: s.job(j).1,
            seed: s.job(j).2,
            verdict: Verdict::Recovered,
            breaches: vec![],
            safe_stop_s: None,
            progress_after_m: 1.0,
            collisions: 0,
        };
        let part = |i: usize| CampaignReport {
            spec: s.clone(),
            shard: Some((i, 3)),
            jobs: (0..24).filter(|j| j % 3 == i).map(job).collect(),
        };
        let m = merge(&[part(2), part(0), part(1)]).unwrap();
        assert_eq!(m.jobs.iter().map(|j| j.job).collect::<Vec<_>>(), (0..24).collect::<Vec<_>>());
        assert!(merge(&[part(0), part(1)]).unwrap_err().to_string().contains("8 jobs missing"));
        assert!(merge(&[part(0), part(0), part(1), part(2)]).unwrap_err().to_string().contains("in two shards"));
        let mut other = part(1);
        other.spec.seeds = vec![9];
        assert!(merge(&[part(0), other]).unwrap_err().to_string().contains("different campaigns"));
        let md = m.markdown();
        assert!(md.contains("| camera-dropout | 12 | 12 | 0 | 0 | 0 | - |"), "{md}");
        assert_eq!(m.breaches(), 0);
    }
}
