//! The method's training data from the frozen carrier: triplet records (clean, control, break) at
//! states along scripted-expert rollouts, in the reference's format.

use crate::demos::perturb;
use crate::parallel::run_parallel;
use crate::policy::{Observation, Policy, PolicySource};
use crate::training::{COLLECT_SEED, TrainingError};
use bas_core::records::{Split, TripletRecord};
use bas_sim::episode::{Controller, Episode, Outcome};
use bas_sim::expert::Expert;
use bas_sim::intervention::Condition;
use bas_sim::task::Task;
use bas_sim::view::{CameraName, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The action space of the records `collect_triplets` writes: this simulator's EE-delta
/// actions, each coordinate in [-1, 1] (xyz x 0.05 m, rpy x 0.5 rad, gripper -1 open).
pub const ACTION_SPACE: &str = "bas_sim_ee_delta";

/// Where the redirect term's target (`break_expert_action`) comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum RedirectTargets {
    /// At states on the clean expert's rollout, the changed task's expert's next action held for
    /// the chunk (often while the old object is already held: a weak target).
    #[default]
    HeldAction,
    /// Only on records along the changed task's own expert rollout (same scene seed), at states
    /// before its first grasp: the changed task's expert chunk from there. The clean-path records
    /// then carry none.
    ChangedRollout,
}

/// How `collect_triplets` samples: every `stride` steps, DART noise `noise` on the executed xyz.
#[derive(Clone, Copy, Debug)]
pub struct TripletSampling {
    pub stride: usize,
    pub noise: f32,
    pub redirect: RedirectTargets,
}

/// The frozen policy's chunk at one state (its views rendered as it reads them) under each of
/// `texts`.
fn policy_chunks(
    policy: &dyn Policy,
    ep: &Episode,
    view: &mut View,
    state: &[f32; 8],
    texts: &[&str],
) -> Result<Vec<Vec<f32>>, TrainingError> {
    let rgb = view.render(ep, CameraName::Agent)?.rgb;
    let wrist = match policy.shape().wrist {
        true => Some(view.render(ep, CameraName::Wrist)?.rgb),
        false => None,
    };
    texts
        .iter()
        .map(|&instruction| {
            let obs = Observation { rgb: &rgb, wrist: wrist.as_deref(), state, instruction };
            Ok(policy.act(&obs)?.actions)
        })
        .collect()
}

/// A control rewording of `task` drawn from `rng`.
fn drawn_control(task: &Task, rng: &mut ChaCha8Rng) -> String {
    task.instructions.control[rng.random_range(0..task.instructions.control.len())].clone()
}

/// The next `h` rows of `actions` from `step`, the last one repeated past the end.
fn chunk_from(actions: &[[f32; 7]], step: usize, h: usize) -> Vec<f64> {
    (0..h).flat_map(|k| actions[(step + k).min(actions.len() - 1)]).map(f64::from).collect()
}

fn to64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

