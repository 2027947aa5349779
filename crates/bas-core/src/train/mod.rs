//! Training r_theta on triplet records: Adam, per-epoch shuffling, a seed that makes runs
//! repeatable, best-by-val selection (first minimum wins), per-epoch history of every term.

use crate::action::Layout;
use crate::diagnostics::{RecordMetrics, Summary};
use crate::error::{CoreError, Result};
use crate::features::{BowEncoder, CachedEncoder, InstructionEncoder};
use crate::mlp::MlpShape;
use crate::mlp::{Mlp, Real};
use crate::objective::{Batch, ObjectiveConfig, Preset, Terms, evaluate};
use crate::records::{RecordSet, Split, TripletRecord, to_f32};
use crate::residual::{DEFAULT_DELTA_SCALE, DEFAULT_HIDDEN, ResidualCalibrator};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

mod options;
pub use options::{EncoderChoice, EncoderKind, TrainOptions, train_to};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    #[serde(flatten)]
    pub objective: ObjectiveConfig,
    pub hidden_dim: usize,
    pub delta_scale: f64,
    pub lr: f64,
    pub epochs: usize,
    pub batch_size: usize,
    pub seed: u64,
    pub layout: Layout,
    /// Row width for per_step (D); `None` = the records' dimension (one action per record).
    pub action_dim: Option<usize>,
}

impl TrainConfig {
    pub fn preset(p: Preset) -> Self {
        Self {
            objective: ObjectiveConfig::preset(p),
            hidden_dim: DEFAULT_HIDDEN,
            delta_scale: f64::from(DEFAULT_DELTA_SCALE),
            lr: 2e-3,
            epochs: 60,
            batch_size: 64,
            seed: 7,
            layout: Layout::PerStep,
            action_dim: None,
        }
    }

    pub fn validate(&self) -> Result<()> {
        self.objective.validate()?;
        for (name, v) in [("lr", self.lr), ("delta_scale", self.delta_scale)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(CoreError::Config(format!(
                    "{name} = {v}: expected a finite number > 0"
                )));
            }
        }
        for (name, v) in [
            ("epochs", self.epochs),
            ("batch_size", self.batch_size),
            ("hidden_dim", self.hidden_dim),
        ] {
            if v == 0 {
                return Err(CoreError::Config(format!("{name} = 0: expected >= 1")));
            }
        }
        Ok(())
    }
}

/// Adam (Kingma & Ba 2015) with PyTorch's defaults: betas (0.9, 0.999), eps 1e-8, no decay.
pub struct Adam {
    lr: f64,
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl Adam {
    pub fn new(n: usize, lr: f64) -> Self {
        Self { lr, m: vec![0.0; n], v: vec![0.0; n], t: 0 }
    }

    pub fn step<T: Real>(&mut self, params: &mut [T], grad: &[T]) {
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
        self.t += 1;
        let (c1, c2) = (1.0 - b1.powi(self.t), 1.0 - b2.powi(self.t));
        for i in 0..params.len() {
            let g = num_traits::ToPrimitive::to_f64(&grad[i]).unwrap_or(0.0);
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g;
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g;
            let step = self.lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps);
            params[i] -= T::of(step);
        }
    }
}

/// Records turned into f32 arrays with their instruction features, ready for batches.
pub struct Prepared {
    pub len: usize,
    rows: Vec<PreparedRecord>,
}

struct PreparedRecord {
    id: String,
    case_id: String,
    clean: Vec<f32>,
    control: Vec<f32>,
    brk: Vec<f32>,
    expert: Vec<f32>,
    break_expert: Option<Vec<f32>>,
    z: [Arc<[f32]>; 3],
}

impl Prepared {
    pub fn new(records: &[&TripletRecord], encoder: &CachedEncoder) -> Result<Self> {
        let mut rows = Vec::with_capacity(records.len());
        for (i, r) in records.iter().enumerate() {
            rows.push(PreparedRecord {
                id: r.name(i),
                case_id: r.case_id.clone(),
                clean: to_f32(&r.clean_base_action),
                control: to_f32(&r.control_base_action),
                brk: to_f32(&r.break_base_action),
                expert: to_f32(&r.expert_action),
                break_expert: r.break_expert_action.as_deref().map(to_f32),
                z: [
                    encoder.features(&r.clean_instruction)?,
                    encoder.features(&r.control_instruction)?,
                    encoder.features(&r.break_instruction)?,
                ],
            });
        }
        let len = rows.first().map_or(0, |r| r.clean.len());
        Ok(Self { len, rows })
    }

    pub fn len_records(&self) -> usize {
        self.rows.len()
    }
}

