//! Scripted-expert demos as the carrier sees them (its behaviour cloning): one demo per seed with
//! DART noise, the probe view on a share of its frames, and the demo sets of a task list.

use crate::network::Samples;
use crate::parallel::run_parallel;
use crate::training::TrainingError;
use bas_gate::{Probe, ProbeMask, ProbeView};
use bas_sim::episode::{Controller, Episode};
use bas_sim::expert::Expert;
use bas_sim::intervention::Condition;
use bas_sim::physics::ARM_ID;
use bas_sim::task::Task;
use bas_sim::view::{CameraName, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// One scripted-expert demo as the carrier sees it.
pub struct Demo {
    pub instruction: String,
    pub frames: Vec<Vec<u8>>,
    pub states: Vec<[f32; 8]>,
    pub actions: Vec<[f32; 7]>,
    pub success: bool,
}

/// Which instructions the demos carry.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum DemoWordings {
    /// LIBERO's regime: every demo of a task carries its one instruction.
    Clean,
    /// Half the demos (drawn from the seed) carry a control rewording instead, which teaches the
    /// carrier to read the words that stay (the target noun).
    #[default]
    CleanAndControl,
}

/// The demo's condition and the random stream it continues with. The rewording draw is made in
/// both regimes, so the rest of the demo (its DART noise) is the same either way.
fn demo_condition(seed: u64, wordings: DemoWordings) -> (Condition, ChaCha8Rng) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xd3a0);
    let reworded = rng.random_bool(0.5);
    let condition = if reworded && wordings == DemoWordings::CleanAndControl {
        Condition::Control(None)
    } else {
        Condition::Clean
    };
    (condition, rng)
}

/// Runs the expert on `task` (clean scene) from `seed`, rendering the agent view at the view's
/// size before every step, under the instruction `wordings` gives. `noise` (EE-delta units) is
/// added to the executed xyz, not to the recorded action (DART), so the demos show how the
/// expert recovers from the drift a learned policy will have. Each frame is recorded as its
/// probe view (Eq. 5 under `probe_view`, the ground-truth mask of the arm and the goal's objects)
/// with probability `probe_frames`, drawn from a stream of its own so that the rest of the demo
/// is the same for every `probe_frames`.
pub fn expert_demo(
    task: &Task,
    seed: u64,
    view: &mut View,
    noise: f32,
    wordings: DemoWordings,
    probe_frames: f32,
    probe_view: ProbeView,
) -> Result<Demo, TrainingError> {
    let (condition, mut rng) = demo_condition(seed, wordings);
    let (mut ep, mut obs) = Episode::reset(task, condition, seed)?;
    let mut expert = Expert::new(&ep.applied.goal.clone());
    let probe = Probe::new(probe_view.attenuation());
    let keep = task_ids(&ep);
    let mut probe_draw = ChaCha8Rng::seed_from_u64(seed ^ 0x9b0e);
    let mut demo = Demo {
        instruction: ep.instruction().to_string(),
        frames: Vec::new(),
        states: Vec::new(),
        actions: Vec::new(),
        success: false,
    };
    while !ep.done {
        let frame = view.render(&ep, CameraName::Agent)?;
        let a = expert.act(&ep);
        let executed = perturb(a, noise, &mut rng);
        let rgb = if probe_frames > 0.0 && probe_draw.random::<f32>() < probe_frames {
            let mask = ProbeMask::Ids { ids: &frame.mask, keep: &keep };
            probe.apply(&frame.rgb, frame.width as usize, frame.height as usize, mask)?
        } else {
            frame.rgb
        };
        demo.frames.push(rgb);
        demo.states.push(obs.state);
        demo.actions.push(a);
        obs = ep.step(&executed, Controller::EeDelta)?.observation;
    }
    demo.success = ep.outcome() == bas_sim::episode::Outcome::Success;
    Ok(demo)
}

