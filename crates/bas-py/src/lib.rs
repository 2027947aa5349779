//! `bas_py._native`: the Rust side of the Python package. Thin: arrays in through the buffer
//! protocol (float32 / uint8 / uint32, C-contiguous), results out as bytes the Python layer wraps
//! with `numpy.frombuffer`, errors as ValueError / TypeError / ConnectionError / TimeoutError
//! with the Rust message. The argument checking users see lives in `python/bas_py/__init__.py`.

use bas_core::ActionChunk;
use bas_core::checkpoint::Checkpoint;
use bas_gate::{
    BackgroundAttenuation, Calibrator, GateConfig, Instruction, Mode, Probe, ProbeMask, Request,
    VisualFeatures,
};
use bas_service::{Client, ClientOptions, ProbeMaskArg, ServiceError};
use pyo3::buffer::{Element, PyBuffer};
use pyo3::exceptions::{
    PyConnectionError, PyRuntimeError, PyTimeoutError, PyTypeError, PyValueError,
};
use pyo3::intern;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyString};
use std::path::PathBuf;
use std::time::Duration;

fn service_err(e: ServiceError) -> PyErr {
    match e {
        ServiceError::Unavailable(_) | ServiceError::Limit(_) => {
            PyConnectionError::new_err(e.to_string())
        }
        ServiceError::Timeout { .. } => PyTimeoutError::new_err(e.to_string()),
        ServiceError::Refused { .. }
        | ServiceError::Invalid(_)
        | ServiceError::Config(_)
        | ServiceError::Gate(_)
        | ServiceError::Core(_) => PyValueError::new_err(e.to_string()),
        ServiceError::Ipc { .. }
        | ServiceError::Response(_)
        | ServiceError::WebSocket(_)
        | ServiceError::Io { .. } => PyRuntimeError::new_err(chain(&e)),
    }
}

/// An error and its sources, joined: what Python shows in one message.
fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut at = e.source();
    while let Some(c) = at {
        s += &format!(": {c}");
        at = c.source();
    }
    s
}

fn value_err(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// A C-contiguous buffer of `T` copied out (arrays here are small; images are copied once).
fn read<T: Element + Copy>(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<(Vec<T>, Vec<usize>)> {
    let buf = PyBuffer::<T>::get(obj).map_err(|e| PyTypeError::new_err(format!("{what}: {e}")))?;
    if !buf.is_c_contiguous() {
        return Err(PyTypeError::new_err(format!(
            "{what} must be C-contiguous (numpy.ascontiguousarray)"
        )));
    }
    Ok((buf.to_vec(obj.py())?, buf.shape().to_vec()))
}

fn opt_f32(obj: Option<&Bound<'_, PyAny>>, what: &str) -> PyResult<Option<Vec<f32>>> {
    obj.map(|o| read::<f32>(o, what).map(|(v, _)| v)).transpose()
}

fn parse_mode(mode: &str) -> PyResult<Mode> {
    mode.parse().map_err(value_err)
}

/// Image, optional u8 mask, optional id image, ids to keep, read from Python buffers.
type ProbeArgs = (Vec<u8>, Option<Vec<u8>>, Option<Vec<u32>>, Vec<u32>);

fn probe_args(
    image: &Bound<'_, PyAny>,
    mask: Option<&Bound<'_, PyAny>>,
    id_image: Option<&Bound<'_, PyAny>>,
    keep: Option<Vec<u32>>,
) -> PyResult<ProbeArgs> {
    Ok((
        read::<u8>(image, "image")?.0,
        mask.map(|m| read::<u8>(m, "mask")).transpose()?.map(|(v, _)| v),
        id_image.map(|m| read::<u32>(m, "id image")).transpose()?.map(|(v, _)| v),
        keep.unwrap_or_default(),
    ))
}

/// Fixed-size trace as a dict (interned keys: a calibrate call from Python costs microseconds,
/// and making fresh key strings was a good part of them).
fn trace_dict<'py>(
    py: Python<'py>,
    t: &bas_service::wire::WireTrace,
    mode: Mode,
) -> PyResult<Bound<'py, PyDict>> {
    let sub = |items: &[(&Bound<'py, PyString>, f32)]| -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (k, v) in items {
            d.set_item(k, v)?;
        }
        Ok(d)
    };
    let (visual, semantic, action) =
        (intern!(py, "visual"), intern!(py, "semantic"), intern!(py, "action"));
    let d = PyDict::new(py);
    d.set_item(intern!(py, "mode"), mode.as_str())?;
    d.set_item(intern!(py, "probe_used"), t.probe_used != 0)?;
    d.set_item(intern!(py, "tau"), t.tau)?;
    d.set_item(intern!(py, "fusion_weight"), t.fusion_weight)?;
    let [phase, fv, fs, fa] = t.factors;
    d.set_item(
        intern!(py, "factors"),
        sub(&[(intern!(py, "phase"), phase), (visual, fv), (semantic, fs), (action, fa)])?,
    )?;
    let [gv, gs, ga] = t.gaps;
    d.set_item(intern!(py, "gaps"), sub(&[(visual, gv), (semantic, gs), (action, ga)])?)?;
    d.set_item(intern!(py, "residual_norm"), t.residual_norm)?;
    d.set_item(intern!(py, "residual_scale"), t.residual_scale)?;
    d.set_item(intern!(py, "instruction_unknown"), t.instruction_unknown != 0)?;
    d.set_item(
        intern!(py, "timing_us"),
        sub(&[
            (intern!(py, "calibration"), t.calibration_us),
            (intern!(py, "gate_fusion"), t.gate_fusion_us),
            (intern!(py, "server"), t.server_us),
        ])?,
    )?;
    Ok(d)
}