/// Loss terms of the network on the records `idx`, and either the parameter gradient
/// (`want_grad`) or the calibrated clean, control and break actions (otherwise).
pub fn loss_and_grad<T: Real>(
    mlp: &Mlp<T>,
    delta_scale: f64,
    action_dim: usize,
    data: &Prepared,
    idx: &[usize],
    cfg: &ObjectiveConfig,
    want_grad: bool,
) -> (Terms, Option<Vec<T>>, [Vec<T>; 3]) {
    let n = idx.len();
    let l = data.len;
    let rows_per = l / action_dim;
    let input = mlp.shape().input;
    // Input rows [a_row, z]: all clean rows, then control, then break.
    let mut x = Vec::with_capacity(3 * n * rows_per * input);
    let mut base: [Vec<T>; 3] = Default::default();
    for (cond, b) in base.iter_mut().enumerate() {
        for &i in idx {
            let r = &data.rows[i];
            let a = [&r.clean, &r.control, &r.brk][cond];
            for row in a.chunks_exact(action_dim) {
                x.extend(row.iter().map(|&v| T::of(f64::from(v))));
                x.extend(r.z[cond].iter().map(|&v| T::of(f64::from(v))));
            }
            b.extend(a.iter().map(|&v| T::of(f64::from(v))));
        }
    }
    let total_rows = 3 * n * rows_per;
    let tape = mlp.forward(&x, total_rows);
    let d = T::of(delta_scale);
    let outs: Vec<T> = base.iter().flatten().zip(&tape.out).map(|(&a, &t)| a + d * t).collect();
    let (c, rest) = outs.split_at(n * l);
    let (u, b) = rest.split_at(n * l);
    let expert: Vec<T> = idx
        .iter()
        .flat_map(|&i| data.rows[i].expert.iter().map(|&v| T::of(f64::from(v))))
        .collect();
    let be_store: Vec<Option<Vec<T>>> = idx
        .iter()
        .map(|&i| {
            data.rows[i]
                .break_expert
                .as_ref()
                .map(|v| v.iter().map(|&x| T::of(f64::from(x))).collect())
        })
        .collect();
    let be: Vec<Option<&[T]>> = be_store.iter().map(|o| o.as_deref()).collect();
    let batch = Batch {
        n,
        len: l,
        clean: c,
        control: u,
        brk: b,
        clean_base: &base[0],
        control_base: &base[1],
        break_base: &base[2],
        expert: &expert,
        break_expert: &be,
    };
    let (terms, g) = evaluate(cfg, &batch, want_grad);
    // Training steps only need the gradient; evaluations need the calibrated actions.
    let calibrated =
        if want_grad { Default::default() } else { [c.to_vec(), u.to_vec(), b.to_vec()] };
    let grad = g.map(|g| {
        // d(out)/d(tanh) = delta_scale.
        let d_out: Vec<T> =
            g.clean.iter().chain(&g.control).chain(&g.brk).map(|&v| v * d).collect();
        mlp.backward(&x, &tape, &d_out)
    });
    (terms, grad, calibrated)
}

/// One row of the training history.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpochRow {
    pub epoch: usize,
    pub train: Terms,
    pub val: Terms,
    pub val_mean_clean_ref_gap: f64,
    pub val_break_gt_control_rate_clean_ref: f64,
    pub val_mean_clean_mse: f64,
    pub val_mean_control_mse: f64,
}

impl EpochRow {
    /// Flat `(key, value)` pairs with the reference's key names (`train_loss_total`, ...).
    pub fn flat(&self) -> Vec<(String, f64)> {
        let mut out = vec![("epoch".to_string(), self.epoch as f64)];
        for (prefix, t) in [("train", &self.train), ("val", &self.val)] {
            for (k, v) in Terms::NAMES.iter().zip(t.values()) {
                out.push((format!("{prefix}_loss_{k}"), v));
            }
        }
        out.push(("val_mean_clean_ref_gap".into(), self.val_mean_clean_ref_gap));
        out.push((
            "val_break_gt_control_rate_clean_ref".into(),
            self.val_break_gt_control_rate_clean_ref,
        ));
        out.push(("val_mean_clean_mse".into(), self.val_mean_clean_mse));
        out.push(("val_mean_control_mse".into(), self.val_mean_control_mse));
        out
    }
}

pub struct TrainOutcome {
    pub calibrator: ResidualCalibrator,
    pub encoder: Arc<dyn InstructionEncoder>,
    pub history: Vec<EpochRow>,
    pub best_epoch: usize,
    pub best_val_loss_total: f64,
    pub train_metrics: Summary,
    pub val_metrics: Summary,
    pub test_metrics: Option<Summary>,
}