/// Triplet records at states along scripted-expert rollouts of `task`'s clean goal (with DART
/// noise on the executed xyz): every `stride` steps the frozen policy is queried on the same
/// frame and state under the clean instruction, a control rewording and each break instruction.
/// The expert action is the clean expert's next H actions. The break expert action (the redirect
/// term's target) is set as `sampling.redirect` says. Records of a seed share a split.
pub fn collect_triplets(
    task: &Task,
    seed: u64,
    policy: &dyn Policy,
    view: &mut View,
    sampling: TripletSampling,
    split: bas_core::records::Split,
) -> Result<Vec<bas_core::records::TripletRecord>, TrainingError> {
    use bas_core::records::TripletRecord;
    let TripletSampling { stride, noise, redirect } = sampling;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a11);
    let (mut ep, mut obs) = Episode::reset(task, Condition::Clean, seed)?;
    let mut expert = Expert::new(&task.goal);
    let h = policy.shape().horizon;
    let clean = task.instructions.clean.as_str();
    // (step, control text, [clean, control, break 0, break 1, ...], held target per break)
    type Pending = (usize, String, Vec<Vec<f32>>, Vec<[f32; 7]>);
    let mut pending: Vec<Pending> = Vec::new();
    let mut actions: Vec<[f32; 7]> = Vec::new();
    while !ep.done {
        if ep.steps % stride == 0 {
            let control = drawn_control(task, &mut rng);
            let mut texts = vec![clean, control.as_str()];
            texts.extend(task.breaks.iter().map(|b| b.instruction.as_str()));
            let chunks = policy_chunks(policy, &ep, view, &obs.state, &texts)?;
            let held = task.breaks.iter().map(|b| Expert::new(&b.goal).act(&ep)).collect();
            pending.push((ep.steps, control, chunks, held));
        }
        let a = expert.act(&ep);
        let executed = perturb(a, noise, &mut rng);
        actions.push(a);
        obs = ep.step(&executed, Controller::EeDelta)?.observation;
    }
    // One record of break k from the carrier's clean, control and break chunks at a state.
    let record = |id: String, state: String, k: usize, control: &str, [c, u, b]: [&[f32]; 3]| {
        TripletRecord {
            record_id: Some(id),
            case_id: task.name.clone(),
            family: task.breaks[k].family.name().to_string(),
            split,
            source_state_id: Some(state),
            clean_instruction: clean.to_string(),
            control_instruction: control.to_string(),
            break_instruction: task.breaks[k].instruction.clone(),
            clean_base_action: to64(c),
            control_base_action: to64(u),
            break_base_action: to64(b),
            expert_action: Vec::new(),
            break_expert_action: None,
            action_space: Some(ACTION_SPACE.into()),
            action_normalization: Some("unit_ee_delta".into()),
            extra: Default::default(),
        }
    };
    let mut out = Vec::new();
    for (step, control, chunks, held) in pending {
        for (k, held) in held.iter().enumerate() {
            let state = format!("{}/{seed}/{step}", task.name);
            let cub = [&chunks[0][..], &chunks[1], &chunks[2 + k]];
            let mut r = record(format!("{state}/{k}"), state, k, &control, cub);
            r.expert_action = chunk_from(&actions, step, h);
            if redirect == RedirectTargets::HeldAction {
                r.break_expert_action = Some((0..h).flat_map(|_| to64(held)).collect());
            }
            out.push(r);
        }
    }
    if redirect == RedirectTargets::ChangedRollout {
        for k in 0..task.breaks.len() {
            for (step, control, chunks, target) in
                changed_rollout(task, k, seed, policy, view, stride, noise)?
            {
                let state = format!("{}/{seed}/changed{k}/{step}", task.name);
                let cub = [&chunks[0][..], &chunks[1], &chunks[2]];
                let mut r = record(state.clone(), state, k, &control, cub);
                // Off the clean path there is no clean expert chunk: the imitation target is the
                // frozen carrier's own clean action, so the task shown is kept where it is.
                r.expert_action = to64(&chunks[0]);
                r.break_expert_action = Some(target);
                out.push(r);
            }
        }
    }
    Ok(out)
}

/// A state on a changed task's rollout: step, control text, the carrier's [clean, control, break]
/// chunks and the changed expert's chunk from there.
type ChangedState = (usize, String, Vec<Vec<f32>>, Vec<f64>);

