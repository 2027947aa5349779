//! Synthetic triplet records from a *stale carrier*: a stand-in for a VLA that learned its layouts
//! instead of its words (demos in which each layout always goes with one target), so at a given
//! state it reaches for the object it was trained on whatever the instruction says. Used for
//! demos and tests; named as what it is, never as a real policy.
//!
//! Scene: the ten LIBERO-Object groceries at random table positions, the end effector at a random
//! start. Expert chunk (7-D, libero_env-like, each value in [-1, 1]): xyz = clip(gain * (target -
//! ee_t)), ee_t advancing by `step` * xyz each step, rpy = 0, gripper -1 (open) until within 2 cm
//! then +1. The carrier's chunk for any instruction = expert chunk toward the CLEAN target,
//! plus its own state error (shared by the three conditions), plus a small per-condition error,
//! plus a small deterministic reaction to the wording. The record's expert action is the clean
//! target's chunk; `break_expert_action` is the swapped target's.

use crate::records::{Split, TripletRecord};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

pub const OBJECTS: [&str; 10] = [
    "alphabet soup",
    "cream cheese",
    "salad dressing",
    "bbq sauce",
    "ketchup",
    "tomato sauce",
    "butter",
    "milk",
    "chocolate pudding",
    "orange juice",
];

/// Target-object swap cases (clean target, break target), after the reference's easy swaps.
pub const CASES: [(&str, &str); 4] = [
    ("milk", "orange juice"),
    ("ketchup", "tomato sauce"),
    ("butter", "cream cheese"),
    ("alphabet soup", "bbq sauce"),
];

const CLEAN: &str = "pick up the {} and place it in the basket";
const CONTROLS: [&str; 4] = [
    "pick up the {} and put it in the basket",
    "grab the {} and place it in the basket",
    "pick the {} up and drop it into the basket",
    "please put the {} in the basket",
];

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    /// Scene states, one record each (cases taken in turn).
    pub states: usize,
    /// Chunk horizon H (1 = single actions as in the reference fixtures; pi0.5 LIBERO 10, OFT 8).
    pub horizon: usize,
    pub seed: u64,
    /// Std of the carrier's own error at a state, shared by the three conditions.
    pub state_noise: f64,
    /// Std of the per-condition error.
    pub condition_noise: f64,
    /// Size of the carrier's (wrong-way) reaction to the wording.
    pub wording_sensitivity: f64,
    pub val_fraction: f64,
    pub test_fraction: f64,
    /// Write `break_expert_action` (the swapped target's expert chunk).
    pub break_expert: bool,
}

/// The most action rows (states x horizon) one synthetic set may hold: each row is 7 values in
/// six chunks per record (~170 bytes), so this bounds the set at ~1.7 GB in memory.
pub const MAX_ROWS: usize = 10_000_000;

impl SynthConfig {
    /// Refuses sizes that cannot be built (at least 2 states: train and val; at most
    /// `MAX_ROWS` rows), before anything is allocated.
    pub fn validate(&self) -> Result<(), crate::CoreError> {
        if self.states < 2 {
            return Err(crate::CoreError::Config(format!(
                "--states {}: at least 2 (train and val)",
                self.states
            )));
        }
        if self.horizon == 0 {
            return Err(crate::CoreError::Config(
                "horizon 0: expected at least 1 action per chunk".into(),
            ));
        }
        match self.states.checked_mul(self.horizon) {
            Some(rows) if rows <= MAX_ROWS => Ok(()),
            _ => Err(crate::CoreError::Config(format!(
                "--states {} x horizon {}: more than {MAX_ROWS} action rows (the most a synthetic set holds); use fewer states",
                self.states, self.horizon
            ))),
        }
    }
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            states: 400,
            horizon: 1,
            seed: 7,
            state_noise: 0.03,
            condition_noise: 0.01,
            wording_sensitivity: 0.02,
            val_fraction: 0.15,
            test_fraction: 0.15,
            break_expert: true,
        }
    }
}