/// Writes the action into the caller's float32 array (`out`, the base's shape, made by the
/// Python wrapper): no bytes object and no second numpy view per call.
fn write_out(py: Python<'_>, out: &Bound<'_, PyAny>, action: &[f32]) -> PyResult<()> {
    let buf = PyBuffer::<f32>::get(out).map_err(|e| PyTypeError::new_err(format!("out: {e}")))?;
    if buf.item_count() != action.len() {
        return Err(PyValueError::new_err(format!(
            "out holds {} values, the action {}",
            buf.item_count(),
            action.len()
        )));
    }
    buf.copy_from_slice(py, action)
}

/// One calibrate call's arguments, checked and owned; both paths (the service's client and the
/// in-process calibrator) send the `bas_gate::Request` that borrows them.
struct Call {
    mode: Mode,
    step: u64,
    chunk_index: u64,
    episode_seed: u64,
    base: ActionChunk,
    features: Option<Vec<f32>>,
    probe_action: Option<ActionChunk>,
    visual: Option<[Vec<f32>; 4]>,
}

impl Call {
    fn new(
        mode: &str,
        step: u64,
        chunk_index: u64,
        episode_seed: u64,
        base: &Bound<'_, PyAny>,
        features: Option<&Bound<'_, PyAny>>,
        probe_action: Option<&Bound<'_, PyAny>>,
        visual: Option<[Bound<'_, PyAny>; 4]>,
    ) -> PyResult<Self> {
        let mode = parse_mode(mode)?;
        let (b, shape) = read::<f32>(base, "base")?;
        let (horizon, dim) = match shape.as_slice() {
            [d] => (1, *d),
            [h, d] => (*h, *d),
            s => {
                return Err(PyValueError::new_err(format!(
                    "base must be [H, D] or [D], got shape {s:?}"
                )));
            }
        };
        let base = ActionChunk::new(horizon, dim, b).map_err(value_err)?;
        let probe_action = opt_f32(probe_action, "probe_action")?
            .map(|p| ActionChunk::new(horizon, dim, p))
            .transpose()
            .map_err(|e| PyValueError::new_err(format!("probe_action: {e}")))?;
        let visual = match visual {
            None => None,
            Some([a, b2, c, d]) => Some([
                read::<f32>(&a, "visual mid")?.0,
                read::<f32>(&b2, "visual late")?.0,
                read::<f32>(&c, "visual probe mid")?.0,
                read::<f32>(&d, "visual probe late")?.0,
            ]),
        };
        let features = opt_f32(features, "features")?;
        Ok(Self { mode, step, chunk_index, episode_seed, base, features, probe_action, visual })
    }

    fn request<'a>(&'a self, instruction: Option<&'a str>) -> PyResult<Request<'a>> {
        let instruction = match (instruction, self.features.as_deref()) {
            (Some(_), Some(_)) => {
                return Err(PyValueError::new_err("give either instruction or features, not both"));
            }
            (Some(t), None) => Some(Instruction::Text(t)),
            (None, Some(z)) => Some(Instruction::Features(z)),
            (None, None) => None,
        };
        Ok(Request {
            mode: self.mode,
            step: self.step,
            chunk_index: self.chunk_index,
            episode_seed: self.episode_seed,
            base: self.base.view(),
            instruction,
            probe_action: self.probe_action.as_ref().map(ActionChunk::view),
            visual: self.visual.as_ref().map(VisualFeatures::of),
        })
    }
}

/// Client of a running `bas serve` (shared memory).
#[pyclass(name = "Client")]
struct PyClient {
    inner: Client,
    /// The last answer, read out of shared memory with the GIL released.
    action: Vec<f32>,
}

#[pymethods]
impl PyClient {
    #[new]
    #[pyo3(signature = (service = "bas/calibrate", timeout = 2.0))]
    fn new(py: Python<'_>, service: &str, timeout: f64) -> PyResult<Self> {
        if !(timeout.is_finite() && timeout > 0.0) {
            return Err(PyValueError::new_err(format!(
                "timeout must be a positive number of seconds, got {timeout}"
            )));
        }
        let opts =
            ClientOptions { timeout: Duration::from_secs_f64(timeout), ..ClientOptions::default() };
        let service = service.to_string();
        let inner = py.detach(move || Client::connect(&service, opts)).map_err(service_err)?;
        Ok(Self { inner, action: Vec::new() })
    }

