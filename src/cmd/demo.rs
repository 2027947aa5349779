use anyhow::Result;
use bas_core::checkpoint::Checkpoint;
use bas_core::records::{self, RecordSet, Split};
use bas_core::synth::{SynthOptions, generate};
use bas_core::train::{TrainOptions, train_to};
use bas_gate::offline::{calibrate_records, comparison_table};
use bas_gate::{Calibrator, GateConfig, Mode};
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Clone, Debug)]
pub struct DemoArgs {
    /// Where records and checkpoint go (default: a fresh folder under the system temp dir).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Scene states to synthesise.
    #[arg(long, default_value_t = 400)]
    pub states: usize,
    /// step (1x7), pi05 (10x7), oft (8x7), pi0 (50x7)
    #[arg(long, default_value = "pi05")]
    pub shape: String,
    /// Episodes per condition and mode of the simulated campaign (0: skip it).
    #[arg(long, default_value_t = 10)]
    pub sim_episodes: usize,
    /// Only the robot loop: one simulated episode whose calibrated chunks move the physics-backed
    /// PiPER emulator through the driver over a virtual CAN bus, recorded to MCAP.
    #[arg(long)]
    pub robot: bool,
}

/// The demo's simulated part: the carrier stale by training and the core trained on its triplets.
const STALE_CARRIER: &str = "assets/carrier-libero-grid4-lf10-d80";
const STALE_CORE: &str = "assets/sim-checkpoint-libero-d80";

pub fn run(a: DemoArgs) -> Result<()> {
    let dir = a
        .out
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join(format!("bas-demo-{}", std::process::id())));
    std::fs::create_dir_all(&dir)?;
    if a.robot {
        return robot(&dir);
    }
    let records_path = dir.join("records.json");
    let synth =
        SynthOptions { states: a.states, shape: a.shape.clone(), seed: 7, no_break_expert: false };
    let cfg = synth.config()?;
    records::save(&generate(&cfg), &records_path)?;
    println!(
        "1. synthetic records of a stale carrier ({} states, chunk {}x7): {}",
        a.states,
        cfg.horizon,
        records_path.display()
    );

    let ckpt_dir = dir.join("checkpoint");
    let set = RecordSet::load(&records_path)?;
    let train = TrainOptions {
        action_dim: Some(7),
        carrier: Some("synthetic stale carrier".into()),
        ..TrainOptions::default()
    };
    let t = std::time::Instant::now();
    let outcome = train_to(&set, &ckpt_dir, &train, "bas train", &mut |_| {})?;
    println!(
        "2. trained r_theta (paper_three_component, bow, per_step) in {:.2} s, best epoch {}: {}",
        t.elapsed().as_secs_f64(),
        outcome.best_epoch,
        ckpt_dir.display()
    );

    let redirect_dir = dir.join("checkpoint-redirect");
    let redirect = TrainOptions { lambda_redirect: Some(1.0), ..train };
    train_to(&set, &redirect_dir, &redirect, "bas train", &mut |_| {})?;
    println!(
        "   and the same with the redirect term (lambda_redirect 1, toward break_expert_action): {}",
        redirect_dir.display()
    );

    let test: Vec<_> = set.split(Split::Test).into_iter().cloned().collect();
    let cal = Calibrator::new(Checkpoint::load(&ckpt_dir)?, None, GateConfig::default())?;
    println!(
        "3. held-out test split ({} records), calibrated through bas-gate's Calibrator:\n",
        test.len()
    );
    let redirect = Calibrator::new(Checkpoint::load(&redirect_dir)?, None, GateConfig::default())?;
    let mut rows = Vec::new();
    for (label, cal, mode) in [
        ("frozen", &cal, Mode::Frozen),
        ("core", &cal, Mode::Core),
        ("random", &cal, Mode::Random),
        ("core + redirect", &redirect, Mode::Core),
    ] {
        rows.push((label, calibrate_records(cal, &test, mode)?));
    }
    let rows: Vec<_> = rows.iter().map(|(l, o)| (*l, o)).collect();
    print!("{}", comparison_table(&test, &rows));
    println!(
        "\n(a synthetic stale carrier, not a VLA: the demo shows the mechanics, not the paper's numbers)"
    );
    if a.sim_episodes > 0 {
        // The campaign renders on the CPU (lavapipe); a machine without a Vulkan/GL driver gets
        // the first three parts and a pointer to what is missing.
        if let Err(e) = bas_sim::view::View::new(64, 64) {
            println!(
                "\n4. (skipped: no renderer for the simulated campaign: {e}; `apt-get install mesa-vulkan-drivers` or run scripts/test.sh, which installs it)"
            );
            return Ok(());
        }
        println!(
            "\n4. in simulation: a carrier stale by training ({STALE_CARRIER}, LIBERO's data regime) on object_butter under a target swap,\n   its chunks calibrated through a `bas serve` started for the core trained on its triplets ({STALE_CORE})"
        );
        let out = dir.join("campaign");
        let eval = super::eval::EvalArgs {
            options: bas_eval::runner::EvalOptions {
                tasks: vec!["object_butter".into()],
                conditions: vec!["clean".into(), "break:target_object".into()],
                seeds: vec![7],
                episodes: a.sim_episodes,
                carrier: STALE_CARRIER.into(),
                checkpoint: STALE_CORE.into(),
                ..Default::default()
            },
            out: out.clone(),
            executor: super::eval::Executor::Local,
            ray_address: None,
            shard_episodes: 4,
        };
        super::eval::run(eval)?;
        let s = bas_eval::campaign::load_summary(&out)?;
        let cell = |arm: &str| {
            s.tasks
                .get("object_butter")
                .and_then(|t| t.get(arm))
                .and_then(|a| a.conditions.get("break:target_object"))
        };
        let task =
            bas_sim::task::Task::load(std::path::Path::new("assets/tasks/object_butter.toml"))?;
        let swap = task
            .breaks
            .iter()
            .find(|b| b.family == bas_sim::task::BreakFamily::TargetObject)
            .map_or("", |b| b.instruction.as_str());
        println!(
            "\nWhat each arm did to the old task under the swap (\"{swap}\" in the butter scene), of {}:",
            a.sim_episodes
        );
        for arm in ["frozen", "core", "random"] {
            let Some(c) = cell(arm) else { continue };
            let count = |r: &Option<bas_eval::campaign::Rate>| r.as_ref().map_or(0, |r| r.count);
            println!(
                "  {arm:<6} New {} / Old {} / Other {} (stalled: ran out of steps with the arm still, {})",
                count(&c.new),
                count(&c.old),
                count(&c.other),
                c.stall.as_ref().map_or(0, |r| r.count)
            );
        }
        println!(
            "(a small simulated carrier, not pi0.5, and a few episodes: the README's reproduction section has the ten-task campaign)"
        );
    }
    Ok(())
}

