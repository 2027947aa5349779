//! The deployment `Calibrator`: core (r_theta) and the preserving gate composed into the modes of
//! the paper's Algorithm 1, with input validation and a per-chunk trace.
//!
//! Algorithm 1, per chunk:  a0 = carrier(o, x)
//!   anchor = a0                          (frozen, pres)
//!   anchor = a0 + lambda r(a0, z(x))     (core, full)          Eq. 1
//!   anchor = a0 + Q (a_br - a0), Q a random rotation per episode (random, a control)
//!   anchor = a per-row random direction of a_br's row norms (random_per_row, the earlier control)
//!   pres/full: gaps from (v_mid, v~_mid), (v_late, v~_late), (a0, a_sty); tau (Eq. 6-7);
//!              out = (1 - alpha tau) anchor + alpha tau a_sty   (Eq. 8-9)
//!   otherwise: out = anchor

use crate::error::{GateError, Result, check_finite};
use crate::gate::{Gaps, GateConfig, GateFactors, action_gap, factors, feature_gap, fuse_into};
use bas_core::checkpoint::Checkpoint;
use bas_core::features::CachedEncoder;
use bas_core::random_residual::{randomize, rotate};
use bas_core::{ActionChunk, ChunkView, InstructionFeatures};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use std::time::Instant;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// a0 unchanged.
    Frozen,
    /// The breaking-centered core a_br (the default).
    Core,
    /// Control: the core's residual turned by a random rotation of the continuous dims, one per
    /// episode (same norm, time course and gripper share, random direction).
    Random,
    /// The earlier control: per row a fresh random direction of the core's row norm, the gripper
    /// kept from a0.
    RandomPerRow,
    /// Preserving: weak fusion of a0 with the probe action.
    Pres,
    /// Full composition: weak fusion of a_br with the probe action (ablation).
    Full,
}

pub const MODES: [Mode; 6] =
    [Mode::Frozen, Mode::Core, Mode::Random, Mode::RandomPerRow, Mode::Pres, Mode::Full];

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Frozen => "frozen",
            Mode::Core => "core",
            Mode::Random => "random",
            Mode::RandomPerRow => "random_per_row",
            Mode::Pres => "pres",
            Mode::Full => "full",
        }
    }
    fn uses_core(self) -> bool {
        matches!(self, Mode::Core | Mode::Full | Mode::Random | Mode::RandomPerRow)
    }
    fn uses_gate(self) -> bool {
        matches!(self, Mode::Pres | Mode::Full)
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Mode {
    type Err = GateError;
    fn from_str(s: &str) -> Result<Self> {
        MODES.into_iter().find(|m| m.as_str() == s).ok_or_else(|| GateError::UnknownMode(s.into()))
    }
}

/// The instruction: text (encoded with the checkpoint's encoder, cached) or features the
/// carrier computed itself (they must come from the checkpoint's encoder).
#[derive(Clone, Copy, Debug)]
pub enum Instruction<'a> {
    Text(&'a str),
    Features(&'a [f32]),
}

/// The carrier's frozen features of the original and the probe view.
#[derive(Clone, Copy, Debug)]
pub struct VisualFeatures<'a> {
    pub mid: &'a [f32],
    pub late: &'a [f32],
    pub probe_mid: &'a [f32],
    pub probe_late: &'a [f32],
}

impl<'a> VisualFeatures<'a> {
    /// The four feature vectors in this order: mid, late, probe mid, probe late.
    pub fn of(v: &'a [Vec<f32>; 4]) -> Self {
        Self { mid: &v[0], late: &v[1], probe_mid: &v[2], probe_late: &v[3] }
    }
}

#[derive(Clone, Copy, Debug)]
pub struct Request<'a> {
    pub mode: Mode,
    /// Environment step at the start of this chunk.
    pub step: u64,
    /// Index of this chunk in the episode.
    pub chunk_index: u64,
    /// The episode's seed (0: none given): the random-residual control draws new directions per
    /// episode from it, so episodes are independent draws.
    pub episode_seed: u64,
    pub base: ChunkView<'a>,
    pub instruction: Option<Instruction<'a>>,
    /// a_sty: the carrier's action on the probe view (pres, full).
    pub probe_action: Option<ChunkView<'a>>,
    pub visual: Option<VisualFeatures<'a>>,
}

impl<'a> Request<'a> {
    pub fn core(base: impl Into<ChunkView<'a>>, instruction: &'a str) -> Self {
        Self {
            mode: Mode::Core,
            step: 0,
            chunk_index: 0,
            episode_seed: 0,
            base: base.into(),
            instruction: Some(Instruction::Text(instruction)),
            probe_action: None,
            visual: None,
        }
    }
}