/// The encoder to train with: `Bow` is fitted on the TRAIN split (clean, control, break of each
/// record, in file order), the others are built as given.
pub fn fit_encoder(
    records: &RecordSet,
    choice: &EncoderChoice,
) -> Result<Arc<dyn InstructionEncoder>> {
    Ok(match choice {
        EncoderChoice::Bow => {
            let train = records.split(Split::Train);
            let texts = train.iter().flat_map(|r| {
                [
                    r.clean_instruction.as_str(),
                    r.control_instruction.as_str(),
                    r.break_instruction.as_str(),
                ]
            });
            Arc::new(BowEncoder::fit(texts)?)
        }
        EncoderChoice::Hash { dim } => Arc::new(crate::features::HashEncoder::new(*dim)?),
        EncoderChoice::Minilm { dir } => crate::features::minilm_encoder(dir.as_deref())?,
    })
}

pub fn train(
    records: &RecordSet,
    encoder: Arc<dyn InstructionEncoder>,
    cfg: &TrainConfig,
    on_epoch: &mut dyn FnMut(&EpochRow),
) -> Result<TrainOutcome> {
    cfg.validate()?;
    let dim = records.action_dim;
    let action_dim = match cfg.layout {
        Layout::FlattenedChunk => dim,
        Layout::PerStep => cfg.action_dim.unwrap_or(dim),
    };
    if action_dim == 0
        || !dim.is_multiple_of(action_dim)
        || (cfg.layout == Layout::FlattenedChunk && cfg.action_dim.is_some_and(|d| d != dim))
    {
        return Err(CoreError::Config(match cfg.layout {
            Layout::FlattenedChunk => format!(
                "--action-dim {action_dim}: the {} layout trains on whole records of {dim} values; leave --action-dim out or give {dim}",
                cfg.layout
            ),
            Layout::PerStep => format!(
                "--action-dim {action_dim}: the records hold {dim} values each, which do not split into rows of {action_dim}; give a row width that divides {dim} (7 for LIBERO's end-effector actions)"
            ),
        }));
    }
    let cache = CachedEncoder::new(encoder.clone());
    let train_recs = records.split(Split::Train);
    let val_recs = records.split(Split::Val);
    let test_recs = records.split(Split::Test);
    if train_recs.is_empty() || val_recs.is_empty() {
        return Err(CoreError::Records("training needs non-empty train and val splits".into()));
    }
    let train_data = Prepared::new(&train_recs, &cache)?;
    let val_data = Prepared::new(&val_recs, &cache)?;

    let shape =
        MlpShape { input: action_dim + encoder.dim(), hidden: cfg.hidden_dim, output: action_dim };
    let mut mlp =
        Mlp::<f32>::new_identity(shape, &mut rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed));
    // Shuffling uses its own stream so the order does not depend on the network size.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed_5eed);
    let mut adam = Adam::new(mlp.params().len(), cfg.lr);
    let mut order: Vec<usize> = (0..train_data.len_records()).collect();
    let val_idx: Vec<usize> = (0..val_data.len_records()).collect();
    let mut history = Vec::with_capacity(cfg.epochs);
    let mut best: Option<(f64, usize, Vec<f32>)> = None;
    for epoch in 1..=cfg.epochs {
        order.shuffle(&mut rng);
        let mut train_terms = Terms::default();
        let batches = order.chunks(cfg.batch_size);
        let nb = batches.len() as f64;
        for idx in batches {
            let (terms, grad, _) = loss_and_grad(
                &mlp,
                cfg.delta_scale,
                action_dim,
                &train_data,
                idx,
                &cfg.objective,
                true,
            );
            train_terms.add_scaled(&terms, 1.0 / nb);
            let grad = grad.unwrap_or_default();
            adam.step(mlp.params_mut(), &grad);
        }
        let (val_terms, _, cal) = loss_and_grad(
            &mlp,
            cfg.delta_scale,
            action_dim,
            &val_data,
            &val_idx,
            &cfg.objective,
            false,
        );
        if !val_terms.total.is_finite() {
            return Err(CoreError::Config(format!(
                "training diverged at epoch {epoch} (val loss {}); lower lr",
                val_terms.total
            )));
        }
        let vs = summarize(&val_data, &val_idx, &cal);
        let row = EpochRow {
            epoch,
            train: train_terms,
            val: val_terms.clone(),
            val_mean_clean_ref_gap: vs.mean_clean_ref_gap,
            val_break_gt_control_rate_clean_ref: vs.break_gt_control_rate_clean_ref,
            val_mean_clean_mse: vs.mean_clean_mse,
            val_mean_control_mse: vs.mean_control_mse,
        };
        on_epoch(&row);
        history.push(row);
        if best.as_ref().is_none_or(|(b, _, _)| val_terms.total < *b) {
            best = Some((val_terms.total, epoch, mlp.params().to_vec()));
        }
    }
    let (best_val, best_epoch, params) =
        best.ok_or_else(|| CoreError::Config("no epochs ran".into()))?;
    mlp.params_mut().copy_from_slice(&params);

    let metrics = |recs: &[&TripletRecord]| -> Result<Summary> {
        let data = Prepared::new(recs, &cache)?;
        let idx: Vec<usize> = (0..data.len_records()).collect();
        let (_, _, cal) =
            loss_and_grad(&mlp, cfg.delta_scale, action_dim, &data, &idx, &cfg.objective, false);
        Ok(summarize(&data, &idx, &cal))
    };
    Ok(TrainOutcome {
        train_metrics: metrics(&train_recs)?,
        val_metrics: metrics(&val_recs)?,
        test_metrics: if test_recs.is_empty() { None } else { Some(metrics(&test_recs)?) },
        calibrator: ResidualCalibrator::from_mlp(
            cfg.layout,
            action_dim,
            encoder.dim(),
            cfg.delta_scale as f32,
            mlp,
        )?,
        encoder,
        history,
        best_epoch,
        best_val_loss_total: best_val,
    })
}