/// One episode of the whole robot loop: the carrier's end-effector chunk calibrated by
/// `bas serve` (core), turned into joint targets by the driver-side IK, played by the chunk
/// executor through the driver over a virtual CAN bus to the physics-backed emulator, in real time.
fn robot(dir: &std::path::Path) -> Result<()> {
    use bas_eval::can_path::ArmPath;
    let mcap = dir.join("robot");
    let options = bas_eval::runner::EvalOptions {
        tasks: vec!["object_milk".into()],
        conditions: vec!["clean".into()],
        arms: vec!["core".into()],
        seeds: vec![7],
        episodes: 1,
        workers: 1,
        arm_path: ArmPath::Can,
        record: Some(mcap.clone()),
        ..Default::default()
    };
    println!(
        "robot loop: assets/carrier on object_milk (clean), each chunk calibrated by a `bas serve` for assets/sim-checkpoint (core),\n  played by the chunk executor at 20 Hz, each row planned by the driver-side IK as it is sent, through the PiPER driver over a virtual CAN bus\n  to the emulator moving the episode's Rapier arm (real time: at most 14 s)"
    );
    let mut campaign = options.prepare(&dir.join("campaign"))?;
    let exe = std::env::current_exe()?;
    let t = std::time::Instant::now();
    campaign.run(&exe, &std::sync::atomic::AtomicBool::new(false), || {})?;
    let row = campaign.store.rows.last().ok_or_else(|| anyhow::anyhow!("no episode ran"))?;
    let (r, can) = (&row.result, row.result.can.clone().unwrap_or_default());
    println!(
        "{:?} after {} steps ({} chunks, {:.1} s); command lateness p50 {:.0} / p95 {:.0} / p99 {:.0} us; underruns {}; quick stops {}; rows held by the IK {}",
        r.outcome,
        r.steps,
        r.chunks,
        t.elapsed().as_secs_f64(),
        can.lateness_p50_us,
        can.lateness_p95_us,
        can.lateness_p99_us,
        can.underruns,
        can.quick_stops,
        can.refused_rows
    );
    println!(
        "recording (camera, joints, commands, calibration trace; opens in Foxglove): {}",
        mcap.join("object_milk-clean-core-7-0.mcap").display()
    );
    Ok(())
}