/// Timings in ms under the reference's keys; the carrier-side ones (base, probe, ...) are filled
/// by whoever measured them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub base: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub backend_setup: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub probe_prepare: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub probe: Option<f64>,
    pub calibration: f64,
    pub gate_fusion: f64,
    pub end_to_end: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trace {
    pub mode: Mode,
    pub step: u64,
    pub chunk_index: u64,
    #[serde(default)]
    pub episode_seed: u64,
    pub probe_used: bool,
    /// alpha * tau actually applied (0 when the gate is not used).
    pub fusion_weight: f32,
    pub tau: f32,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub factors: Option<GateFactors>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gaps: Option<Gaps>,
    /// ||anchor - a0|| over the whole chunk (the residual the core applied).
    pub residual_norm: f32,
    pub residual_scale: f32,
    /// The instruction's features z(x) are all zero: no word of it is in the encoder's
    /// vocabulary (whitespace, an unknown word, another script under bow), so the core treats it
    /// as no instruction at all. Worth a warning to whoever sends it.
    #[serde(default)]
    pub instruction_unknown: bool,
    pub timing_ms: Timing,
}

#[derive(Debug)]
pub struct CalibrateResult {
    pub action: ActionChunk,
    pub trace: Trace,
}

/// The core's part: a checkpoint with its (cached) encoder.
pub struct Core {
    pub checkpoint: Checkpoint,
    pub encoder: CachedEncoder,
}

pub struct Calibrator {
    core: Option<Core>,
    gate: GateConfig,
    residual_scale: f32,
    /// Seed of the random-residual control's directions (mixed with the chunk index).
    random_seed: u64,
}

impl Calibrator {
    pub fn new(
        checkpoint: Checkpoint,
        minilm_dir: Option<&std::path::Path>,
        gate: GateConfig,
    ) -> Result<Self> {
        gate.validate()?;
        let encoder = CachedEncoder::new(checkpoint.encoder(minilm_dir)?);
        Ok(Self {
            core: Some(Core { checkpoint, encoder }),
            gate,
            residual_scale: 1.0,
            random_seed: 0,
        })
    }

    /// Preserving-only (frozen and pres modes), no trained core.
    pub fn preserving_only(gate: GateConfig) -> Result<Self> {
        gate.validate()?;
        Ok(Self { core: None, gate, residual_scale: 1.0, random_seed: 0 })
    }

    pub fn with_residual_scale(mut self, lambda: f32) -> Result<Self> {
        if !(lambda.is_finite() && lambda >= 0.0) {
            return Err(GateError::Config(format!(
                "residual_scale {lambda}: expected a finite number >= 0"
            )));
        }
        self.residual_scale = lambda;
        Ok(self)
    }

    pub fn with_random_seed(mut self, seed: u64) -> Self {
        self.random_seed = seed;
        self
    }

    pub fn core(&self) -> Option<&Core> {
        self.core.as_ref()
    }
    pub fn gate_config(&self) -> &GateConfig {
        &self.gate
    }