    /// Writes the action into `out` (float32, the base's shape); returns the trace dict.
    #[pyo3(signature = (out, base, instruction = None, features = None, step = 0, chunk_index = 0, mode = "core", probe_action = None, visual = None, episode_seed = 0))]
    fn calibrate<'py>(
        &mut self,
        py: Python<'py>,
        out: &Bound<'py, PyAny>,
        base: &Bound<'py, PyAny>,
        instruction: Option<&str>,
        features: Option<&Bound<'py, PyAny>>,
        step: u64,
        chunk_index: u64,
        mode: &str,
        probe_action: Option<&Bound<'py, PyAny>>,
        visual: Option<[Bound<'py, PyAny>; 4]>,
        episode_seed: u64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let call =
            Call::new(mode, step, chunk_index, episode_seed, base, features, probe_action, visual)?;
        let req = call.request(instruction)?;
        let (client, action) = (&mut self.inner, &mut self.action);
        action.resize(req.base.as_slice().len(), 0.0);
        let trace = py.detach(|| client.calibrate_into(&req, action)).map_err(service_err)?;
        write_out(py, out, action)?;
        trace_dict(py, &trace, call.mode)
    }

    /// The probe view (bytes, H x W x 3).
    #[pyo3(signature = (image, width, height, mask = None, id_image = None, keep = None, reference = false))]
    fn probe<'py>(
        &mut self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        width: usize,
        height: usize,
        mask: Option<&Bound<'py, PyAny>>,
        id_image: Option<&Bound<'py, PyAny>>,
        keep: Option<Vec<u32>>,
        reference: bool,
    ) -> PyResult<Bound<'py, PyBytes>> {
        let (img, mask, ids, keep) = probe_args(image, mask, id_image, keep)?;
        let client = &mut self.inner;
        let out = py
            .detach(|| {
                let arg = match (&mask, &ids) {
                    (Some(m), _) => ProbeMaskArg::Binary(m),
                    (None, Some(ids)) => ProbeMaskArg::Ids { ids, keep: &keep },
                    (None, None) => ProbeMaskArg::None,
                };
                client.probe(&img, width, height, arg, reference)
            })
            .map_err(service_err)?;
        Ok(PyBytes::new(py, &out))
    }

    /// Hints that the next calibrate comes in `within` seconds (no answer).
    fn prepare(&mut self, py: Python<'_>, within: f64) -> PyResult<()> {
        if !(within.is_finite() && within >= 0.0) {
            return Err(PyValueError::new_err(format!(
                "within must be a non-negative number of seconds, got {within}"
            )));
        }
        let client = &mut self.inner;
        py.detach(|| client.prepare(Duration::from_secs_f64(within.min(10.0)))).map_err(service_err)
    }

    /// Server metadata as a JSON string.
    fn info(&mut self, py: Python<'_>) -> PyResult<String> {
        let client = &mut self.inner;
        Ok(py.detach(|| client.info()).map_err(service_err)?.to_string())
    }
}

/// The same calibration in process, from a checkpoint directory.
#[pyclass(name = "Calibrator")]
struct PyCalibrator {
    inner: Calibrator,
}

#[pymethods]
impl PyCalibrator {
    #[staticmethod]
    #[pyo3(signature = (path, minilm_dir = None, residual_scale = 1.0, gate = None))]
    fn load(
        py: Python<'_>,
        path: PathBuf,
        minilm_dir: Option<PathBuf>,
        residual_scale: f32,
        gate: Option<String>,
    ) -> PyResult<Self> {
        let gate: GateConfig = match gate {
            Some(json) => serde_json::from_str(&json)
                .map_err(|e| PyValueError::new_err(format!("gate config: {e}")))?,
            None => GateConfig::default(),
        };
        let inner = py
            .detach(|| -> Result<Calibrator, String> {
                let ckpt = Checkpoint::load(&path).map_err(|e| e.to_string())?;
                Calibrator::new(ckpt, minilm_dir.as_deref(), gate)
                    .and_then(|c| c.with_residual_scale(residual_scale))
                    .map_err(|e| e.to_string())
            })
            .map_err(PyValueError::new_err)?;
        Ok(Self { inner })
    }

