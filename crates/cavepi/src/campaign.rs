//! `cavepi campaign`: fault campaigns with a progress bar, sharding and merging.

use anyhow::{bail, Context, Result};
use cavepi_sim::campaign::{merge as merge_reports, run_campaign, CampaignReport, CampaignSpec, Verdict};
use cavepi_sim::faults::FaultKind;
use cavepi_sim::tune::parse_shard;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

/// The worlds a campaign flies by default.
pub const DEFAULT_WORLDS: &str = "tank-rectangle,hexagon,cave-grotto";

/// Arguments of `cavepi campaign`.
#[derive(clap::Args)]
pub struct CampaignArgs {
    /// Worlds, comma-separated (built-in names or paths).
    #[arg(long, default_value = DEFAULT_WORLDS, value_delimiter = ',')]
    worlds: Vec<String>,
    /// Fault kinds, comma-separated, or `all` (docs/faults.md).
    #[arg(long, default_value = "all")]
    faults: String,
    /// Fault start times, s, comma-separated (after the follow phase has started).
    #[arg(long, default_value = "35,50", value_delimiter = ',')]
    times: Vec<f64>,
    /// Seeds per case: runs seeds 1..=N.
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    /// How long each fault lasts, s.
    #[arg(long, default_value_t = 10.0)]
    fault_duration: f64,
    /// The mission runs on this long after the fault ends, s.
    #[arg(long, default_value_t = 25.0)]
    recover: f64,
    /// Run only shard i of n (jobs whose number is i modulo n); merge with `cavepi campaign merge`.
    #[arg(long)]
    shard: Option<String>,
    /// Parallel missions (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Output folder for campaign.json and campaign.md (default: runs/campaign/, or
    /// runs/campaign-shard-i-of-n/).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The configuration every mission starts from.
    #[command(flatten)]
    config: crate::ConfigArgs,
}

fn write(report: &CampaignReport, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(out.join("campaign.json"), serde_json::to_string_pretty(report)? + "\n")
        .context("writing campaign.json")?;
    let md = report.markdown();
    std::fs::write(out.join("campaign.md"), &md).context("writing campaign.md")?;
    println!("{md}");
    println!("wrote {}", out.display());
    Ok(())
}

fn verdict(report: &CampaignReport) -> Result<()> {
    let n = report.breaches();
    if n > 0 {
        bail!("{n} of {} missions broke a safety invariant (campaign.md lists them)", report.jobs.len());
    }
    Ok(())
}

/// Runs a campaign; fails when any mission breaks an invariant.
pub fn campaign(a: CampaignArgs) -> Result<()> {
    let faults: Vec<FaultKind> = if a.faults == "all" {
        FaultKind::ALL.to_vec()
    } else {
        a.faults
            .split(',')
            .map(|f| f.trim().parse::<FaultKind>())
            .collect::<Result<_, _>>()
            .map_err(|e| anyhow::anyhow!("--faults: {e}"))?
    };
    if a.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let base = a.config.load(&[])?;
    let spec = CampaignSpec {
        worlds: a.worlds.clone(),
        faults,
        times_s: a.times.clone(),
        seeds: (1..=a.seeds).collect(),
        fault_duration_s: a.fault_duration,
        recover_s: a.recover,
        base,
    };
    let shard = a.shard.as_deref().map(parse_shard).transpose()?;
    let n_jobs = match shard {
        Some((i, n)) => (0..spec.n_jobs()).filter(|j| j % n == i).count(),
        None => spec.n_jobs(),
    };
    eprintln!(
        "cavepi campaign: {} worlds x {} faults x {} times x {} seeds = {} missions{} (preset {})",
        spec.worlds.len(),
        spec.faults.len(),
        spec.times_s.len(),
        spec.seeds.len(),
        n_jobs,
        shard.map_or(String::new(), |(i, n)| format!(" (shard {i}/{n})")),
        a.config.preset
    );
    let pb = ProgressBar::new(n_jobs as u64);
    pb.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} missions, {msg} (eta {eta})")
            .expect("template"),
    );
    let breaches = std::sync::atomic::AtomicUsize::new(0);
    pb.set_message("0 breaches");
    let pool = rayon::ThreadPoolBuilder::new().num_threads(a.jobs.unwrap_or(0)).build()?;
    let report = pool.install(|| {
        run_campaign(&spec, shard, &|j| {
            if j.verdict == Verdict::Breach {
                let n = breaches.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                pb.set_message(format!("{n} breaches"));
            }
            pb.inc(1);
        })
    })?;
    pb.finish_and_clear();
    let out = a.out.clone().unwrap_or_else(|| match shard {
        Some((i, n)) => PathBuf::from(format!("runs/campaign-shard-{i}-of-{n}")),
        None => PathBuf::from("runs/campaign"),
    });
    write(&report, &out)?;
    verdict(&report)
}

/// Merges shards; fails when any mission broke an invariant.
pub fn merge(files: &[PathBuf], out: &Path) -> Result<()> {
    let mut parts = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(f).with_context(|| format!("cannot read {}", f.display()))?;
        let r: CampaignReport =
            serde_json::from_str(&text).with_context(|| format!("{}: not a campaign.json", f.display()))?;
        parts.push(r);
    }
    let merged = merge_reports(&parts)?;
    write(&merged, out)?;
    verdict(&merged)
}