    /// z(x): the cached encoding of the text, or the carrier's own features checked against the
    /// checkpoint (borrowed, so a request read in place is not copied).
    fn features<'z>(
        &self,
        core: &Core,
        instruction: Option<Instruction<'z>>,
        cached: &'z mut Option<InstructionFeatures>,
    ) -> Result<&'z [f32]> {
        match instruction {
            None => Err(GateError::MissingInput {
                mode: "core",
                what: "an instruction (text or features)",
            }),
            Some(Instruction::Text(t)) if t.trim().is_empty() => Err(GateError::MissingInput {
                mode: "core",
                what: "an instruction (text or features); a text of only whitespace is none",
            }),
            Some(Instruction::Text(t)) => Ok(cached.insert(core.encoder.features(t)?)),
            Some(Instruction::Features(z)) => {
                let want = core.checkpoint.calibrator.feature_dim();
                if z.len() != want {
                    return Err(GateError::Shape {
                        what: format!(
                            "instruction features (encoder {})",
                            core.checkpoint.meta.encoder.id()
                        ),
                        expected: format!("{want} dims"),
                        got: format!("{} dims", z.len()),
                    });
                }
                check_finite("instruction features", z)?;
                Ok(z)
            }
        }
    }

    pub fn calibrate(&self, req: &Request<'_>) -> Result<CalibrateResult> {
        let mut out = vec![0f32; req.base.as_slice().len()];
        let trace = self.calibrate_into(req, &mut out)?;
        let action = ActionChunk::new(req.base.horizon(), req.base.dim(), out)?;
        Ok(CalibrateResult { action, trace })
    }

    /// Algorithm 1 for one chunk, the action written into `out` (H x D slots, row-major): what
    /// `bas serve` calls with its response's shared memory. In the core and gate modes nothing
    /// is allocated once the thread has served a chunk of this size and the instruction is cached
    /// (or given as features).
    pub fn calibrate_into(&self, req: &Request<'_>, out: &mut [f32]) -> Result<Trace> {
        let t0 = Instant::now();
        let base = req.base;
        let mode = req.mode;
        if out.len() != base.as_slice().len() {
            return Err(GateError::Shape {
                what: "output slots".into(),
                expected: format!(
                    "{} (the base chunk's {} x {})",
                    base.as_slice().len(),
                    base.horizon(),
                    base.dim()
                ),
                got: out.len().to_string(),
            });
        }
        let mut instruction_unknown = false;
        if mode.uses_core() {
            let core = self.core.as_ref().ok_or(GateError::MissingInput {
                mode: mode.as_str(),
                what: "a trained checkpoint (this calibrator is preserving-only)",
            })?;
            let mut cached = None;
            let z = self.features(core, req.instruction, &mut cached)?;
            instruction_unknown = z.iter().all(|&v| v == 0.0);
            let residual = &core.checkpoint.calibrator;
            residual.check_chunk(base)?;
            residual.calibrate_into(base.as_slice(), z, self.residual_scale, out)?; // a_br, Eq. 1
            let episode = self.random_seed ^ req.episode_seed.wrapping_mul(0xd1b5_4a32_d192_ed03);
            let random = match mode {
                // One rotation for the whole episode.
                Mode::Random => Some(rotate(
                    base,
                    ChunkView::new(base.horizon(), base.dim(), out)?,
                    -1.0,
                    1.0,
                    episode,
                )),
                Mode::RandomPerRow => {
                    let seed =
                        episode ^ req.chunk_index.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ req.step;
                    Some(randomize(
                        base,
                        ChunkView::new(base.horizon(), base.dim(), out)?,
                        -1.0,
                        1.0,
                        seed,
                    ))
                }
                _ => None,
            };
            if let Some(random) = random {
                out.copy_from_slice(random.as_slice());
            }
        } else {
            out.copy_from_slice(base.as_slice());
        }
        // `out` holds the anchor now.
        let t1 = Instant::now();
        let residual_norm =
            out.iter().zip(base.as_slice()).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt();

        let mut trace = Trace {
            mode,
            step: req.step,
            chunk_index: req.chunk_index,
            episode_seed: req.episode_seed,
            probe_used: false,
            fusion_weight: 0.0,
            tau: 0.0,
            factors: None,
            gaps: None,
            residual_norm,
            residual_scale: self.residual_scale,
            instruction_unknown,
            timing_ms: Timing::default(),
        };
        if mode.uses_gate() {
            let probe = req.probe_action.ok_or(GateError::MissingInput {
                mode: mode.as_str(),
                what: "probe_action (the carrier's action on the probe view)",
            })?;
            let vis = req.visual.ok_or(GateError::MissingInput {
                mode: mode.as_str(),
                what: "visual features (mid and late, original and probe view)",
            })?;
            if (probe.horizon(), probe.dim()) != (base.horizon(), base.dim()) {
                return Err(GateError::Shape {
                    what: "probe_action".into(),
                    expected: format!(
                        "{} x {} (the base chunk's shape)",
                        base.horizon(),
                        base.dim()
                    ),
                    got: format!("{} x {}", probe.horizon(), probe.dim()),
                });
            }
            let norm = self.gate.normalize_features;
            let gaps = Gaps {
                visual: feature_gap("mid-level visual features", vis.mid, vis.probe_mid, norm)?,
                semantic: feature_gap("late visual features", vis.late, vis.probe_late, norm)?,
                action: action_gap(base.as_slice(), probe.as_slice(), base.dim()),
            };
            let f = factors(&self.gate, req.step, req.chunk_index, &gaps);
            let tau = f.gate();
            fuse_into(out, probe.as_slice(), self.gate.alpha, tau);
            trace.probe_used = true;
            trace.tau = tau;
            trace.fusion_weight = self.gate.alpha * tau;
            trace.factors = Some(f);
            trace.gaps = Some(gaps);
        }
        let t2 = Instant::now();
        trace.timing_ms.calibration = (t1 - t0).as_secs_f64() * 1e3;
        trace.timing_ms.gate_fusion = (t2 - t1).as_secs_f64() * 1e3;
        trace.timing_ms.end_to_end = (t2 - t0).as_secs_f64() * 1e3;
        Ok(trace)
    }
}
