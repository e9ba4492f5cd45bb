//! `cavepi`: the command-line program. Thin glue over the library crates.

mod bench;
mod campaign;
mod compare;
mod dataset;
mod detect;
mod eval_seg;
mod gamepad;
mod html_report;
mod node;
mod perception;
mod replay;
mod report;
mod run;
mod sitl;
mod survey;
mod teleop;
mod train;
mod tune;

use anyhow::{bail, Context, Result};
use cavepi_sim::runner::{Preset, RunConfig};
use cavepi_sim::world::{World, WorldSpec, BUILTIN_WORLDS, DEFAULT_WORLD};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

/// cavepi: autonomy and digital twin for AUVs that follow cave guide lines (CavePI, RSS 2025).
#[derive(Parser)]
#[command(version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run a closed-loop mission in the digital twin and report how well the line was followed.
    ///
    /// Writes summary.json, config.toml, samples.csv, tracking.png, depth.png, trajectory.png
    /// and the dive's cave survey (survey.svx for Survex, survey.csv; docs/survey.md) into
    /// --out and prints a summary table.
    Sim(SimArgs),
    /// List the built-in worlds.
    Worlds,
    /// Inspect a world.
    World {
        #[command(subcommand)]
        cmd: WorldCmd,
    },
    /// Print a preset's run configuration (every key `--set` accepts) as TOML.
    Config {
        /// `paper` (the paper's algorithm and gains) or `cavepi` (our best measured combination).
        #[arg(long, default_value = DEFAULT_PRESET)]
        preset: Preset,
    },
    /// Grid-search controller gains in the twin (default: the paper's ten heading and ten
    /// depth pairs on tank-rectangle, 3 seeds each) and print tables like the paper's.
    ///
    /// Writes tune.json (every mission's result, mergeable) and tune.md into --out.
    #[command(args_conflicts_with_subcommands = true)]
    Tune {
        #[command(subcommand)]
        cmd: Option<TuneCmd>,
        #[command(flatten)]
        args: tune::TuneArgs,
    },
    /// Fly every fault kind x world x start time x seed (default: 17 kinds, 3 worlds, 2 times,
    /// 5 seeds = 510 missions) and check the safety invariants of each; writes campaign.json
    /// and campaign.md into --out and exits non-zero on any breach (docs/faults.md).
    #[command(args_conflicts_with_subcommands = true)]
    Campaign {
        #[command(subcommand)]
        cmd: Option<CampaignCmd>,
        #[command(flatten)]
        args: campaign::CampaignArgs,
    },
    /// Render one down- or front-camera frame of a world, its true rope mask and its class-id
    /// mask as PNG.
    Snapshot(SnapshotArgs),
    /// Fly line followers side by side (default: the paper's and ours) over worlds,
    /// cross-currents, perception latencies and seeds; a table of tracking error, line
    /// losses, lap time and depth error. Writes compare.json and compare.md into --out.
    Compare(compare::CompareArgs),
    /// Detect the line in images, folders of images or videos with a network or the
    /// classical detector; writes masks/, overlays/ and detections.jsonl (one line per frame).
    Detect(detect::DetectArgs),
    /// Score a segmenter on image/mask pairs: per-class IoU, mIoU, precision and recall of
    /// the caveline class (summed over the set), and a per-image CSV.
    EvalSeg(eval_seg::EvalSegArgs),
    /// Time the perception chain per stage for each model, backend and thread count
    /// (medians), optionally side by side with the authors' Python pipeline.
    Bench(bench::BenchArgs),
    /// The twin as a vehicle on the wire, in real time (or --speed K x): an ArduSub-like
    /// MAVLink endpoint, a Ping2 on UDP and the down camera as a TCP frame stream
    /// (docs/sitl.md). Writes sitl-truth.csv and sitl-summary.json into --out.
    Sitl(sitl::SitlArgs),
    /// The autonomy (perception, planner, autopilot) against a vehicle on the wire: the twin's
    /// `cavepi sitl` or ArduSub and a Ping2 (docs/sitl.md). Writes run-log.jsonl into --out.
    Run(run::RunArgs),
    /// Replay a dive record (`sim --mcap`, `run --mcap`) open loop through the current
    /// perception and autonomy (the run's configuration, --set on top, or another detector)
    /// and report where the decisions differ from the logged ones; writes replay.json and the
    /// replay's own record into --out (docs/record.md).
    Replay(replay::ReplayArgs),
    /// The cave survey of a dive record (any host's `--mcap`): its stations from the vehicle's
    /// own heading, depth and visual odometry on the recorded frames (or its speed model), as
    /// Survex's survey.svx, survey.csv and survey.json (docs/survey.md). `cavepi sim` writes
    /// the same survey into its run folder.
    Survey(survey::SurveyArgs),
    /// One self-contained HTML page of a run folder: the numbers of summary.json, the
    /// autopilot's phases, the events, plots, a contact sheet of key frames with the
    /// perception's overlay (from dive/), the survey's plan view; writes RUN_DIR/report.html
    /// (docs/report.md).
    Report(html_report::ReportArgs),
    /// The autonomy as two ROS 2 nodes (perception, control) linked by DDS topics, with the
    /// authors' UDP JSON fallback (docs/ros2.md).
    Node {
        #[command(subcommand)]
        cmd: node::NodeCmd,
    },
    /// Drive a vehicle (or `cavepi sitl`) from the keyboard over MAVLink: the authors' map
    /// q w e / a d / z x c, i / k up / down, r / v power; 1 arm, 0 disarm, Esc quit
    /// (docs/vehicle.md). The current command is shown on one status line.
    Teleop(teleop::TeleopArgs),
    /// Write a labelled data set from the twin with the physical camera model: images/,
    /// masks/ (0 background, 255 caveline) and meta.jsonl; poses along the line and away
    /// from it, randomised water, light and camera per image (docs/rendering.md).
    Dataset(dataset::DatasetArgs),
    /// Train a caveline segmentation network (`lite`) on labelled folders or twin data, validate
    /// every epoch, checkpoint, and export the best epoch as ONNX (docs/training.md).
    Train(train::TrainArgs),
    /// Write a linear colour classifier (the redness rule r - (g + b)/2 > 60.25) as an ONNX
    /// model: a baseline with meaningful output for detect, eval-seg, bench and
    /// `sim --perception onnx:`, not a trained network.
    ColourModel {
        /// Output .onnx file.
        #[arg(long, default_value = "redness.onnx")]
        out: PathBuf,
        /// Network input size WxH.
        #[arg(long, default_value = "256x256", value_name = "WxH")]
        input_size: String,
    },
}

