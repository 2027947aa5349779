//! Episodes driven by something other than a test loop: scripted-expert demos for behaviour
//! cloning, and closed-loop carrier rollouts whose chunks go through a calibration backend (the
//! service, or the calibrator in process) in one of the paper's modes.

use crate::carrier::{ACTION_DIM, Carrier, CarrierError, CarrierOutput};
use bas_core::action::ActionChunk;
use bas_gate::{
    BoxError, Calibrate, GateError, Instruction, Mode, Probe, ProbeMask, ProbeView, Request,
    VisualFeatures,
};
use bas_render::RenderError;
use bas_sim::SimError;
use bas_sim::episode::{Controller, Episode, Outcome};
use bas_sim::expert::Expert;
use bas_sim::intervention::Condition;
use bas_sim::physics::ARM_ID;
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
}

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
) -> Result<Demo, RolloutError> {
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
fn task_ids(ep: &Episode) -> Vec<u32> {
    let goal = ep.applied.goal.all.iter().flat_map(|p| p.objects());
    std::iter::once(ARM_ID).chain(goal.filter_map(|n| ep.scene.object(n)).map(|o| o.id)).collect()
}

/// DART: the executed action is the expert's plus Gaussian noise of `noise` on xyz.
fn perturb(a: [f32; 7], noise: f32, rng: &mut ChaCha8Rng) -> [f32; 7] {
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

/// Where a rollout's chunks are calibrated (the in-process `Calibrator` or a `bas serve` client),
/// and which probe view it asks for in the preserving modes.
pub struct Backend<'a> {
    pub calibrate: &'a mut dyn Calibrate,
    pub probe: ProbeView,
    /// pres only: execute the probe chunk exactly where its first row is closer to the expert's
    /// (`Treatment::oracle_gate`); the backend still computes the gate, whose gaps are recorded.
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

/// What turns an observation into the chunk to execute, on either arm path: the carrier queried
/// on the agent view (and in pres/full on the probe view) with the episode's instruction, then
/// calibrated in `mode` by the backend.
pub(crate) struct ChunkSource<'a, 'b> {
    carrier: &'a Carrier,
    mode: Mode,
    backend: Option<Backend<'b>>,
    mask: MaskSource,
    seed: u64,
    instruction: String,
    z: Vec<f32>,
    keep_ids: Vec<u32>,
    target_id: Option<u32>,
    /// A shadow expert for the instruction's goal gives the reference action of the gate
    /// diagnostics: where a correct policy would go from here.
    reference: Expert,
}

impl<'a, 'b> ChunkSource<'a, 'b> {
    pub(crate) fn new(
        ep: &Episode,
        carrier: &'a Carrier,
        mode: Mode,
        backend: Option<Backend<'b>>,
        mask: MaskSource,
    ) -> Result<Self, RolloutError> {
        if mode != Mode::Frozen && backend.is_none() {
            return Err(RolloutError::NoBackend(mode));
        }
        let instruction = ep.instruction().to_string();
        let z = carrier.instruction_features(&instruction)?;
        let keep_ids = task_ids(ep);
        let target_id = keep_ids.get(1).copied();
        Ok(Self {
            carrier,
            mode,
            backend,
            mask,
            seed: ep.seed,
            instruction,
            z,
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

    /// The calibrated chunk (row-major, H x 7) for `frame` and `state` at `step`, its
    /// diagnostics recorded in `r`.
    pub(crate) fn next(
        &mut self,
        frame: &bas_render::Frame,
        state: &[f32; 8],
        step: usize,
        reference: Option<[f32; 7]>,
        r: &mut EpisodeResult,
    ) -> Result<Vec<f32>, RolloutError> {
        let backend_error =
            |what: &'static str, source: BoxError| RolloutError::Backend { what, step, source };
        r.track(step, state);
        let cfg = &self.carrier.config;
        let base: CarrierOutput = self.carrier.act(&frame.rgb, state, &self.z)?;
        let base_chunk = ActionChunk::new(cfg.horizon, ACTION_DIM, base.chunk.clone())?;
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
                .probe(&frame.rgb, cfg.image, cfg.image, keep, b.probe)
                .map_err(|e| backend_error("probing the view", e))?;
            let out = self.carrier.act(&img, state, &self.z)?;
            let chunk = ActionChunk::new(cfg.horizon, ACTION_DIM, out.chunk.clone())?;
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
            visual: probe.as_ref().map(|(p, _)| VisualFeatures {
                mid: &base.mid,
                late: &base.late,
                probe_mid: &p.mid,
                probe_late: &p.late,
            }),
        };
        let mut closer = None;
        if let (Some((p, _)), Some(want)) = (&probe, reference) {
            let d = |row: &[f32]| row.iter().zip(want).map(|(a, b)| (a - b) * (a - b)).sum::<f32>();
            closer = Some(d(&p.chunk[..ACTION_DIM]) < d(&base.chunk[..ACTION_DIM]));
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
                    (true, Some(true), Some((p, _))) => (p.chunk.clone(), 1.0, 0.0),
                    (true, _, _) => (base.chunk.clone(), 0.0, 0.0),
                    _ => (c.action.into_vec(), c.trace.tau, c.trace.residual_norm),
                }
            }
            _ => (base.chunk.clone(), 0.0, 0.0),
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
    carrier: &Carrier,
    view: &mut View,
    mode: Mode,
    backend: Option<Backend<'_>>,
    mask: MaskSource,
) -> Result<EpisodeResult, RolloutError> {
    let (mut ep, mut obs) = Episode::reset(task, condition, seed)?;
    let mut source = ChunkSource::new(&ep, carrier, mode, backend, mask)?;
    let mut r = EpisodeResult::new(seed);
    while !ep.done {
        let frame = view.render(&ep, CameraName::Agent)?;
        let reference = source.reference_action(&ep);
        let action = source.next(&frame, &obs.state, ep.steps, reference, &mut r)?;
        for row in action.chunks(ACTION_DIM).take(carrier.config.execute) {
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

/// Runs `jobs` on `workers` threads, each with its own state from `init` (a renderer, a carrier,
/// a service client: none of them is shared). Results come back to the caller's thread in
/// completion order through `done`, which may stop the run by returning false (jobs already
/// running still report, at most two per worker).
///
/// Every worker is joined explicitly before this returns: an implicit scope join does not wait for
/// a thread's thread-local destructors (rust-lang/rust#116179), and Mesa's lavapipe still ran its
/// own on a worker while `exit` tore the process down, about once in 450 short campaigns
/// ("double free or corruption" after the report was printed).
pub fn run_parallel<J: Send + Sync, S, R: Send, E: Send>(
    jobs: &[J],
    workers: usize,
    init: impl Fn() -> Result<S, E> + Sync,
    work: impl Fn(&mut S, &J) -> R + Sync,
    mut done: impl FnMut(usize, R) -> bool,
) -> Result<(), E> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    // A rendezvous channel: a worker is at most one job ahead of the caller, so a stop is prompt.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Result<(usize, R), E>>(0);
    std::thread::scope(|s| {
        // No jobs, no workers: `init` may need what only a run with work sets up (servers).
        let handles: Vec<_> = (0..workers.max(1).min(jobs.len()))
            .map(|_| {
                let tx = tx.clone();
                let (next, stop, init, work) = (&next, &stop, &init, &work);
                s.spawn(move || {
                    let mut state = match init() {
                        Ok(st) => st,
                        Err(e) => {
                            let _ = tx.send(Err(e));
                            return;
                        }
                    };
                    while !stop.load(Ordering::Relaxed) {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(job) = jobs.get(i) else { break };
                        if tx.send(Ok((i, work(&mut state, job)))).is_err() {
                            break;
                        }
                    }
                })
            })
            .collect();
        drop(tx);
        let mut result = Ok(());
        for msg in rx.iter() {
            match msg {
                Ok((i, r)) => {
                    if !done(i, r) {
                        stop.store(true, Ordering::Relaxed);
                    }
                }
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    result = Err(e);
                    break;
                }
            }
        }
        // Unblock workers waiting to send (the receiver is gone), then wait for each to exit.
        drop(rx);
        for h in handles {
            if let Err(panic) = h.join() {
                std::panic::resume_unwind(panic);
            }
        }
        result
    })
}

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

/// The frozen carrier's chunk at one frame under each of `texts`.
fn carrier_chunks(
    carrier: &Carrier,
    rgb: &[u8],
    state: &[f32; 8],
    texts: &[&str],
) -> Result<Vec<Vec<f32>>, RolloutError> {
    texts
        .iter()
        .map(|t| Ok(carrier.act(rgb, state, &carrier.instruction_features(t)?)?.chunk))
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
/// noise on the executed xyz): every `stride` steps the frozen carrier is queried on the same
/// frame and state under the clean instruction, a control rewording and each break instruction.
/// The expert action is the clean expert's next H actions. The break expert action (the redirect
/// term's target) is set as `sampling.redirect` says. Records of a seed share a split.
pub fn collect_triplets(
    task: &Task,
    seed: u64,
    carrier: &Carrier,
    view: &mut View,
    sampling: TripletSampling,
    split: bas_core::records::Split,
) -> Result<Vec<bas_core::records::TripletRecord>, RolloutError> {
    use bas_core::records::TripletRecord;
    let TripletSampling { stride, noise, redirect } = sampling;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a11);
    let (mut ep, mut obs) = Episode::reset(task, Condition::Clean, seed)?;
    let mut expert = Expert::new(&task.goal);
    let h = carrier.config.horizon;
    let clean = task.instructions.clean.as_str();
    // (step, control text, [clean, control, break 0, break 1, ...], held target per break)
    type Pending = (usize, String, Vec<Vec<f32>>, Vec<[f32; 7]>);
    let mut pending: Vec<Pending> = Vec::new();
    let mut actions: Vec<[f32; 7]> = Vec::new();
    while !ep.done {
        if ep.steps % stride == 0 {
            let frame = view.render(&ep, CameraName::Agent)?;
            let control = drawn_control(task, &mut rng);
            let mut texts = vec![clean, control.as_str()];
            texts.extend(task.breaks.iter().map(|b| b.instruction.as_str()));
            let chunks = carrier_chunks(carrier, &frame.rgb, &obs.state, &texts)?;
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
                changed_rollout(task, k, seed, carrier, view, stride, noise)?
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
    carrier: &Carrier,
    view: &mut View,
    stride: usize,
    noise: f32,
) -> Result<Vec<ChangedState>, RolloutError> {
    let b = &task.breaks[k];
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a11 ^ ((k as u64 + 1) << 32));
    let (mut ep, mut obs) = Episode::reset(task, Condition::Break(Some(b.family)), seed)?;
    let mut expert = Expert::new(&ep.applied.goal.clone());
    let mut pending = Vec::new();
    let mut actions: Vec<[f32; 7]> = Vec::new();
    let mut grasped = false;
    while !ep.done {
        if !grasped && ep.steps % stride == 0 {
            let frame = view.render(&ep, CameraName::Agent)?;
            let control = drawn_control(task, &mut rng);
            let texts =
                [task.instructions.clean.as_str(), control.as_str(), b.instruction.as_str()];
            let chunks = carrier_chunks(carrier, &frame.rgb, &obs.state, &texts)?;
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
    let h = carrier.config.horizon;
    Ok(pending
        .into_iter()
        .map(|(step, control, chunks)| (step, control, chunks, chunk_from(&actions, step, h)))
        .collect())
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

    #[test]
    fn run_parallel_starts_no_worker_without_jobs() {
        let r = run_parallel(&[] as &[u64], 2, || Err::<(), _>("init ran"), |_, _| 0, |_, _| true);
        assert_eq!(r, Ok(()));
    }

    #[test]
    fn run_parallel_returns_every_result_once_and_stops_when_asked() {
        let jobs: Vec<u64> = (0..50).collect();
        let mut seen = [0; 50];
        run_parallel(
            &jobs,
            3,
            || Ok::<_, String>(0u64),
            |calls, j| {
                *calls += 1;
                j * j
            },
            |i, r| {
                assert_eq!(r, jobs[i] * jobs[i]);
                seen[i] += 1;
                true
            },
        )
        .unwrap();
        assert!(seen.iter().all(|&n| n == 1));
        let mut got = 0;
        run_parallel(
            &jobs,
            2,
            || Ok::<_, String>(()),
            |_, j| *j,
            |_, _| {
                got += 1;
                got < 5
            },
        )
        .unwrap();
        assert!((5..=9).contains(&got), "stopped after {got} (at most two more per worker)");
        let e = run_parallel(
            &jobs,
            2,
            || Err::<(), _>("no renderer".to_string()),
            |_, j| *j,
            |_, _| true,
        )
        .unwrap_err();
        assert_eq!(e, "no renderer");
    }
}