/// The ids the probe keeps: the arm, then every object the episode's goal names (target first).
pub fn task_ids(ep: &Episode) -> Vec<u32> {
    let goal = ep.applied.goal.all.iter().flat_map(|p| p.objects());
    std::iter::once(ARM_ID).chain(goal.filter_map(|n| ep.scene.object(n)).map(|o| o.id)).collect()
}

/// DART: the executed action is the expert's plus Gaussian noise of `noise` on xyz.
pub(crate) fn perturb(a: [f32; 7], noise: f32, rng: &mut ChaCha8Rng) -> [f32; 7] {
    let mut out = a;
    for v in out.iter_mut().take(3) {
        *v = (*v + noise * gaussian(rng)).clamp(-1.0, 1.0);
    }
    out
}

fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    let (u1, u2): (f32, f32) = (rng.random_range(1e-7..1.0), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

#[derive(Clone, Debug, Serialize)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct DemoOptions {
    /// Successful expert demos per task (failed ones are dropped and replaced).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 40))]
    pub demos: usize,
    /// Of those, held out for validation.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 4))]
    pub val_demos: usize,
    /// DART noise on the executed xyz (EE-delta units; the recorded action stays the expert's).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 0.03))]
    pub noise: f32,
    /// The demos' instructions: clean (LIBERO's regime: one instruction per task) or
    /// clean-and-control (half of them a control rewording).
    #[cfg_attr(feature = "cli", arg(long, value_enum, default_value = "clean-and-control"))]
    pub wordings: DemoWordings,
    /// Probability that a demo frame is recorded as its probe view (Eq. 5: the background
    /// outside the ground-truth mask of the arm and the goal's objects attenuated as
    /// --probe-view says), an augmentation that lets the carrier act on the view the preserving
    /// auxiliary shows it.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 0.0))]
    pub probe_view_frames: f32,
    /// The probe view of those frames: reference (the paper's background attenuation) or
    /// canonical (bas's); the one the campaign's `--probe` will show it.
    #[cfg_attr(feature = "cli", arg(long, default_value = "reference"))]
    pub probe_view: ProbeView,
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 2))]
    pub workers: usize,
}