#[derive(Subcommand)]
enum TuneCmd {
    /// Merge the tune.json files of a sharded sweep (`--shard i/n`) into one report.
    Merge {
        /// The shards' tune.json files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Output folder for the merged tune.json and tune.md.
        #[arg(long, default_value = "runs/tune-merged")]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum CampaignCmd {
    /// Merge the campaign.json files of a sharded campaign (`--shard i/n`) into one report.
    Merge {
        /// The shards' campaign.json files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Output folder for the merged campaign.json and campaign.md.
        #[arg(long, default_value = "runs/campaign-merged")]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum WorldCmd {
    /// Print a world's TOML (a built-in name or a file); validates it on the way.
    Show {
        /// Built-in world name or path to a .toml file.
        name: String,
    },
}

#[derive(clap::Args)]
struct SimArgs {
    /// Camera model: `simple` shading or a water preset of the physical model (clear-spring,
    /// tank, coastal, silty-cave), replacing the world's `[optics]` (default: the world's).
    #[arg(long, value_name = "PRESET")]
    optics: Option<String>,
    /// Built-in world name (see `cavepi worlds`) or path to a world TOML file.
    #[arg(long, default_value = DEFAULT_WORLD)]
    world: String,
    /// Seed of every noise source; the same seed gives the same result bit for bit.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Mission length in simulated seconds (default: the world's mission.duration_s).
    #[arg(long)]
    duration: Option<f64>,
    /// Planner: `paper` (Algorithm 1: farthest contour centroid) or `deployed` (the
    /// authors' code: fitted segments).
    #[arg(long)]
    planner: Option<String>,
    /// Horizontal guidance: `paper` (the PD on psi, the default) or `ours` (ground-plane
    /// pure pursuit with a current observer; docs/follower.md). Same as `--set controller=...`.
    #[arg(long)]
    controller: Option<String>,
    /// Output folder (default: runs/<world>-<seed>/).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Down-camera segmentation: `classical` (the twin's colour detector), `onnx:M.onnx`
    /// (a network in the loop, run with --backend and --threads) or `onnx:default` (the shipped
    /// `lite` model, models/lite-default.onnx).
    #[arg(long, default_value = "classical")]
    perception: String,
    /// Inference backend for `--perception onnx:`: `tract` or `onnxruntime`.
    #[arg(long, default_value = "tract")]
    backend: String,
    /// Inference threads for `--perception onnx:` (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// With a network: `measured` sets perception_latency_s to the chain's median time on
    /// this machine (timed on rendered frames before the run) and caps perception_rate_hz at
    /// its inverse; `config` keeps both as configured.
    #[arg(long, default_value = "measured")]
    latency_model: String,
    #[command(flatten)]
    config: ConfigArgs,
    #[command(flatten)]
    faults: FaultArgs,
    /// Write a dive record into <out>/dive/: a rosbag2 directory (metadata.yaml and an MCAP
    /// file) of the camera frames, overlays, line observations, sensors, decisions, commands,
    /// events and ground truth (docs/record.md).
    #[arg(long)]
    mcap: bool,
    /// How the record stores camera frames: `jpeg` (small) or `png` (lossless: `cavepi
    /// replay` then sees exactly the frames the mission saw).
    #[arg(long, default_value = "jpeg", requires = "mcap")]
    mcap_frames: cavepi_ros2::record::FrameFormat,
    /// Serve the record's channels live over the Foxglove WebSocket protocol on HOST:PORT
    /// (e.g. 127.0.0.1:8765; port 0 picks one and prints it); with or without --mcap.
    #[arg(long, value_name = "HOST:PORT")]
    foxglove: Option<String>,
    /// With --foxglove: wait up to this many seconds for a client to subscribe before the mission starts.
    #[arg(long, value_name = "S", requires = "foxglove")]
    foxglove_wait: Option<f64>,
    /// Skip the PNG plots.
    #[arg(long)]
    no_plots: bool,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

/// Faults the twin injects (`cavepi sim`, `cavepi sitl`).
#[derive(clap::Args)]
pub(crate) struct FaultArgs {
    /// Inject a fault: `KIND@T[+DURATION][:KEY=VALUE,...]`, e.g. `camera-dropout@60+10`,
    /// `thruster-weak@40:index=2,value=0.3` (repeatable; added to the config's `[[faults]]`;
    /// the kinds are in docs/faults.md).
    #[arg(long = "fault", value_name = "KIND@T")]
    faults: Vec<String>,
}

impl FaultArgs {
    /// Adds the faults to `cfg`'s and checks the result.
    pub(crate) fn apply(&self, cfg: &mut RunConfig) -> Result<()> {
        for f in &self.faults {
            cfg.faults.push(cavepi_sim::faults::FaultSpec::parse(f).map_err(|e| anyhow::anyhow!("--fault {e}"))?);
        }
        cfg.validate()?;
        Ok(())
    }
}

/// The preset every command starts from.
pub(crate) const DEFAULT_PRESET: &str = "paper";

/// The run configuration flags the commands share.
#[derive(clap::Args)]
pub(crate) struct ConfigArgs {
    /// The autonomy to start from: `paper` (the paper's algorithm and gains) or `cavepi` (our
    /// ground follower with the tracked-region rule and region filter); --config and --set
    /// apply on top.
    #[arg(long, default_value = DEFAULT_PRESET)]
    pub(crate) preset: Preset,
    /// A run configuration TOML file (all keys, as printed by `cavepi config`, or some of
    /// them); its keys replace the preset's, --set applies on top.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one configuration key, e.g. `--set autopilot.heading_kp=3.0`
    /// or `--set perception_latency_s=0.5` (repeatable; see `cavepi config`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

impl ConfigArgs {
    /// The preset, the file's keys, then `first` (what other flags imply), then the --set overrides.
    pub(crate) fn load(&self, first: &[String]) -> Result<RunConfig> {
        let mut base = RunConfig::preset(self.preset);
        if let Some(p) = &self.config {
            let text = std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?;
            let table: toml::Table = toml::from_str(&text).with_context(|| format!("{}", p.display()))?;
            base = base.with_table(table).with_context(|| format!("{}", p.display()))?;
        }
        let sets: Vec<String> = first.iter().chain(&self.sets).cloned().collect();
        Ok(base.with_overrides(&sets)?)
    }
}

#[derive(clap::Args)]
struct SnapshotArgs {
    /// Camera model: `simple` or a water preset (as `cavepi sim --optics`).
    #[arg(long, value_name = "PRESET")]
    optics: Option<String>,
    /// Built-in world name or path to a world TOML file.
    #[arg(long, default_value = DEFAULT_WORLD)]
    world: String,
    /// Vehicle body origin north,east,down in metres (default: the world's start at the target depth).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    at: Option<Vec<f64>>,
    /// Vehicle heading, degrees (default: the world's start heading).
    #[arg(long, allow_negative_numbers = true)]
    yaw_deg: Option<f64>,
    /// Which camera: down or front.
    #[arg(long, default_value = "down")]
    camera: String,
    /// Output PNG (the mask goes beside it as NAME-mask.png).
    #[arg(long, default_value = "snapshot.png")]
    out: PathBuf,
    /// Seed of the pixel noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

fn main() {
    if let Err(e) = real_main() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn real_main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Sim(a) => sim(a),
        Cmd::Worlds => {
            for (name, text) in BUILTIN_WORLDS {
                let spec = WorldSpec::from_toml(text, name)?;
                println!("{name:<16} {}", spec.description);
            }
            Ok(())
        }
        Cmd::World { cmd: WorldCmd::Show { name } } => {
            match cavepi_sim::world::builtin_toml(&name) {
                Some(t) => print!("{t}"),
                None => {
                    WorldSpec::load(&name)?;
                    print!("{}", std::fs::read_to_string(&name)?);
                }
            }
            Ok(())
        }
        Cmd::Config { preset } => {
            print!("{}", toml::to_string_pretty(&RunConfig::preset(preset))?);
            Ok(())
        }
        Cmd::Snapshot(a) => snapshot(a),
        Cmd::Compare(a) => compare::compare(a),
        Cmd::Detect(a) => detect::detect(a),
        Cmd::EvalSeg(a) => eval_seg::eval_seg(a),
        Cmd::Bench(a) => bench::bench(a),
        Cmd::Sitl(a) => sitl::sitl(a),
        Cmd::Run(a) => run::run(a),
        Cmd::Replay(a) => replay::replay(a),
        Cmd::Survey(a) => survey::survey(a),
        Cmd::Report(a) => html_report::report(a),
        Cmd::Node { cmd } => node::node(cmd),
        Cmd::Teleop(a) => teleop::teleop(a),
        Cmd::Dataset(a) => dataset::dataset(a),
        Cmd::Train(a) => train::train(a),
        Cmd::ColourModel { out, input_size } => {
            let hw = cavepi_onnx::metadata::parse_size_wh(&input_size)
                .with_context(|| format!("--input-size {input_size}: expected WxH, e.g. 256x256"))?;
            let rule = cavepi_onnx::models::ColourRule::redness();
            let bytes = cavepi_onnx::models::colour_classifier(&rule, hw, cavepi_onnx::ChannelOrder::Bgr);
            std::fs::write(&out, bytes).with_context(|| format!("cannot write {}", out.display()))?;
            println!("wrote {} ({}x{} input, BGR, paper normalisation)", out.display(), hw[1], hw[0]);
            Ok(())
        }
        Cmd::Tune { cmd: Some(TuneCmd::Merge { files, out }), .. } => tune::merge(&files, &out),
        Cmd::Tune { cmd: None, args } => tune::tune(args),
        Cmd::Campaign { cmd: Some(CampaignCmd::Merge { files, out }), .. } => campaign::merge(&files, &out),
        Cmd::Campaign { cmd: None, args } => campaign::campaign(args),
    }
}

fn sim(a: SimArgs) -> Result<()> {
    let mut world = World::load(&a.world)?;
    if let Some(p) = &a.optics {
        world = world.with_optics(p)?;
    }
    let mut first = Vec::new();
    if let Some(d) = a.duration {
        first.push(format!("duration_s={d}"));
    }
    if let Some(p) = &a.planner {
        if p.parse::<cavepi_control::planner::PlannerKind>().is_err() {
            bail!("--planner {p}: expected `paper` or `deployed`");
        }
        first.push(format!("planner.kind=\"{p}\""));
    }
    if let Some(c) = &a.controller {
        c.parse::<cavepi_sim::runner::ControllerKind>().map_err(|e| anyhow::anyhow!("--controller: {e}"))?;
        first.push(format!("controller=\"{c}\""));
    }
    let mut cfg = a.config.load(&first)?;
    a.faults.apply(&mut cfg)?;
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from(format!("runs/{}-{}", world.spec.name, a.seed)));
    let net = match a.perception.as_str() {
        "classical" => None,
        p if p.starts_with("onnx:") => {
            let path = PathBuf::from(&p["onnx:".len()..]);
            if a.threads == Some(0) {
                bail!("--threads must be at least 1");
            }
            let det = cavepi_onnx::detector::Detector::load_network(
                &path,
                a.backend.parse()?,
                a.threads,
                &Default::default(),
            )?;
            match a.latency_model.as_str() {
                "measured" => {
                    let measured = perception::measure_chain_s(&det, &world, &cfg)?;
                    cfg.perception_latency_s = measured;
                    cfg.perception_rate_hz = cfg.perception_rate_hz.min(1.0 / measured);
                    eprintln!(
                        "perception chain: median {:.1} ms on this machine -> latency {:.3} s, rate {:.2} Hz",
                        measured * 1e3,
                        cfg.perception_latency_s,
                        cfg.perception_rate_hz
                    );
                }
                "config" => {}
                other => bail!("--latency-model {other}: expected `measured` or `config`"),
            }
            Some(det)
        }
        other => bail!("--perception {other}: expected `classical`, `onnx:PATH` or `onnx:default`"),
    };
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    if a.foxglove_wait.is_some_and(|w| !(w.is_finite() && w >= 0.0)) {
        bail!("--foxglove-wait must be a number of seconds >= 0");
    }
    let record = report::RecordArgs {
        dir: a.mcap.then(|| out.join("dive")),
        frames: a.mcap_frames,
        foxglove: a.foxglove.clone(),
        foxglove_wait_s: a.foxglove_wait.unwrap_or(0.0),
        sources: &[
            cavepi_ros2::record::Source::Camera,
            cavepi_ros2::record::Source::Frames,
            cavepi_ros2::record::Source::Ticks,
            cavepi_ros2::record::Source::Truth,
        ],
        lossy: false,
    };
    match net {
        None => report::run_and_report(&world, &cfg, a.seed, &out, !a.no_plots, !a.quiet, None, &record),
        Some(mut det) => {
            let desc = det.describe();
            let net = Some((&mut det as &mut dyn cavepi_sim::runner::Segmentation, desc));
            report::run_and_report(&world, &cfg, a.seed, &out, !a.no_plots, !a.quiet, net, &record)
        }
    }
}

fn snapshot(a: SnapshotArgs) -> Result<()> {
    use cavepi_core::frames::{Euler, Vec3};
    let mut world = World::load(&a.world)?;
    if let Some(p) = &a.optics {
        world = world.with_optics(p)?;
    }
    let cfg = RunConfig::default();
    let s = &world.spec.vehicle;
    if let Some(v) = &a.at {
        if v.len() != 3 {
            bail!("--at: expected north,east,down in metres, got {} values", v.len());
        }
    }
    let at = a.at.unwrap_or_else(|| vec![s.start_m[0], s.start_m[1], world.spec.mission.target_depth_m]);
    let yaw = a.yaw_deg.unwrap_or(s.start_yaw_deg).to_radians();
    let r_nb = Euler::new(0.0, 0.0, yaw).rot_body_to_ned();
    let (cam, rot) = match a.camera.as_str() {
        "down" => (cfg.sensors.down_camera, cavepi_core::frames::rot_down_optical_to_body()),
        "front" => (cfg.sensors.front_camera, cavepi_core::frames::rot_front_optical_to_body()),
        other => bail!("--camera {other}: expected `down` or `front`"),
    };
    let pose = cavepi_sim::render::CameraPose {
        pos_ned_m: Vec3::new(at[0], at[1], at[2]) + r_nb * Vec3::from(cam.pos_body_m),
        rot_opt_to_ned: r_nb * rot,
    };
    let shading = cavepi_sim::render::Shading { noise_sd: cam.noise_sd, ..Default::default() };
    let frame = cavepi_sim::render::render(
        &world,
        &cam.pinhole(),
        &pose,
        &shading,
        Some(cavepi_core::rng::Rng::new(a.seed, 4).next_u64()),
    );
    cavepi_eval::images::save_rgb(&a.out, &frame.image)?;
    let stem = a.out.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "snapshot".into());
    let mask_path = a.out.with_file_name(format!("{stem}-mask.png"));
    cavepi_eval::images::save_gray(&mask_path, &frame.rope_mask)?;
    let class_path = a.out.with_file_name(format!("{stem}-classes.png"));
    cavepi_eval::images::save_gray(&class_path, &frame.class_mask)?;
    println!(
        "wrote {}, {} and {} (class ids: docs/rendering.md)",
        a.out.display(),
        mask_path.display(),
        class_path.display()
    );
    Ok(())
}
