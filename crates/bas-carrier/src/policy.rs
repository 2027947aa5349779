//! The policy a simulated episode runs: an observation in, an action chunk out. Implemented by the
//! learned carrier (`Carrier`) and by any policy server speaking openpi's WebSocket protocol
//! (`RemotePolicy`, e.g. pi0.5 served by openpi), so rollouts, the carrier report and the CAN path
//! take either.

use crate::network::{ACTION_DIM, Carrier, CarrierError, STATE_DIM};
use bas_service::msgpack_numpy as mnp;
use bas_service::openpi::{PolicyConnection, PolicyError};
use rmpv::Value;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Duration;

/// What a policy reads and returns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PolicyShape {
    /// Side of the square RGB views it reads, px (the views are rendered at this size).
    pub image: usize,
    /// Rows per chunk.
    pub horizon: usize,
    /// Rows executed before it is queried again (1..=horizon).
    pub execute: usize,
    /// Whether it reads the wrist camera too (rendered only then).
    pub wrist: bool,
}

/// One query: the views (row 0 at the top, RGB, `image` x `image`), the 8-D proprioceptive state
/// (end-effector position, axis-angle, two gripper fingers, as LIBERO's) and the instruction.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    pub rgb: &'a [u8],
    pub wrist: Option<&'a [u8]>,
    pub state: &'a [f32; STATE_DIM],
    pub instruction: &'a str,
}

/// One answer.
#[derive(Clone, Debug)]
pub struct PolicyChunk {
    /// Row-major `horizon` x 7, clamped to the action range [-1, 1].
    pub actions: Vec<f32>,
    /// Mid-level and late visual features (the gate's evidence for pres / full); a policy that
    /// does not expose them has none, and those modes refuse it by name.
    pub features: Option<(Vec<f32>, Vec<f32>)>,
}