/// The changed task's (break `k`'s) expert rolled out on its own scene from `seed`, with DART
/// noise; every `stride` steps before its first grasp, the frozen carrier's chunks under the
/// clean instruction, a control rewording and break `k`'s instruction, with the changed expert's
/// next H actions. Empty when the expert does not reach the changed goal (nothing to imitate).
fn changed_rollout(
    task: &Task,
    k: usize,
    seed: u64,
    policy: &dyn Policy,
    view: &mut View,
    stride: usize,
    noise: f32,
) -> Result<Vec<ChangedState>, TrainingError> {
    let b = &task.breaks[k];
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a11 ^ ((k as u64 + 1) << 32));
    let (mut ep, mut obs) = Episode::reset(task, Condition::Break(Some(b.family)), seed)?;
    let mut expert = Expert::new(&ep.applied.goal.clone());
    let mut pending = Vec::new();
    let mut actions: Vec<[f32; 7]> = Vec::new();
    let mut grasped = false;
    while !ep.done {
        if !grasped && ep.steps % stride == 0 {
            let control = drawn_control(task, &mut rng);
            let texts =
                [task.instructions.clean.as_str(), control.as_str(), b.instruction.as_str()];
            let chunks = policy_chunks(policy, &ep, view, &obs.state, &texts)?;
            pending.push((ep.steps, control, chunks));
        }
        let a = expert.act(&ep);
        grasped |= a[6] > 0.0;
        let executed = perturb(a, noise, &mut rng);
        actions.push(a);
        obs = ep.step(&executed, Controller::EeDelta)?.observation;
    }
    if ep.outcome() != Outcome::New {
        return Ok(Vec::new());
    }
    let h = policy.shape().horizon;
    Ok(pending
        .into_iter()
        .map(|(step, control, chunks)| (step, control, chunks, chunk_from(&actions, step, h)))
        .collect())
}

#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct CollectOptions {
    /// Rollouts per task.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 40))]
    pub rollouts: usize,
    /// Every this many rollouts is the val split.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 5))]
    pub val_every: usize,
    /// Query the policy every this many steps (default: its replanning interval).
    #[cfg_attr(feature = "cli", arg(long))]
    pub stride: Option<usize>,
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 0.03))]
    pub noise: f32,
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 2))]
    pub workers: usize,
    /// Where the redirect term's targets (break_expert_action) come from.
    #[cfg_attr(feature = "cli", arg(long, value_enum, default_value = "held-action"))]
    pub redirect_targets: RedirectTargets,
}

/// Triplet records (the reference format) from the frozen policy (the carrier, or a policy
/// server) along expert rollouts of each task, in task and seed order, validated. `tick` is
/// called per rollout.
pub fn collect_records(
    tasks: &[Task],
    policy: &PolicySource,
    o: &CollectOptions,
    mut tick: impl FnMut(),
) -> Result<Vec<TripletRecord>, TrainingError> {
    if let Some(t) = tasks.iter().find(|t| t.breaks.is_empty()) {
        return Err(TrainingError::Options(format!(
            "task {} has no break instructions to collect triplets for",
            t.name
        )));
    }
    if o.val_every < 2 || o.rollouts < o.val_every {
        return Err(TrainingError::Options(format!(
            "--val-every {} with --rollouts {}: expected 2 <= val-every <= rollouts, so both splits get rollouts",
            o.val_every, o.rollouts
        )));
    }
    let shape = policy.shape_and_description()?.0;
    let stride = o.stride.unwrap_or(shape.execute).max(1);
    let size = shape.image as u32;
    let jobs: Vec<(usize, u64)> =
        (0..tasks.len()).flat_map(|t| (0..o.rollouts as u64).map(move |k| (t, k))).collect();
    let mut records = Vec::new();
    run_parallel(
        &jobs,
        o.workers,
        || -> Result<_, TrainingError> { Ok((policy.open()?, View::new(size, size)?)) },
        |(c, v), &(t, k)| {
            let split = if (k as usize + 1).is_multiple_of(o.val_every) {
                Split::Val
            } else {
                Split::Train
            };
            let sampling = TripletSampling { stride, noise: o.noise, redirect: o.redirect_targets };
            collect_triplets(&tasks[t], COLLECT_SEED + k, &**c, v, sampling, split)
        },
        |i, r| {
            tick();
            match r {
                Ok(recs) => records.push((i, recs)),
                Err(e) => tracing::warn!("rollout {i}: {e}"),
            }
            true
        },
    )?;
    records.sort_by_key(|(i, _)| *i);
    let records: Vec<TripletRecord> = records.into_iter().flat_map(|(_, r)| r).collect();
    bas_core::records::validate(&records)?;
    Ok(records)
}