fn summarize(data: &Prepared, idx: &[usize], cal: &[Vec<f32>; 3]) -> Summary {
    let l = data.len;
    let rows: Vec<RecordMetrics> = idx
        .iter()
        .enumerate()
        .map(|(k, &i)| {
            let s = k * l..(k + 1) * l;
            let r = &data.rows[i];
            RecordMetrics::new(
                r.id.clone(),
                r.case_id.clone(),
                &cal[0][s.clone()],
                &cal[1][s.clone()],
                &cal[2][s],
                &r.expert,
            )
        })
        .collect();
    Summary::of(&rows)
}

/// History as CSV (header = the flat keys of `EpochRow::flat`).
pub fn history_csv(history: &[EpochRow]) -> String {
    let mut out = String::new();
    if let Some(first) = history.first() {
        out.push_str(&first.flat().iter().map(|(k, _)| k.as_str()).collect::<Vec<_>>().join(","));
        out.push('\n');
    }
    for row in history {
        out.push_str(&row.flat().iter().map(|(_, v)| format!("{v}")).collect::<Vec<_>>().join(","));
        out.push('\n');
    }
    out
}

/// History as a JSON list of flat objects (the reference's `history` shape, plus train terms).
pub fn history_json(history: &[EpochRow]) -> serde_json::Value {
    serde_json::Value::Array(
        history
            .iter()
            .map(|r| {
                serde_json::Value::Object(
                    r.flat().into_iter().map(|(k, v)| (k, serde_json::json!(v))).collect(),
                )
            })
            .collect(),
    )
}

/// Writes what a training run produced into `dir`: the checkpoint (`calibrator.safetensors`,
/// `calibrator.json`), `history.csv`, `history.json` and `results.json` (config, provenance, best
/// epoch, train/val/test diagnostics, history).
pub fn save_outcome(
    dir: &std::path::Path,
    outcome: &TrainOutcome,
    cfg: &TrainConfig,
    records: &RecordSet,
    space: &crate::checkpoint::ActionSpace,
    carrier: Option<String>,
    source: &str,
) -> Result<()> {
    use crate::checkpoint::{Checkpoint, Provenance};
    let provenance = Provenance {
        source: source.into(),
        records_sha256: Some(records.sha256.clone()),
        record_count: Some(records.records.len()),
        seed: Some(cfg.seed),
        carrier,
        bas_version: env!("CARGO_PKG_VERSION").into(),
    };
    let validation = serde_json::json!({
        "best_epoch": outcome.best_epoch,
        "best_val_loss_total": outcome.best_val_loss_total,
        "val_metrics": outcome.val_metrics,
    });
    let cfg_json = serde_json::to_value(cfg).map_err(|e| CoreError::Config(e.to_string()))?;
    let ckpt = Checkpoint::new(
        outcome.calibrator.clone(),
        outcome.encoder.spec(),
        space,
        provenance.clone(),
    )?
    .with_training(cfg_json.clone())
    .with_validation(validation);
    ckpt.save(dir)?;
    let write = |name: &str, text: String| {
        std::fs::write(dir.join(name), text).map_err(|e| CoreError::io(dir.join(name), e))
    };
    write("history.csv", history_csv(&outcome.history))?;
    let history = history_json(&outcome.history);
    write("history.json", serde_json::to_string_pretty(&history).unwrap_or_default())?;
    let results = serde_json::json!({
        "config": cfg_json,
        "provenance": provenance,
        "best_epoch": outcome.best_epoch,
        "best_val_loss_total": outcome.best_val_loss_total,
        "train_metrics": outcome.train_metrics,
        "val_metrics": outcome.val_metrics,
        "test_metrics": outcome.test_metrics,
        "history": history,
    });
    write("results.json", serde_json::to_string_pretty(&results).unwrap_or_default())
}
