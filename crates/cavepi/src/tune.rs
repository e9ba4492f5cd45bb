//! `cavepi tune`: gain sweeps with a progress bar, and merging sharded sweeps.

use anyhow::{bail, Context, Result};
use cavepi_sim::tune::{
    markdown, merge as merge_reports, parse_grid, parse_shard, run_sweep, Loop, TuneReport, TuneSpec,
};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

/// Arguments of `cavepi tune`.
#[derive(clap::Args)]
pub struct TuneArgs {
    /// Built-in world name or path to a world TOML file.
    #[arg(long, default_value = cavepi_sim::world::DEFAULT_WORLD)]
    world: String,
    /// Seeds per pair: runs seeds 1..=N.
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Explicit seeds instead, e.g. `--seed-list 4,9,17`.
    #[arg(long, value_delimiter = ',')]
    seed_list: Option<Vec<u64>>,
    /// Mission length per job, simulated seconds (150 s: start-up plus one lap of the tank).
    #[arg(long, default_value_t = 150.0)]
    duration: f64,
    /// Heading-loop grid: `paper` (the paper's ten pairs), `none`, or `kp=1,2,3;kd=0,0.5`.
    /// Default: `paper` unless only --depth-grid is given.
    #[arg(long)]
    heading_grid: Option<String>,
    /// Depth-loop grid: `paper`, `none`, or `kp=500,600;kd=10,50`. Default: `paper` unless
    /// only --heading-grid is given.
    #[arg(long)]
    depth_grid: Option<String>,
    /// A summary.json field (dotted) reported beside the errors, e.g. `laps` or
    /// `tracking_error_cm.p95`.
    #[arg(long, default_value = "progress_m")]
    metric: String,
    /// Run only shard i of n (jobs whose number is i modulo n); merge with `cavepi tune merge`.
    #[arg(long)]
    shard: Option<String>,
    /// Parallel missions (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Output folder (default: runs/tune-<world>/, or runs/tune-<world>-shard-i-of-n/).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The configuration every job starts from.
    #[command(flatten)]
    config: crate::ConfigArgs,
}

fn grid(kind: Loop, g: Option<&str>, default_paper: bool) -> Result<Vec<cavepi_sim::tune::GainPair>> {
    match g {
        Some("none") => Ok(Vec::new()),
        Some(text) => Ok(parse_grid(kind, text)?),
        None if default_paper => Ok(parse_grid(kind, "paper")?),
        None => Ok(Vec::new()),
    }
}

fn write(report: &TuneReport, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(out.join("tune.json"), serde_json::to_string_pretty(report)? + "\n").context("writing tune.json")?;
    let md = markdown(report);
    std::fs::write(out.join("tune.md"), &md).context("writing tune.md")?;
    println!("{md}");
    println!("wrote {}", out.display());
    Ok(())
}

/// Runs a sweep.
pub fn tune(a: TuneArgs) -> Result<()> {
    let world = cavepi_sim::world::WorldSpec::load(&a.world)?;
    let neither = a.heading_grid.is_none() && a.depth_grid.is_none();
    let mut pairs = grid(Loop::Heading, a.heading_grid.as_deref(), neither)?;
    pairs.extend(grid(Loop::Depth, a.depth_grid.as_deref(), neither)?);
    if pairs.is_empty() {
        bail!("nothing to sweep: both grids are `none`");
    }
    let seeds = a.seed_list.clone().unwrap_or_else(|| (1..=a.seeds).collect());
    if seeds.is_empty() {
        bail!("--seeds must be at least 1");
    }
    if a.duration.is_nan() || a.duration <= 0.0 {
        bail!("--duration must be > 0 s");
    }
    let base = a.config.load(&[format!("duration_s={}", a.duration)])?;
    let shard = a.shard.as_deref().map(parse_shard).transpose()?;
    let spec = TuneSpec { world: a.world.clone(), seeds, pairs, base, metric: a.metric.clone() };
    let n_jobs = match shard {
        Some((i, n)) => (0..spec.n_jobs()).filter(|j| j % n == i).count(),
        None => spec.n_jobs(),
    };
    eprintln!(
        "cavepi tune: world {} | {} pairs x {} seeds = {} missions of {} s{}",
        world.name,
        spec.pairs.len(),
        spec.seeds.len(),
        n_jobs,
        a.duration,
        shard.map_or(String::new(), |(i, n)| format!(" (shard {i}/{n})"))
    );
    let pb = ProgressBar::new(n_jobs as u64);
    pb.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} missions (eta {eta})")
            .expect("template"),
    );
    let pool = rayon::ThreadPoolBuilder::new().num_threads(a.jobs.unwrap_or(0)).build()?;
    let report = pool.install(|| run_sweep(&spec, shard, &|| pb.inc(1)))?;
    pb.finish_and_clear();
    let out = a.out.clone().unwrap_or_else(|| match shard {
        Some((i, n)) => PathBuf::from(format!("runs/tune-{}-shard-{i}-of-{n}", world.name)),
        None => PathBuf::from(format!("runs/tune-{}", world.name)),
    });
    write(&report, &out)
}

/// Merges shards.
pub fn merge(files: &[PathBuf], out: &Path) -> Result<()> {
    let mut parts = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(f).with_context(|| format!("cannot read {}", f.display()))?;
        let r: TuneReport = serde_json::from_str(&text).with_context(|| format!("{}: not a tune.json", f.display()))?;
        parts.push(r);
    }
    let merged = merge_reports(&parts)?;
    write(&merged, out)
}