/// Chunk shapes of the carriers the project targets: name -> (H, D).
pub fn named_shape(name: &str) -> Option<(usize, usize)> {
    match name {
        "step" => Some((1, 7)),
        "pi05" => Some((10, 7)),
        "oft" => Some((8, 7)),
        "pi0" => Some((50, 7)),
        _ => None,
    }
}
pub const SHAPES: &str = "step (1x7), pi05 (10x7), oft (8x7), pi0 (50x7)";

/// A synthetic set with its chunk shape named (`bas records synth`, the demo).
#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct SynthOptions {
    /// Scene states, one record each.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 400))]
    pub states: usize,
    /// step (1x7), pi05 (10x7), oft (8x7), pi0 (50x7)
    #[cfg_attr(feature = "cli", arg(long, default_value = "step"))]
    pub shape: String,
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 7))]
    pub seed: u64,
    /// Leave out break_expert_action.
    #[cfg_attr(feature = "cli", arg(long))]
    pub no_break_expert: bool,
}

impl SynthOptions {
    /// The checked configuration (the shape known, the size buildable).
    pub fn config(&self) -> Result<SynthConfig, crate::CoreError> {
        let (horizon, _) = named_shape(&self.shape).ok_or_else(|| {
            crate::CoreError::Config(format!(
                "unknown shape `{}`, expected one of: {SHAPES}",
                self.shape
            ))
        })?;
        let cfg = SynthConfig {
            states: self.states,
            horizon,
            seed: self.seed,
            break_expert: !self.no_break_expert,
            ..SynthConfig::default()
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

const DIM: usize = 7;
const GAIN: f64 = 6.0;
const STEP: f64 = 0.02;

fn expert_chunk(ee: [f64; 3], target: [f64; 3], horizon: usize) -> Vec<f64> {
    let mut p = ee;
    let mut out = Vec::with_capacity(horizon * DIM);
    for _ in 0..horizon {
        let d: Vec<f64> = (0..3).map(|k| (GAIN * (target[k] - p[k])).clamp(-1.0, 1.0)).collect();
        let dist = (0..3).map(|k| (target[k] - p[k]).powi(2)).sum::<f64>().sqrt();
        out.extend_from_slice(&d);
        out.extend_from_slice(&[0.0, 0.0, 0.0]);
        out.push(if dist < 0.02 { 1.0 } else { -1.0 });
        for k in 0..3 {
            p[k] += STEP * d[k];
        }
    }
    out
}

/// A deterministic direction per instruction string: how the carrier reacts to wording.
fn wording_offset(text: &str, len: usize) -> Vec<f64> {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(h);
    (0..len).map(|_| rng.random_range(-1.0..1.0)).collect()
}

pub fn generate(cfg: &SynthConfig) -> Vec<TripletRecord> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    let h = cfg.horizon.max(1);
    let len = h * DIM;
    let normal = move |rng: &mut rand_chacha::ChaCha8Rng| -> f64 {
        let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
        let u2: f64 = rng.random();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    };
    let mut out = Vec::with_capacity(cfg.states);
    for s in 0..cfg.states {
        let (clean_obj, break_obj) = CASES[s % CASES.len()];
        let pos = |rng: &mut rand_chacha::ChaCha8Rng| {
            [rng.random_range(-0.25..0.25), rng.random_range(-0.25..0.25), 0.05]
        };
        let positions: Vec<[f64; 3]> = OBJECTS.iter().map(|_| pos(&mut rng)).collect();
        let at = |name: &str| positions[OBJECTS.iter().position(|o| *o == name).unwrap_or(0)];
        let ee =
            [rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1), rng.random_range(0.15..0.3)];
        let expert = expert_chunk(ee, at(clean_obj), h);
        let break_expert = expert_chunk(ee, at(break_obj), h);
        let clean_i = CLEAN.replace("{}", clean_obj);
        let control_i = CONTROLS[rng.random_range(0..CONTROLS.len())].replace("{}", clean_obj);
        let break_i = if rng.random_bool(0.5) {
            CLEAN
        } else {
            CONTROLS[rng.random_range(0..CONTROLS.len())]
        }
        .replace("{}", break_obj);
        let state_err: Vec<f64> = (0..len).map(|_| cfg.state_noise * normal(&mut rng)).collect();
        let carrier = |text: &str, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<f64> {
            let w = wording_offset(text, len);
            (0..len)
                .map(|k| {
                    (expert[k]
                        + state_err[k]
                        + cfg.condition_noise * normal(rng)
                        + cfg.wording_sensitivity * w[k])
                        .clamp(-1.0, 1.0)
                })
                .collect()
        };
        let clean_base_action = carrier(&clean_i, &mut rng);
        let control_base_action = carrier(&control_i, &mut rng);
        let break_base_action = carrier(&break_i, &mut rng);
        let u: f64 = rng.random();
        let split = if u < cfg.test_fraction {
            Split::Test
        } else if u < cfg.test_fraction + cfg.val_fraction {
            Split::Val
        } else {
            Split::Train
        };
        out.push(TripletRecord {
            record_id: Some(format!("synth-{s}")),
            case_id: format!("{}_to_{}", clean_obj.replace(' ', "_"), break_obj.replace(' ', "_")),
            family: "target_object".into(),
            split,
            source_state_id: Some(format!("state-{s}")),
            clean_instruction: clean_i,
            control_instruction: control_i,
            break_instruction: break_i,
            clean_base_action,
            control_base_action,
            break_base_action,
            expert_action: expert,
            break_expert_action: cfg.break_expert.then_some(break_expert),
            action_space: Some("libero_env".into()),
            action_normalization: Some("none".into()),
            extra: Default::default(),
        });
    }
    // Both splits the reference requires, whatever the draw gave.
    for (i, need) in [(0usize, Split::Train), (1, Split::Val)] {
        if !out.iter().any(|r| r.split == need)
            && let Some(r) = out.get_mut(i)
        {
            r.split = need;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_that_cannot_be_built_are_refused_before_allocating() {
        for states in [usize::MAX, 1_000_000_000] {
            let e = SynthConfig { states, horizon: 10, ..Default::default() }
                .validate()
                .unwrap_err()
                .to_string();
            assert!(e.contains(&format!("--states {states}")) && e.contains("action rows"), "{e}");
        }
        assert!(
            SynthConfig { states: 1, ..Default::default() }
                .validate()
                .unwrap_err()
                .to_string()
                .contains("at least 2")
        );
        SynthConfig { states: 1_000_000, horizon: 10, ..Default::default() }.validate().unwrap();
    }

    #[test]
    fn records_are_valid_seeded_and_stale() {
        let cfg = SynthConfig { states: 40, horizon: 10, ..Default::default() };
        let recs = generate(&cfg);
        assert_eq!(crate::records::validate(&recs).unwrap(), 70);
        assert_eq!(recs, generate(&cfg));
        assert_ne!(recs, generate(&SynthConfig { seed: 8, ..cfg.clone() }));
        // Stale: the break base action is about as close to clean as the control one is,
        // while the break expert is far.
        let l2 = |a: &[f64], b: &[f64]| {
            a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt()
        };
        let mean =
            |f: &dyn Fn(&TripletRecord) -> f64| recs.iter().map(f).sum::<f64>() / recs.len() as f64;
        let brk = mean(&|r| l2(&r.break_base_action, &r.clean_base_action));
        let ctl = mean(&|r| l2(&r.control_base_action, &r.clean_base_action));
        let want = mean(&|r| l2(r.break_expert_action.as_ref().unwrap(), &r.expert_action));
        assert!(
            brk < 2.0 * ctl && want > 5.0 * brk,
            "break {brk}, control {ctl}, expert gap {want}"
        );
        assert!(recs.iter().all(|r| r.expert_action.iter().all(|v| (-1.0..=1.0).contains(v))));
    }
}
