//! Closed-loop rollouts of a policy (the learned carrier or a policy server, `bas_carrier::Policy`)
//! whose chunks go through a calibration backend (the service, or the calibrator in process) in
//! one of the paper's modes.

use bas_carrier::demos::task_ids;
use bas_carrier::policy::{ActError, Observation, Policy, PolicyChunk};
use bas_carrier::{ACTION_DIM, CarrierError};
use bas_core::action::ActionChunk;
use bas_gate::{
    BoxError, Calibrate, GateError, Instruction, Mode, ProbeMask, ProbeView, Request,
    VisualFeatures,
};
use bas_render::RenderError;
use bas_sim::SimError;
use bas_sim::episode::{Controller, Episode, Outcome};
use bas_sim::expert::Expert;
use bas_sim::intervention::Condition;
use bas_sim::task::Task;
use bas_sim::view::{CameraName, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::time::Instant;

/// Why a demo, an episode or a worker's setup could not run; each variant keeps its source.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Render(#[from] RenderError),
    #[error(transparent)]
    Carrier(#[from] CarrierError),
    #[error(transparent)]
    Policy(#[from] ActError),
    #[error(transparent)]
    Core(#[from] bas_core::CoreError),
    #[error(transparent)]
    Gate(#[from] GateError),
    #[error("mode {0} needs a calibration backend (the service or the calibrator in process)")]
    NoBackend(Mode),
    /// The backend (service client or in-process calibrator) refused or failed a call.
    #[error("{what} at step {step}: {source}")]
    Backend {
        what: &'static str,
        step: usize,
        #[source]
        source: BoxError,
    },
    /// A worker's own state (its calibration backends) could not be set up.
    #[error("setting up a worker: {0}")]
    Setup(#[source] BoxError),
    #[error("{failed} of {total} episodes failed to run (see the warnings)")]
    EpisodesFailed { failed: usize, total: usize },
}

/// Where a rollout's chunks are calibrated (the in-process `Calibrator` or a `bas serve` client),
/// and which probe view it asks for in the preserving modes.
pub struct Backend<'a> {
    pub calibrate: &'a mut dyn Calibrate,
    pub probe: ProbeView,
    /// pres only: execute the probe chunk exactly where its first row is closer to the expert's
    /// (`Arm::oracle_gate`); the backend still computes the gate, whose gaps are recorded.
    pub oracle_gate: bool,
}

/// How the probe's task mask is made; the mask-corruption study degrades the ground truth.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskSource {
    /// The arm and the objects the instruction names, from the renderer's id mask.
    GroundTruth,
    /// A seeded subset of the ground truth's pixels with this IoU against it.
    Iou(f32),
    /// The ground truth without the target object (the first object the goal names).
    MissedTarget,
    /// As many pixels as the ground truth, anywhere (seeded).
    Random,
    /// No mask: the whole frame is canonicalised.
    None,
}

#[derive(Debug, thiserror::Error)]
#[error("mask `{0}`: expected ground-truth, iou:X with 0 < X <= 1, missed-target, random or none")]
pub struct UnknownMask(pub String);

impl std::str::FromStr for MaskSource {
    type Err = UnknownMask;
    /// `ground-truth`, `iou:X` (0 < X <= 1), `missed-target`, `random`, `none`.
    fn from_str(s: &str) -> Result<Self, UnknownMask> {
        Ok(match s {
            "ground-truth" => MaskSource::GroundTruth,
            "missed-target" => MaskSource::MissedTarget,
            "random" => MaskSource::Random,
            "none" => MaskSource::None,
            _ => match s.strip_prefix("iou:").map(str::parse::<f32>) {
                Some(Ok(x)) if x > 0.0 && x <= 1.0 => MaskSource::Iou(x),
                _ => return Err(UnknownMask(s.to_string())),
            },
        })
    }
}

impl MaskSource {
    /// The keep-mask (1 = task pixel) of a frame's id image, or None for mask-free probes.
    fn keep(
        self,
        ids: &[u32],
        task_ids: &[u32],
        target: Option<u32>,
        seed: u64,
    ) -> Option<Vec<u8>> {
        let truth = |skip: Option<u32>| {
            ids.iter()
                .map(|id| u8::from(task_ids.contains(id) && Some(*id) != skip))
                .collect::<Vec<u8>>()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        match self {
            MaskSource::None => None,
            MaskSource::GroundTruth => Some(truth(None)),
            MaskSource::MissedTarget => Some(truth(target)),
            // A subset S of the truth T has IoU |S| / |T|: keep each pixel with probability X.
            MaskSource::Iou(x) => Some(
                truth(None)
                    .into_iter()
                    .map(|k| u8::from(k == 1 && rng.random::<f32>() < x))
                    .collect(),
            ),
            MaskSource::Random => {
                let n = truth(None).iter().filter(|&&k| k == 1).count();
                let mut m = vec![0u8; ids.len()];
                for i in rand::seq::index::sample(&mut rng, ids.len(), n) {
                    m[i] = 1;
                }
                Some(m)
            }
        }
    }
}

/// What one carrier episode did (a campaign stores it as is, one JSON line per episode).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct EpisodeResult {
    pub outcome: Outcome,
    /// The scene seed, also sent with every calibration request as the episode seed (the
    /// random-residual control draws its directions from it).
    #[serde(default)]
    pub episode_seed: u64,
    pub steps: usize,
    pub timed_out: bool,
    pub chunks: usize,
    /// The first calibrated chunk and the first executed actions (row-major), for the
    /// action-space diagnostics across conditions of the same seed.
    pub first_chunk: Vec<f32>,
    pub prefix: Vec<f32>,
    /// Per chunk: the gate value tau (pres/full), the residual norm, the calibration round trip.
    pub tau: Vec<f32>,
    pub residual_norm: Vec<f32>,
    pub latency_us: Vec<f64>,
    /// pres/full, per chunk: was the probe action's first row strictly closer than a0's to the
    /// reference (the instruction's expert at that state)?
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub probe_closer: Vec<bool>,
    /// pres/full, per chunk: the gate's evidence, the gaps (visual, semantic, action) between the
    /// original and probe views' features and actions (Eq. 7), to fit its kappas to a carrier.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gaps: Vec<[f32; 3]>,
    /// The TCP position (m) with its step at every query and at the episode's end: whether a
    /// timed-out arm still moved (`campaign::ended_still`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tcp_track: Vec<(usize, [f32; 3])>,
    /// The CAN path's driver-side figures (`--arm-path can`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub can: Option<crate::can_path::CanStats>,
}

/// Executed actions kept for the prefix diagnostic.
pub const PREFIX_STEPS: usize = 16;

impl EpisodeResult {
    pub(crate) fn new(episode_seed: u64) -> Self {
        Self {
            outcome: Outcome::OtherOrTimeout,
            episode_seed,
            steps: 0,
            timed_out: false,
            chunks: 0,
            first_chunk: Vec::new(),
            prefix: Vec::new(),
            tau: Vec::new(),
            residual_norm: Vec::new(),
            latency_us: Vec::new(),
            probe_closer: Vec::new(),
            gaps: Vec::new(),
            tcp_track: Vec::new(),
            can: None,
        }
    }

    /// An executed row, kept while the prefix diagnostic wants it.
    pub(crate) fn executed(&mut self, row: &[f32; 7]) {
        if self.prefix.len() < PREFIX_STEPS * ACTION_DIM {
            self.prefix.extend_from_slice(row);
        }
    }

    /// Where the TCP is at `step` (LIBERO's state starts with the TCP position), to 0.1 mm: the
    /// stall test needs centimetres, and a campaign's rows stay small enough to commit.
    pub(crate) fn track(&mut self, step: usize, state: &[f32; 8]) {
        let mm = |v: f32| (v * 1e4).round() / 1e4;
        self.tcp_track.push((step, [mm(state[0]), mm(state[1]), mm(state[2])]));
    }

    pub(crate) fn finish(mut self, ep: &Episode) -> Self {
        let end = ep.observation();
        if self.tcp_track.last().is_none_or(|(s, _)| *s != end.step) {
            self.track(end.step, &end.state);
        }
        self.outcome = ep.outcome();
        self.steps = ep.steps;
        self.timed_out = self.outcome == Outcome::OtherOrTimeout && ep.steps >= ep.task.max_steps;
        self
    }
}

/// What turns an observation into the chunk to execute, on either arm path: the policy queried
/// on the agent view (and in pres/full on the probe view) with the episode's instruction, then
/// calibrated in `mode` by the backend.
pub(crate) struct ChunkSource<'a, 'b> {
    policy: &'a dyn Policy,
    mode: Mode,
    backend: Option<Backend<'b>>,
    mask: MaskSource,
    seed: u64,
    instruction: String,
    keep_ids: Vec<u32>,
    target_id: Option<u32>,
    /// A shadow expert for the instruction's goal gives the reference action of the gate
    /// diagnostics: where a correct policy would go from here.
    reference: Expert,
}

impl<'a, 'b> ChunkSource<'a, 'b> {
    pub(crate) fn new(
        ep: &Episode,
        policy: &'a dyn Policy,
        mode: Mode,
        backend: Option<Backend<'b>>,
        mask: MaskSource,
    ) -> Result<Self, RolloutError> {
        if mode != Mode::Frozen && backend.is_none() {
            return Err(RolloutError::NoBackend(mode));
        }
        let instruction = ep.instruction().to_string();
        let keep_ids = task_ids(ep);
        let target_id = keep_ids.get(1).copied();
        Ok(Self {
            policy,
            mode,
            backend,
            mask,
            seed: ep.seed,
            instruction,
            keep_ids,
            target_id,
            reference: Expert::new(&ep.applied.goal.clone()),
        })
    }

    /// The reference action at `ep`, where the mode's diagnostics need it (pres, full).
    pub(crate) fn reference_action(&mut self, ep: &Episode) -> Option<[f32; 7]> {
        self.uses_probe().then(|| self.reference.act(ep))
    }

    pub(crate) fn mode(&self) -> Mode {
        self.mode
    }

    fn uses_probe(&self) -> bool {
        matches!(self.mode, Mode::Pres | Mode::Full)
    }

    /// The policy's shape (what to render, how many rows to execute).
    pub(crate) fn shape(&self) -> bas_carrier::policy::PolicyShape {
        self.policy.shape()
    }

    /// The calibrated chunk (row-major, H x 7) for `frame` (and the wrist view where the policy
    /// reads it) and `state` at `step`, its diagnostics recorded in `r`.
    pub(crate) fn next(
        &mut self,
        frame: &bas_render::Frame,
        wrist: Option<&[u8]>,
        state: &[f32; 8],
        step: usize,
        reference: Option<[f32; 7]>,
        r: &mut EpisodeResult,
    ) -> Result<Vec<f32>, RolloutError> {
        let backend_error =
            |what: &'static str, source: BoxError| RolloutError::Backend { what, step, source };
        r.track(step, state);
        let shape = self.policy.shape();
        let ask = |rgb: &[u8]| {
            let obs = Observation { rgb, wrist, state, instruction: &self.instruction };
            self.policy.act(&obs)
        };
        let base: PolicyChunk = ask(&frame.rgb)?;
        let base_chunk = ActionChunk::new(shape.horizon, ACTION_DIM, base.actions.clone())?;
        let probe = if self.uses_probe() {
            let keep = self.mask.keep(
                &frame.mask,
                &self.keep_ids,
                self.target_id,
                self.seed ^ step as u64,
            );
            let b = self.backend.as_mut().expect("checked in new");
            let keep = keep.as_deref().map_or(ProbeMask::None, ProbeMask::Binary);
            let img = b
                .calibrate
                .probe(&frame.rgb, shape.image, shape.image, keep, b.probe)
                .map_err(|e| backend_error("probing the view", e))?;
            let out = ask(&img)?;
            let chunk = ActionChunk::new(shape.horizon, ACTION_DIM, out.actions.clone())?;
            Some((out, chunk))
        } else {
            None
        };
        let req = Request {
            mode: self.mode,
            step: step as u64,
            chunk_index: r.chunks as u64,
            episode_seed: self.seed,
            base: base_chunk.view(),
            instruction: Some(Instruction::Text(&self.instruction)),
            probe_action: probe.as_ref().map(|(_, c)| c.view()),
            visual: probe.as_ref().and_then(|(p, _)| match (&base.features, &p.features) {
                (Some((mid, late)), Some((probe_mid, probe_late))) => {
                    Some(VisualFeatures { mid, late, probe_mid, probe_late })
                }
                _ => None,
            }),
        };
        let mut closer = None;
        if let (Some((p, _)), Some(want)) = (&probe, reference) {
            let d = |row: &[f32]| row.iter().zip(want).map(|(a, b)| (a - b) * (a - b)).sum::<f32>();
            closer = Some(d(&p.actions[..ACTION_DIM]) < d(&base.actions[..ACTION_DIM]));
            r.probe_closer.extend(closer);
        }
        let (action, tau, residual_norm) = match self.backend.as_mut() {
            Some(b) if self.mode != Mode::Frozen => {
                let t = Instant::now();
                let c = b
                    .calibrate
                    .calibrate(&req)
                    .map_err(|e| backend_error("calibrating the chunk", e))?;
                // To 0.1 us, as the report shows it.
                r.latency_us.push((t.elapsed().as_secs_f64() * 1e7).round() / 10.0);
                if let Some(g) = c.trace.gaps {
                    r.gaps.push([g.visual, g.semantic, g.action]);
                }
                match (b.oracle_gate, closer, &probe) {
                    (true, Some(true), Some((p, _))) => (p.actions.clone(), 1.0, 0.0),
                    (true, _, _) => (base.actions.clone(), 0.0, 0.0),
                    _ => (c.action.into_vec(), c.trace.tau, c.trace.residual_norm),
                }
            }
            _ => (base.actions.clone(), 0.0, 0.0),
        };
        if r.chunks == 0 {
            r.first_chunk = action.clone();
        }
        r.tau.push(tau);
        r.residual_norm.push(residual_norm);
        r.chunks += 1;
        Ok(action)
    }
}

/// One closed-loop episode of the frozen carrier under `condition`, its chunks calibrated in
/// `mode`, the arm moved directly by the simulator's EE-delta controller. The carrier is queried
/// every `execute` steps on the agent view as the condition makes it look, with the episode's
/// instruction; in pres/full also on the probe view. Frozen needs no backend; every other mode
/// does.
pub fn carrier_episode(
    task: &Task,
    condition: Condition,
    seed: u64,
    policy: &dyn Policy,
    view: &mut View,
    mode: Mode,
    backend: Option<Backend<'_>>,
    mask: MaskSource,
) -> Result<EpisodeResult, RolloutError> {
    let (mut ep, mut obs) = Episode::reset(task, condition, seed)?;
    let mut source = ChunkSource::new(&ep, policy, mode, backend, mask)?;
    let shape = policy.shape();
    let mut r = EpisodeResult::new(seed);
    while !ep.done {
        let frame = view.render(&ep, CameraName::Agent)?;
        let wrist = match shape.wrist {
            true => Some(view.render(&ep, CameraName::Wrist)?.rgb),
            false => None,
        };
        let reference = source.reference_action(&ep);
        let action =
            source.next(&frame, wrist.as_deref(), &obs.state, ep.steps, reference, &mut r)?;
        for row in action.chunks(ACTION_DIM).take(shape.execute) {
            let a: [f32; 7] = std::array::from_fn(|i| row[i]);
            r.executed(&a);
            obs = ep.step(&a, Controller::EeDelta)?.observation;
            if ep.done {
                break;
            }
        }
    }
    Ok(r.finish(&ep))
}

#[cfg(test)]
mod tests {
    use super::*;
    use bas_sim::physics::ARM_ID;

    #[test]
    fn degraded_masks_have_the_asked_overlap_and_refuse_bad_names() {
        // 1000 pixels: 400 of object 5 (the target), 200 of the arm, the rest background.
        let ids: Vec<u32> = (0..1000)
            .map(|i| {
                if i < 400 {
                    5
                } else if i < 600 {
                    ARM_ID
                } else {
                    0
                }
            })
            .collect();
        let task = [ARM_ID, 5];
        let count = |m: &[u8]| m.iter().filter(|&&k| k == 1).count();
        let truth = MaskSource::GroundTruth.keep(&ids, &task, Some(5), 1).unwrap();
        assert_eq!(count(&truth), 600);
        let half = MaskSource::Iou(0.5).keep(&ids, &task, Some(5), 1).unwrap();
        let inter = half.iter().zip(&truth).filter(|(a, b)| **a == 1 && **b == 1).count();
        assert_eq!(inter, count(&half), "a degraded mask is a subset of the truth");
        assert!(
            (count(&half) as f64 / 600.0 - 0.5).abs() < 0.08,
            "IoU {}",
            count(&half) as f64 / 600.0
        );
        let missed = MaskSource::MissedTarget.keep(&ids, &task, Some(5), 1).unwrap();
        assert_eq!(count(&missed), 200);
        assert!(missed[..400].iter().all(|&k| k == 0));
        let random = MaskSource::Random.keep(&ids, &task, Some(5), 1).unwrap();
        assert_eq!(count(&random), 600);
        assert!(
            random.iter().zip(&truth).filter(|(a, b)| **a == 1 && **b == 0).count() > 100,
            "random pixels fall outside the truth too"
        );
        assert!(MaskSource::None.keep(&ids, &task, Some(5), 1).is_none());
        assert_eq!("iou:0.7".parse::<MaskSource>().unwrap(), MaskSource::Iou(0.7));
        for bad in ["iou:0", "iou:1.5", "iou:x", "nope"] {
            assert!(
                bad.parse::<MaskSource>()
                    .unwrap_err()
                    .to_string()
                    .contains("expected ground-truth"),
                "{bad}"
            );
        }
    }
}
