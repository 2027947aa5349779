//! Checkpoints: a directory with `calibrator.safetensors` (f32 weights under the reference's
//! `net.{0,2,4}.{weight,bias}` names) and `calibrator.json` (everything else). Also the import of
//! the reference's PyTorch artifacts (`residual_adapter.pt`, a zip holding a pickle and raw
//! storages, read with candle's pickle reader), `adapter_metadata.json` and `vocab.json`.

use crate::action::Layout;
use crate::error::{CoreError, Result};
use crate::features::{EncoderSpec, InstructionEncoder};
use crate::mlp::{Mlp, MlpShape};
use crate::residual::ResidualCalibrator;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub const FORMAT_VERSION: u32 = 1;
pub const WEIGHTS_FILE: &str = "calibrator.safetensors";
pub const META_FILE: &str = "calibrator.json";
const TENSOR_NAMES: [&str; 6] =
    ["net.0.weight", "net.0.bias", "net.2.weight", "net.2.bias", "net.4.weight", "net.4.bias"];

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// `bas train`, `import-reference`, ...
    pub source: String,
    #[serde(default)]
    pub records_sha256: Option<String>,
    #[serde(default)]
    pub record_count: Option<usize>,
    #[serde(default)]
    pub seed: Option<u64>,
    #[serde(default)]
    pub carrier: Option<String>,
    pub bas_version: String,
}