#[derive(Debug, thiserror::Error)]
pub enum ActError {
    #[error(transparent)]
    Carrier(#[from] CarrierError),
    #[error(transparent)]
    Remote(#[from] PolicyError),
    /// The answer is not a chunk of the policy's shape.
    #[error("policy answer: {0}")]
    Answer(String),
    /// The policy's options cannot run (a shape or timeout out of range).
    #[error("{0}")]
    Options(String),
}

/// A policy the simulator can run.
pub trait Policy {
    fn shape(&self) -> PolicyShape;
    fn act(&self, obs: &Observation<'_>) -> Result<PolicyChunk, ActError>;
    /// What it is, for reports.
    fn describe(&self) -> String;
}

impl Policy for Carrier {
    fn shape(&self) -> PolicyShape {
        let c = &self.config;
        PolicyShape { image: c.image, horizon: c.horizon, execute: c.execute, wrist: false }
    }

    fn act(&self, obs: &Observation<'_>) -> Result<PolicyChunk, ActError> {
        let z = self.instruction_features(obs.instruction)?;
        let out = self.forward(obs.rgb, obs.state, &z)?;
        Ok(PolicyChunk { actions: out.chunk, features: Some((out.mid, out.late)) })
    }

    fn describe(&self) -> String {
        format!(
            "the learned carrier ({} px, {} rows, {} executed)",
            self.config.image, self.config.horizon, self.config.execute
        )
    }
}

/// How long a remote policy may take to answer one observation, unless told (`--policy-timeout`):
/// a VLA on a GPU answers in 50-200 ms; a first query may compile.
pub const DEFAULT_POLICY_TIMEOUT: Duration = Duration::from_secs(30);

/// A policy server speaking openpi's protocol. Each observation is sent as openpi's LIBERO
/// example sends it: `observation/image` and `observation/wrist_image` (uint8 H x W x 3),
/// `observation/state` (float32, 8) and `prompt`; the answer's `actions` (H x 7 or more columns,
/// the first 7 taken, as openpi's LIBERO client does) is the chunk.
pub struct RemotePolicy {
    url: String,
    shape: PolicyShape,
    timeout: Duration,
    /// None after a failed exchange: the answer to that observation may still come on it, so the
    /// next observation opens a new connection rather than read it as its own.
    connection: Mutex<Option<PolicyConnection>>,
}

impl RemotePolicy {
    /// Connects to `url`; `shape.horizon` is how many rows are kept of each answer (an answer
    /// with fewer is refused), `shape.execute` how many run.
    pub fn connect(url: &str, shape: PolicyShape, timeout: Duration) -> Result<Self, ActError> {
        if shape.image == 0 || shape.execute == 0 || shape.execute > shape.horizon {
            return Err(ActError::Options(format!(
                "--policy {url}: image {} px, horizon {} and execute {} (expected image > 0 and 1 <= execute <= horizon)",
                shape.image, shape.horizon, shape.execute
            )));
        }
        let connection = Self::open(url, timeout)?;
        Ok(Self { url: url.to_string(), shape, timeout, connection: Mutex::new(Some(connection)) })
    }

    fn open(url: &str, timeout: Duration) -> Result<PolicyConnection, ActError> {
        PolicyConnection::open(url, "--policy", timeout)
            .map_err(|e| ActError::Remote(PolicyError::Connect(e.to_string())))
    }

    /// One exchange on the open connection (a new one after a failure). The server's own error
    /// (its text frame) answers this observation and keeps the connection; any other failure
    /// drops it.
    fn exchange(&self, observation: &Value) -> Result<Value, ActError> {
        let mut slot = self.connection.lock().unwrap_or_else(|p| p.into_inner());
        let connection = match slot.as_mut() {
            Some(c) => c,
            None => slot.insert(Self::open(&self.url, self.timeout)?),
        };
        match connection.infer(observation) {
            Ok(answer) => Ok(answer),
            Err(e @ PolicyError::Server { .. }) => Err(e.into()),
            Err(e) => {
                *slot = None;
                Err(e.into())
            }
        }
    }
}

impl Policy for RemotePolicy {
    fn shape(&self) -> PolicyShape {
        self.shape
    }

    fn act(&self, obs: &Observation<'_>) -> Result<PolicyChunk, ActError> {
        let s = self.shape.image;
        let mut m = vec![
            (Value::from("observation/image"), mnp::ndarray_u8(obs.rgb, &[s, s, 3])),
            (Value::from("observation/state"), mnp::ndarray_f32(obs.state, &[STATE_DIM])),
            (Value::from("prompt"), Value::from(obs.instruction)),
        ];
        if let Some(w) = obs.wrist {
            m.insert(1, (Value::from("observation/wrist_image"), mnp::ndarray_u8(w, &[s, s, 3])));
        }
        let answer = self.exchange(&Value::Map(m))?;
        let bad = |m: String| ActError::Answer(format!("{}: {m}", self.url));
        let actions =
            mnp::get(&answer, "actions").ok_or_else(|| bad("no `actions` in the answer".into()))?;
        let arr = mnp::as_ndarray(actions).map_err(|e| bad(format!("`actions`: {e}")))?;
        let (rows, cols) = match arr.shape.as_slice() {
            [r, c] if *c >= ACTION_DIM => (*r, *c),
            other => {
                return Err(bad(format!(
                    "`actions` has shape {other:?}, expected (H, >= {ACTION_DIM})"
                )));
            }
        };
        if rows < self.shape.horizon {
            return Err(bad(format!(
                "`actions` has {rows} rows, expected at least the horizon {}",
                self.shape.horizon
            )));
        }
        let values = arr.to_f32().map_err(|e| bad(format!("`actions`: {e}")))?;
        let kept = values.chunks(cols).take(self.shape.horizon).flat_map(|row| &row[..ACTION_DIM]);
        if kept.clone().any(|v| !v.is_finite()) {
            return Err(bad("`actions` holds a value that is not finite".into()));
        }
        let actions = kept.map(|v| v.clamp(-1.0, 1.0)).collect();
        Ok(PolicyChunk { actions, features: None })
    }

    fn describe(&self) -> String {
        remote_description(&self.url, self.shape)
    }
}

fn remote_description(url: &str, s: PolicyShape) -> String {
    format!("the policy server {url} ({} px, {} rows, {} executed)", s.image, s.horizon, s.execute)
}

/// A policy server in place of the learned carrier (`bas sim carrier-report`, `bas eval`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
#[serde(default)]
pub struct RemotePolicyOptions {
    /// An openpi policy server (ws://HOST:PORT) to run instead of --carrier: each query sends
    /// observation/image, observation/wrist_image, observation/state and prompt, as openpi's
    /// LIBERO client does, and runs the first --execute rows of the answer's `actions`.
    #[cfg_attr(feature = "cli", arg(long))]
    pub policy: Option<String>,
    /// With --policy: the side of the rendered views, px (openpi's LIBERO client sends 224).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 224))]
    pub policy_image: usize,
    /// With --policy: the rows kept of each answer (an answer with fewer is refused).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 10))]
    pub policy_horizon: usize,
    /// With --policy: seconds to wait for each answer.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = DEFAULT_POLICY_TIMEOUT.as_secs_f64()))]
    pub policy_timeout: f64,
}

/// Rows executed per query of a policy server unless --execute says (openpi's LIBERO client: 5).
pub const DEFAULT_REMOTE_EXECUTE: usize = 5;

impl Default for RemotePolicyOptions {
    fn default() -> Self {
        Self {
            policy: None,
            policy_image: 224,
            policy_horizon: 10,
            policy_timeout: DEFAULT_POLICY_TIMEOUT.as_secs_f64(),
        }
    }
}

impl RemotePolicyOptions {
    /// The carrier in `carrier`, or the policy server where --policy names one; `execute` is
    /// --execute (default: the carrier's own, or `DEFAULT_REMOTE_EXECUTE`).
    pub fn source(&self, carrier: &Path, execute: Option<usize>) -> Result<PolicySource, ActError> {
        let Some(url) = &self.policy else {
            return Ok(PolicySource::Carrier { dir: carrier.to_path_buf(), execute });
        };
        if !(self.policy_timeout.is_finite() && self.policy_timeout > 0.0) {
            return Err(ActError::Options(format!(
                "--policy-timeout {}: expected seconds above 0",
                self.policy_timeout
            )));
        }
        let shape = PolicyShape {
            image: self.policy_image,
            horizon: self.policy_horizon,
            execute: execute.unwrap_or(DEFAULT_REMOTE_EXECUTE),
            wrist: true,
        };
        let timeout = Duration::from_secs_f64(self.policy_timeout);
        Ok(PolicySource::Remote { url: url.clone(), shape, timeout })
    }
}

/// Where a campaign's or a report's policy comes from; each worker opens its own.
#[derive(Clone, Debug)]
pub enum PolicySource {
    /// A learned carrier's directory, optionally executing another number of rows.
    Carrier { dir: PathBuf, execute: Option<usize> },
    /// An openpi policy server.
    Remote { url: String, shape: PolicyShape, timeout: Duration },
}

impl PolicySource {
    /// What a plan records of it (the carrier's directory is hashed with the plan's files).
    pub fn settings(&self) -> serde_json::Value {
        match self {
            PolicySource::Carrier { dir, .. } => serde_json::json!(dir),
            PolicySource::Remote { url, shape, timeout } => serde_json::json!({
                "url": url, "image": shape.image, "horizon": shape.horizon,
                "execute": shape.execute, "timeout_s": timeout.as_secs_f64(),
            }),
        }
    }

    /// What the policy reads and returns, and what it is, without connecting to a server (a
    /// carrier is loaded: its directory is checked too).
    pub fn shape_and_description(&self) -> Result<(PolicyShape, String), ActError> {
        Ok(match self {
            PolicySource::Carrier { dir, execute } => {
                let c = Carrier::load_executing(dir, *execute)?;
                (Policy::shape(&c), c.describe())
            }
            PolicySource::Remote { url, shape, .. } => (*shape, remote_description(url, *shape)),
        })
    }

    pub fn open(&self) -> Result<Box<dyn Policy>, ActError> {
        Ok(match self {
            PolicySource::Carrier { dir, execute } => {
                Box::new(Carrier::load_executing(dir, *execute)?)
            }
            PolicySource::Remote { url, shape, timeout } => {
                Box::new(RemotePolicy::connect(url, *shape, *timeout)?)
            }
        })
    }
}