impl DemoOptions {
    pub fn validate(&self) -> Result<(), TrainingError> {
        if self.val_demos == 0 || self.val_demos >= self.demos {
            return Err(TrainingError::Options(format!(
                "--val-demos {} with --demos {}: expected at least 1 and fewer than the demos",
                self.val_demos, self.demos
            )));
        }
        if !(0.0..=1.0).contains(&self.probe_view_frames) {
            return Err(TrainingError::Options(format!(
                "--probe-view-frames {}: expected a probability in [0, 1]",
                self.probe_view_frames
            )));
        }
        Ok(())
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct TaskDemos {
    pub task: String,
    pub kept: usize,
    pub failed_attempts: usize,
}

pub struct DemoSet {
    pub train: Samples,
    pub val: Samples,
    pub per_task: Vec<TaskDemos>,
}

/// The first `o.demos` successful expert demos of each task, in seed order (task t from
/// `seed_start + 1000 t`), rendered at `image` px; the last `o.val_demos` of each task go to the
/// val split. `tick` is called per attempt.
pub fn collect_demos(
    tasks: &[Task],
    o: &DemoOptions,
    seed_start: u64,
    image: usize,
    horizon: usize,
    mut tick: impl FnMut(),
) -> Result<DemoSet, TrainingError> {
    o.validate()?;
    let attempts = 2 * o.demos + 4;
    let jobs: Vec<(usize, u64)> = (0..tasks.len())
        .flat_map(|t| (0..attempts as u64).map(move |k| (t, seed_start + 1000 * t as u64 + k)))
        .collect();
    let mut kept: Vec<Vec<(u64, Demo)>> = (0..tasks.len()).map(|_| Vec::new()).collect();
    let mut failed = vec![0usize; tasks.len()];
    run_parallel(
        &jobs,
        o.workers,
        || View::new(image as u32, image as u32).map_err(TrainingError::from),
        |view, &(t, seed)| {
            expert_demo(
                &tasks[t],
                seed,
                view,
                o.noise,
                o.wordings,
                o.probe_view_frames,
                o.probe_view,
            )
        },
        |i, r| {
            tick();
            let (t, seed) = jobs[i];
            match r {
                Ok(d) if d.success => kept[t].push((seed, d)),
                Ok(_) => failed[t] += 1,
                Err(e) => tracing::warn!("demo {} seed {seed}: {e}", tasks[t].name),
            }
            true
        },
    )?;
    let mut set = DemoSet {
        train: Samples::new(image, horizon),
        val: Samples::new(image, horizon),
        per_task: Vec::new(),
    };
    for (t, demos) in kept.iter_mut().enumerate() {
        demos.sort_by_key(|(s, _)| *s);
        if demos.len() < o.demos {
            return Err(TrainingError::TooFewDemos {
                task: tasks[t].name.clone(),
                kept: demos.len(),
                attempts,
                wanted: o.demos,
            });
        }
        for (k, (_, d)) in demos.iter().take(o.demos).enumerate() {
            let into = if k < o.demos - o.val_demos { &mut set.train } else { &mut set.val };
            into.push_demo(&d.instruction, &d.frames, &d.states, &d.actions);
        }
        set.per_task.push(TaskDemos {
            task: tasks[t].name.clone(),
            kept: o.demos,
            failed_attempts: failed[t],
        });
    }
    Ok(set)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn libero_regime_demos_carry_only_the_clean_instruction_with_the_same_noise() {
        let mut reworded = 0;
        for seed in 0..64 {
            let (mixed, mut a) = demo_condition(seed, DemoWordings::CleanAndControl);
            let (clean, mut b) = demo_condition(seed, DemoWordings::Clean);
            assert_eq!(clean, Condition::Clean);
            reworded += usize::from(mixed != Condition::Clean);
            assert_eq!(
                a.random::<u64>(),
                b.random::<u64>(),
                "seed {seed}: the noise stream must not depend on the regime"
            );
        }
        assert!(
            (16..=48).contains(&reworded),
            "about half reworded in the mixed regime: {reworded}/64"
        );
    }

    #[test]
    fn probe_view_frames_are_the_probe_of_the_same_frame_and_change_nothing_else() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../assets/tasks/object_milk.toml");
        let task = Task::load(&path).unwrap();
        let mut view = View::new(64, 64).unwrap();
        let mut demo = |p| {
            let r = ProbeView::Reference;
            expert_demo(&task, 7, &mut view, 0.03, DemoWordings::Clean, p, r).unwrap()
        };
        let (plain, all, half) = (demo(0.0), demo(1.0), demo(0.5));
        // The draw has its own stream: the same trajectory whatever the probability.
        assert_eq!((&all.actions, &all.states), (&plain.actions, &plain.states));
        assert_eq!((&half.actions, half.success), (&plain.actions, plain.success));
        // Every frame of `all` is the probe view of `plain`'s: the arm and the goal's objects
        // (milk, basket) as rendered, the rest attenuated.
        let (ep, _) = Episode::reset(&task, Condition::Clean, 7).unwrap();
        let f = view.render(&ep, CameraName::Agent).unwrap();
        let keep = task_ids(&ep);
        assert_eq!(keep.len(), 3, "the arm, the milk and the basket");
        let probe = Probe::new(ProbeView::Reference.attenuation())
            .apply(&f.rgb, 64, 64, ProbeMask::Ids { ids: &f.mask, keep: &keep })
            .unwrap();
        assert_eq!((&plain.frames[0], &all.frames[0]), (&f.rgb, &probe));
        assert_ne!(probe, f.rgb);
        let probed = |d: &Demo| d.frames.iter().zip(&plain.frames).filter(|(a, b)| a != b).count();
        assert_eq!(probed(&all), plain.frames.len());
        let n = probed(&half) as f64 / plain.frames.len() as f64;
        assert!((0.35..0.65).contains(&n), "about half the frames probed, got {n:.2}");
    }
}