impl Provenance {
    /// Made by `source` with this version of bas; nothing else known.
    pub fn of(source: &str) -> Self {
        Self {
            source: source.into(),
            records_sha256: None,
            record_count: None,
            seed: None,
            carrier: None,
            bas_version: env!("CARGO_PKG_VERSION").into(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format_version: u32,
    pub layout: Layout,
    /// Row width of the network: D (per_step) or H*D (flattened_chunk).
    pub action_dim: usize,
    pub feature_dim: usize,
    pub input_dim: usize,
    pub hidden_dim: usize,
    pub output_dim: usize,
    pub delta_scale: f32,
    pub encoder: EncoderSpec,
    pub action_space: String,
    pub action_normalization: String,
    /// The training configuration (TrainConfig or the reference's objective_config).
    #[serde(default)]
    pub training: Option<serde_json::Value>,
    pub provenance: Provenance,
    /// Validation metrics of the kept (best-by-val) weights.
    #[serde(default)]
    pub validation: Option<serde_json::Value>,
}

/// The action space a checkpoint's carrier speaks (`calibrator.json`'s `action_space` and
/// `action_normalization`): the server refuses requests that name another.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ActionSpace {
    /// e.g. `libero_env` (LIBERO's 7-D end-effector deltas and gripper).
    pub name: String,
    /// e.g. `none`, or the normalisation the carrier's actions went through.
    pub normalization: String,
}

impl Default for ActionSpace {
    /// LIBERO's unnormalised 7-D end-effector action, what the reference checkpoints speak.
    fn default() -> Self {
        Self { name: "libero_env".into(), normalization: "none".into() }
    }
}

#[derive(Clone, Debug)]
pub struct Checkpoint {
    pub meta: CheckpointMeta,
    pub calibrator: ResidualCalibrator,
}

impl Checkpoint {
    /// A checkpoint of `calibrator` with no training configuration or validation metrics
    /// recorded (add them with [`Self::with_training`] and [`Self::with_validation`]).
    pub fn new(
        calibrator: ResidualCalibrator,
        encoder: EncoderSpec,
        space: &ActionSpace,
        provenance: Provenance,
    ) -> Result<Self> {
        if encoder.dim() != calibrator.feature_dim() {
            return Err(CoreError::Mismatch {
                what: "feature dim",
                checkpoint: calibrator.feature_dim().to_string(),
                request: format!("{} ({} encoder)", encoder.dim(), encoder.id()),
            });
        }
        let s = calibrator.mlp().shape();
        let meta = CheckpointMeta {
            format_version: FORMAT_VERSION,
            layout: calibrator.layout(),
            action_dim: calibrator.action_dim(),
            feature_dim: calibrator.feature_dim(),
            input_dim: s.input,
            hidden_dim: s.hidden,
            output_dim: s.output,
            delta_scale: calibrator.delta_scale(),
            encoder,
            action_space: space.name.clone(),
            action_normalization: space.normalization.clone(),
            training: None,
            provenance,
            validation: None,
        };
        Ok(Self { meta, calibrator })
    }

    /// Records the training configuration (`TrainConfig`, or the reference's objective_config).
    pub fn with_training(mut self, training: serde_json::Value) -> Self {
        self.meta.training = Some(training);
        self
    }

    /// Records the validation metrics of the kept weights.
    pub fn with_validation(mut self, validation: serde_json::Value) -> Self {
        self.meta.validation = Some(validation);
        self
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| CoreError::io(dir, e))?;
        let layers = self.calibrator.mlp().layers();
        let s = self.calibrator.mlp().shape();
        let shapes = [
            vec![s.hidden, s.input],
            vec![s.hidden],
            vec![s.hidden, s.hidden],
            vec![s.hidden],
            vec![s.output, s.hidden],
            vec![s.output],
        ];
        let bytes: Vec<Vec<u8>> =
            layers.iter().map(|l| l.iter().flat_map(|v| v.to_le_bytes()).collect()).collect();
        let mut views = Vec::new();
        for k in 0..6 {
            let v = TensorView::new(Dtype::F32, shapes[k].clone(), &bytes[k])
                .map_err(|e| CoreError::checkpoint(dir, e.to_string()))?;
            views.push((TENSOR_NAMES[k], v));
        }
        let info = HashMap::from([("format".to_string(), "bas-calibrator".to_string())]);
        // Write both files next to their final names, then rename: a crash never leaves a
        // half-written checkpoint under the real names.
        let tmp_w = dir.join(format!("{WEIGHTS_FILE}.tmp"));
        safetensors::serialize_to_file(views, Some(info), &tmp_w)
            .map_err(|e| CoreError::checkpoint(&tmp_w, e.to_string()))?;
        let json = serde_json::to_string_pretty(&self.meta)
            .map_err(|source| CoreError::Json { path: dir.join(META_FILE), source })?;
        let tmp_m = dir.join(format!("{META_FILE}.tmp"));
        std::fs::write(&tmp_m, json).map_err(|e| CoreError::io(&tmp_m, e))?;
        std::fs::rename(&tmp_w, dir.join(WEIGHTS_FILE))
            .map_err(|e| CoreError::io(dir.join(WEIGHTS_FILE), e))?;
        std::fs::rename(&tmp_m, dir.join(META_FILE))
            .map_err(|e| CoreError::io(dir.join(META_FILE), e))?;
        Ok(())
    }

    pub fn load(dir: &Path) -> Result<Self> {
        let meta_path = dir.join(META_FILE);
        let text = std::fs::read(&meta_path).map_err(|e| CoreError::io(&meta_path, e))?;
        let w_path = dir.join(WEIGHTS_FILE);
        let bytes = std::fs::read(&w_path).map_err(|e| CoreError::io(&w_path, e))?;
        Self::from_bytes(&text, &bytes, dir)
    }

    /// A checkpoint from the bytes of its two files (e.g. embedded in a binary); `origin` names
    /// it in errors.
    pub fn from_bytes(meta_json: &[u8], weights: &[u8], origin: &Path) -> Result<Self> {
        let meta_path = origin.join(META_FILE);
        let w_path = origin.join(WEIGHTS_FILE);
        let text = std::str::from_utf8(meta_json)
            .map_err(|e| CoreError::checkpoint(&meta_path, format!("not UTF-8: {e}")))?;
        let meta: CheckpointMeta = serde_json::from_str(text)
            .map_err(|source| CoreError::Json { path: meta_path.clone(), source })?;
        if meta.format_version != FORMAT_VERSION {
            return Err(CoreError::checkpoint(
                &meta_path,
                format!(
                    "format_version {} is not supported, expected {FORMAT_VERSION}",
                    meta.format_version
                ),
            ));
        }
        if meta.encoder.dim() != meta.feature_dim
            || meta.input_dim != meta.action_dim + meta.feature_dim
            || meta.output_dim != meta.action_dim
        {
            return Err(CoreError::checkpoint(
                &meta_path,
                format!(
                    "inconsistent dims: input {} = action {} + feature {} (encoder {} gives {}), output {}",
                    meta.input_dim,
                    meta.action_dim,
                    meta.feature_dim,
                    meta.encoder.id(),
                    meta.encoder.dim(),
                    meta.output_dim
                ),
            ));
        }
        let st = SafeTensors::deserialize(weights)
            .map_err(|e| CoreError::checkpoint(&w_path, e.to_string()))?;
        let shape =
            MlpShape { input: meta.input_dim, hidden: meta.hidden_dim, output: meta.output_dim };
        let mut params = Vec::with_capacity(shape.num_params());
        for (k, name) in TENSOR_NAMES.iter().enumerate() {
            let t = st
                .tensor(name)
                .map_err(|e| CoreError::checkpoint(&w_path, format!("{name}: {e}")))?;
            let expected = expected_shape(shape, k);
            if t.dtype() != Dtype::F32 || t.shape() != expected.as_slice() {
                return Err(CoreError::checkpoint(
                    &w_path,
                    format!("{name} is {:?} {:?}, expected F32 {expected:?}", t.dtype(), t.shape()),
                ));
            }
            params.extend(
                t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            );
        }
        let mlp = Mlp::from_params(shape, params).ok_or_else(|| {
            CoreError::checkpoint(&w_path, "weight count does not match the dims")
        })?;
        let calibrator = ResidualCalibrator::from_mlp(
            meta.layout,
            meta.action_dim,
            meta.feature_dim,
            meta.delta_scale,
            mlp,
        )?;
        Ok(Self { meta, calibrator })
    }

    /// The checkpoint's instruction encoder (MiniLM files found as `minilm::resolve_model_dir`).
    pub fn encoder(&self, minilm_dir: Option<&Path>) -> Result<Arc<dyn InstructionEncoder>> {
        self.meta.encoder.build(minilm_dir)
    }

    /// Refuses a request whose encoder or action space disagrees with the checkpoint.
    pub fn check_request(
        &self,
        encoder_id: Option<&str>,
        action_space: Option<&str>,
    ) -> Result<()> {
        if let Some(e) = encoder_id
            && e != self.meta.encoder.id()
        {
            return Err(CoreError::Mismatch {
                what: "encoder",
                checkpoint: self.meta.encoder.id().into(),
                request: e.into(),
            });
        }
        if let Some(a) = action_space
            && a != self.meta.action_space
        {
            return Err(CoreError::Mismatch {
                what: "action space",
                checkpoint: self.meta.action_space.clone(),
                request: a.into(),
            });
        }
        Ok(())
    }

    /// Imports the reference's artifacts without Python (the `torch-import` feature).
    #[cfg(feature = "torch-import")]
    pub fn import_reference(pt: &Path, metadata: &Path, vocab: &Path) -> Result<Self> {
        let read_json = |p: &Path| -> Result<serde_json::Value> {
            let text = std::fs::read_to_string(p).map_err(|e| CoreError::io(p, e))?;
            serde_json::from_str(&text).map_err(|source| CoreError::Json { path: p.into(), source })
        };
        let md = read_json(metadata)?;
        let vocab_map: HashMap<String, usize> = serde_json::from_value(read_json(vocab)?)
            .map_err(|source| CoreError::Json { path: vocab.into(), source })?;
        let bad = |m: String| CoreError::checkpoint(metadata, m);
        let field = |k: &str| md.get(k).or_else(|| md.get("provenance").and_then(|p| p.get(k)));
        let num = |k: &str| {
            field(k)
                .and_then(serde_json::Value::as_u64)
                .map(|v| v as usize)
                .ok_or_else(|| bad(format!("missing integer `{k}`")))
        };
        let text = |k: &str, default: &str| {
            field(k).and_then(serde_json::Value::as_str).unwrap_or(default).to_string()
        };
        let (input, hidden, output, vocab_size) =
            (num("input_dim")?, num("hidden_dim")?, num("output_dim")?, num("vocab_size")?);
        for (k, expected) in [("feature_type", "bow"), ("feature_normalization", "binary_presence")]
        {
            let got = text(k, expected);
            if got != expected {
                return Err(bad(format!(
                    "`{k}` is `{got}`, expected `{expected}` (the only reference features)"
                )));
            }
        }
        if vocab_size != vocab_map.len() || input != output + vocab_size {
            return Err(bad(format!(
                "vocab_size {vocab_size} (vocab.json has {}) and input_dim {input} = output_dim {output} + vocab_size do not agree",
                vocab_map.len()
            )));
        }
        let delta = field("delta_scale")
            .and_then(serde_json::Value::as_f64)
            .ok_or_else(|| bad("missing `delta_scale`".into()))? as f32;
        let layout: Layout = text("action_layout", "per_step").parse()?;
        let bow = crate::features::BowEncoder::from_token_map(&vocab_map)?;

        let tensors: HashMap<String, candle_core::Tensor> = candle_core::pickle::read_all(pt)
            .map_err(|e| {
                CoreError::checkpoint(pt, format!("not a readable PyTorch state_dict: {e}"))
            })?
            .into_iter()
            .collect();
        let shape = MlpShape { input, hidden, output };
        let mut params = Vec::with_capacity(shape.num_params());
        for (k, name) in TENSOR_NAMES.iter().enumerate() {
            let t = tensors
                .get(*name)
                .ok_or_else(|| CoreError::checkpoint(pt, format!("state_dict has no `{name}`")))?;
            let expected = expected_shape(shape, k);
            if t.dims() != expected.as_slice() {
                return Err(CoreError::checkpoint(
                    pt,
                    format!("`{name}` has shape {:?}, expected {expected:?}", t.dims()),
                ));
            }
            let v = t
                .to_dtype(candle_core::DType::F32)
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(|e| CoreError::checkpoint(pt, format!("`{name}`: {e}")))?;
            params.extend(v); // Linear weights are [out, in] row-major, as ours.
        }
        let mlp = Mlp::from_params(shape, params)
            .ok_or_else(|| CoreError::checkpoint(pt, "weight count does not match the dims"))?;
        let calibrator = ResidualCalibrator::from_mlp(layout, output, vocab_size, delta, mlp)?;
        let provenance = Provenance {
            source: format!("import-reference {}", pt.display()),
            records_sha256: field("records_sha256").and_then(|v| v.as_str()).map(str::to_string),
            record_count: field("record_count").and_then(|v| v.as_u64()).map(|v| v as usize),
            seed: field("seed").and_then(|v| v.as_u64()),
            carrier: field("carrier").and_then(|v| v.as_str()).map(str::to_string),
            bas_version: env!("CARGO_PKG_VERSION").into(),
        };
        let space = ActionSpace {
            name: text("action_space", "libero_env"),
            normalization: text("action_normalization", "none"),
        };
        let ckpt = Self::new(calibrator, bow.spec(), &space, provenance)?;
        Ok(match md.get("objective_config") {
            Some(c) => ckpt.with_training(c.clone()),
            None => ckpt,
        })
    }
}

fn expected_shape(s: MlpShape, k: usize) -> Vec<usize> {
    match k {
        0 => vec![s.hidden, s.input],
        1 | 3 => vec![s.hidden],
        2 => vec![s.hidden, s.hidden],
        4 => vec![s.output, s.hidden],
        _ => vec![s.output],
    }
}

/// Default place of the reference's artifacts next to each other.
pub fn reference_paths(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    (dir.join("residual_adapter.pt"), dir.join("adapter_metadata.json"), dir.join("vocab.json"))
}