    /// Writes the action into `out` (float32, the base's shape); returns the trace dict.
    #[pyo3(signature = (out, base, instruction = None, features = None, step = 0, chunk_index = 0, mode = "core", probe_action = None, visual = None, episode_seed = 0))]
    fn calibrate<'py>(
        &self,
        py: Python<'py>,
        out: &Bound<'py, PyAny>,
        base: &Bound<'py, PyAny>,
        instruction: Option<&str>,
        features: Option<&Bound<'py, PyAny>>,
        step: u64,
        chunk_index: u64,
        mode: &str,
        probe_action: Option<&Bound<'py, PyAny>>,
        visual: Option<[Bound<'py, PyAny>; 4]>,
        episode_seed: u64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let call =
            Call::new(mode, step, chunk_index, episode_seed, base, features, probe_action, visual)?;
        let req = call.request(instruction)?;
        let r = self.inner.calibrate(&req).map_err(value_err)?;
        write_out(py, out, r.action.as_slice())?;
        trace_dict(py, &bas_service::wire::WireTrace::from(&r.trace), call.mode)
    }

    #[pyo3(signature = (image, width, height, mask = None, id_image = None, keep = None, reference = false))]
    fn probe<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        width: usize,
        height: usize,
        mask: Option<&Bound<'py, PyAny>>,
        id_image: Option<&Bound<'py, PyAny>>,
        keep: Option<Vec<u32>>,
        reference: bool,
    ) -> PyResult<Bound<'py, PyBytes>> {
        let (img, mask, ids, keep) = probe_args(image, mask, id_image, keep)?;
        let p = Probe::new(if reference {
            BackgroundAttenuation::reference()
        } else {
            BackgroundAttenuation::default()
        });
        let m = match (&mask, &ids) {
            (Some(m), _) => ProbeMask::Binary(m),
            (None, Some(ids)) => ProbeMask::Ids { ids, keep: &keep },
            (None, None) => ProbeMask::None,
        };
        let out = p.apply(&img, width, height, m).map_err(value_err)?;
        Ok(PyBytes::new(py, &out))
    }

    /// calibrator.json of the loaded checkpoint, as a JSON string.
    fn metadata(&self) -> PyResult<String> {
        let core = self.inner.core().ok_or_else(|| PyRuntimeError::new_err("no checkpoint"))?;
        serde_json::to_string(&core.checkpoint.meta).map_err(value_err)
    }
}

/// Trains from reference-format records (JSON bytes) into `out`; `config` is a JSON object of
/// `bas train`'s options. Returns the results summary as JSON.
#[pyfunction]
#[pyo3(signature = (records_json, out, config = "{}"))]
fn train(py: Python<'_>, records_json: &[u8], out: PathBuf, config: &str) -> PyResult<String> {
    let records_json = records_json.to_vec();
    let config = config.to_string();
    py.detach(move || -> Result<String, String> {
        let mut c: serde_json::Map<String, serde_json::Value> =
            serde_json::from_str(&config).map_err(|e| format!("config: {e}"))?;
        // `quiet` is the Python wrapper's own (training here prints nothing).
        if let Some(v) = c.remove("quiet").filter(|v| !v.is_boolean() && !v.is_null()) {
            return Err(format!("`quiet` is {v}, expected True or False"));
        }
        let o = bas_core::train::TrainOptions::from_json(c).map_err(|e| e.to_string())?;
        let records = bas_core::records::RecordSet::from_json_bytes(&records_json)
            .map_err(|e| e.to_string())?;
        let outcome = bas_core::train::train_to(&records, &out, &o, "bas_py.train", &mut |_| {})
            .map_err(|e| e.to_string())?;
        Ok(serde_json::json!({
            "best_epoch": outcome.best_epoch,
            "best_val_loss_total": outcome.best_val_loss_total,
            "train_metrics": outcome.train_metrics,
            "val_metrics": outcome.val_metrics,
            "test_metrics": outcome.test_metrics,
        })
        .to_string())
    })
    .map_err(PyValueError::new_err)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyClient>()?;
    m.add_class::<PyCalibrator>()?;
    m.add_function(wrap_pyfunction!(train, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("HAS_MINILM", cfg!(feature = "minilm"))?;
    Ok(())
}
