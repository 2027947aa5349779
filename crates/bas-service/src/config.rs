//! What `bas serve` runs with: the `--config` TOML file (the same keys as the flags, plus a
//! `[gate]` table), merged under the flags and over the defaults, and the served checkpoint (a
//! directory, or the default checkpoint embedded in the binary).

use crate::{Result, ServerConfig, ServiceError, WaitStrategy};
use bas_core::checkpoint::{Checkpoint, META_FILE};
use bas_gate::{Calibrator, GateConfig};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// The embedded default checkpoint (assets/default-checkpoint; docs/service.md says how it was made).
const DEFAULT_META: &[u8] = include_bytes!("../../../assets/default-checkpoint/calibrator.json");
const DEFAULT_WEIGHTS: &[u8] =
    include_bytes!("../../../assets/default-checkpoint/calibrator.safetensors");
pub const DEFAULT_SERVICE: &str = "bas/calibrate";

/// Every setting, each optional: a `--config` file, or the flags (which win when merged).
#[derive(Deserialize, Default, Debug, Clone)]
#[serde(deny_unknown_fields)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct ServeFile {
    /// Checkpoint directory (default: the embedded default checkpoint).
    #[cfg_attr(feature = "cli", arg(long))]
    pub checkpoint: Option<PathBuf>,
    /// iceoryx2 service name.
    #[cfg_attr(feature = "cli", arg(long))]
    pub service: Option<String>,
    /// Clients served at once; more are refused.
    #[cfg_attr(feature = "cli", arg(long))]
    pub max_clients: Option<usize>,
    /// spin | event | hybrid | cadence | warm
    #[cfg_attr(feature = "cli", arg(long))]
    pub wait: Option<String>,
    /// Hybrid: how long to spin after a request before blocking (microseconds; default 20, and
    /// 500 under cadence).
    #[cfg_attr(feature = "cli", arg(long))]
    pub spin_window_us: Option<u64>,
    /// Longest block between checks for stop and reload (milliseconds).
    #[cfg_attr(feature = "cli", arg(long))]
    pub poll_ms: Option<u64>,
    /// Largest request payload accepted, bytes: 4 KiB ..= 1 GiB, default 16 MiB.
    #[cfg_attr(feature = "cli", arg(long))]
    pub max_request_bytes: Option<usize>,
    /// lambda of the core (finite, >= 0).
    #[cfg_attr(feature = "cli", arg(long))]
    pub residual_scale: Option<f32>,
    #[cfg_attr(feature = "cli", arg(long))]
    pub minilm_dir: Option<PathBuf>,
    /// The `[gate]` table (a file only).
    #[cfg_attr(feature = "cli", arg(skip))]
    pub gate: Option<GateConfig>,
}

/// Everything `bas serve` runs with, after flags, file and defaults are merged.
#[derive(Clone, Debug)]
pub struct ServeSettings {
    pub checkpoint: Option<PathBuf>,
    pub server: ServerConfig,
    pub max_request_bytes: usize,
    pub residual_scale: f32,
    pub minilm_dir: Option<PathBuf>,
    pub gate: GateConfig,
}

impl ServeFile {
    /// Reads a `--config` file; unknown keys are refused, the gate table is validated.
    pub fn load(path: &Path) -> Result<ServeFile> {
        let file: ServeFile = read_toml(path)?;
        if let Some(g) = &file.gate {
            g.validate()?;
        }
        Ok(file)
    }

    /// The `[gate]` table of a serve config file, ignoring its other keys (the reference's
    /// gate when there is no file).
    pub fn gate_of(path: Option<&Path>) -> Result<GateConfig> {
        #[derive(Deserialize)]
        struct GateOnly {
            #[serde(default)]
            gate: GateConfig,
        }
        let Some(p) = path else { return Ok(GateConfig::default()) };
        let f: GateOnly = read_toml(p)?;
        f.gate.validate()?;
        Ok(f.gate)
    }

    /// `self` where set, else `under`.
    pub fn over(self, under: ServeFile) -> ServeFile {
        ServeFile {
            checkpoint: self.checkpoint.or(under.checkpoint),
            service: self.service.or(under.service),
            max_clients: self.max_clients.or(under.max_clients),
            wait: self.wait.or(under.wait),
            spin_window_us: self.spin_window_us.or(under.spin_window_us),
            poll_ms: self.poll_ms.or(under.poll_ms),
            max_request_bytes: self.max_request_bytes.or(under.max_request_bytes),
            residual_scale: self.residual_scale.or(under.residual_scale),
            minilm_dir: self.minilm_dir.or(under.minilm_dir),
            gate: self.gate.or(under.gate),
        }
    }

    /// The defaults filled in and the limits checked.
    ///
    /// Hybrid spins 20 µs after a request: enough for a client's next call back to back (Python's
    /// gap between two calls is 5-10 µs), and a longer spin makes the *next* wake-up slower at a
    /// robot's cadence (50 ms ticks, 2-core AMD EPYC VM, bas_py client: p50 850 µs after a 500 µs
    /// spin, 410 after 50, 320 after 20; docs/performance.md). Cadence keeps 500 µs, what it was
    /// measured with.
    pub fn settings(self) -> Result<ServeSettings> {
        let wait: WaitStrategy = self.wait.unwrap_or_else(|| "hybrid".into()).parse()?;
        let max_clients = self.max_clients.unwrap_or(16);
        if !(1..=256).contains(&max_clients) {
            return Err(ServiceError::Config(format!(
                "max_clients {max_clients}: expected 1..=256"
            )));
        }
        let max_request_bytes = self.max_request_bytes.unwrap_or(DEFAULT_MAX_REQUEST_BYTES);
        if !(MIN_REQUEST_BYTES..=MAX_REQUEST_BYTES).contains(&max_request_bytes) {
            let b = crate::error::bytes;
            return Err(ServiceError::Config(format!(
                "max_request_bytes {} ({}): expected {} ..= {} (a smaller limit refuses even a \
                 chunk with its instruction)",
                max_request_bytes,
                b(max_request_bytes),
                b(MIN_REQUEST_BYTES),
                b(MAX_REQUEST_BYTES)
            )));
        }
        Ok(ServeSettings {
            checkpoint: self.checkpoint,
            server: ServerConfig {
                service: self.service.unwrap_or_else(|| DEFAULT_SERVICE.into()),
                max_clients,
                wait,
                spin_window: Duration::from_micros(self.spin_window_us.unwrap_or(
                    if wait == WaitStrategy::Cadence {
                        CADENCE_SPIN_WINDOW_US
                    } else {
                        HYBRID_SPIN_WINDOW_US
                    },
                )),
                poll_interval: Duration::from_millis(self.poll_ms.unwrap_or(100).max(1)),
            },
            max_request_bytes,
            residual_scale: self.residual_scale.unwrap_or(1.0),
            minilm_dir: self.minilm_dir,
            gate: self.gate.unwrap_or_default(),
        })
    }
}

/// A serve config file parsed as `T`; errors name the file.
fn read_toml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|source| ServiceError::Io {
        what: format!("reading {}", path.display()),
        source,
    })?;
    toml::from_str(&text)
        .map_err(|e| ServiceError::Config(format!("{}: invalid serve config: {e}", path.display())))
}

impl ServeSettings {
    /// What the server reports about itself (`bas info`), with its checkpoint's description.
    pub fn info(&self, checkpoint: serde_json::Value) -> crate::ServerInfo {
        crate::ServerInfo {
            protocol_version: crate::wire::PROTOCOL_VERSION,
            service: self.server.service.clone(),
            checkpoint,
            modes: bas_gate::calibrator::MODES.iter().map(|m| m.as_str()).collect(),
            gate: self.gate.clone(),
            max_clients: self.server.max_clients,
            max_request_bytes: self.max_request_bytes,
            wait: self.server.wait.as_str().to_string(),
            bas_version: env!("CARGO_PKG_VERSION"),
        }
    }

    /// The calibrator these settings serve, and what `bas info` says about its checkpoint.
    pub fn calibrator(&self) -> Result<(Arc<Calibrator>, serde_json::Value)> {
        let (ckpt, info) = load_checkpoint(self.checkpoint.as_deref())?;
        let cal = Calibrator::new(ckpt, self.minilm_dir.as_deref(), self.gate.clone())?
            .with_residual_scale(self.residual_scale)?;
        Ok((Arc::new(cal), info))
    }
}

/// The served checkpoint, from its directory or the embedded default, and its description
/// (source, a short id of its metadata, shapes, encoder, action space, provenance).
pub fn load_checkpoint(dir: Option<&Path>) -> Result<(Checkpoint, serde_json::Value)> {
    let (meta, ckpt, source) = match dir {
        Some(d) => {
            let path = d.join(META_FILE);
            let meta = std::fs::read(&path).map_err(|source| ServiceError::Io {
                what: format!("reading {}", path.display()),
                source,
            })?;
            (meta, Checkpoint::load(d)?, d.display().to_string())
        }
        None => (
            DEFAULT_META.to_vec(),
            Checkpoint::from_bytes(DEFAULT_META, DEFAULT_WEIGHTS, Path::new("<embedded default>"))?,
            "embedded default".to_string(),
        ),
    };
    let m = &ckpt.meta;
    let info = serde_json::json!({
        "source": source,
        "id": &bas_core::records::sha256_hex(&meta)[..16],
        "layout": m.layout,
        "action_dim": m.action_dim,
        "feature_dim": m.feature_dim,
        "hidden_dim": m.hidden_dim,
        "delta_scale": m.delta_scale,
        "encoder": m.encoder.id(),
        "action_space": m.action_space,
        "action_normalization": m.action_normalization,
        "provenance": m.provenance,
    });
    Ok((ckpt, info))
}

/// `--max-request-bytes`: its default and the range accepted.
pub const DEFAULT_MAX_REQUEST_BYTES: usize = 16 << 20;
pub const MIN_REQUEST_BYTES: usize = 4 << 10;
pub const MAX_REQUEST_BYTES: usize = 1 << 30;

const HYBRID_SPIN_WINDOW_US: u64 = 20;
const CADENCE_SPIN_WINDOW_US: u64 = 500;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_win_over_the_file_and_defaults_fill_the_rest() {
        let file =
            ServeFile { service: Some("bas/file".into()), poll_ms: Some(5), ..Default::default() };
        let flags = ServeFile { service: Some("bas/flag".into()), ..Default::default() };
        let s = flags.over(file).settings().unwrap();
        assert_eq!(s.server.service, "bas/flag");
        assert_eq!(s.server.poll_interval, Duration::from_millis(5));
        assert_eq!(
            (s.server.max_clients, s.max_request_bytes, s.residual_scale),
            (16, 16 << 20, 1.0)
        );
        let e = ServeFile { max_clients: Some(0), ..Default::default() }.settings().unwrap_err();
        assert!(e.to_string().contains("max_clients 0: expected 1..=256"), "{e}");
        // A request limit of 0 refused every request, `bas info` included.
        for n in [0, 4095, (1 << 30) + 1] {
            let f = ServeFile { max_request_bytes: Some(n), ..Default::default() };
            let e = f.settings().unwrap_err().to_string();
            assert!(
                e.contains(&format!("max_request_bytes {n} ("))
                    && e.contains("expected 4 KiB ..= 1 GiB"),
                "{e}"
            );
        }
        let f = ServeFile { max_request_bytes: Some(4096), ..Default::default() };
        assert_eq!(f.settings().unwrap().max_request_bytes, 4096);
        // The spin window's default follows the wait; a value given is kept.
        let window = |wait: &str, us: Option<u64>| {
            let f = ServeFile { wait: Some(wait.into()), spin_window_us: us, ..Default::default() };
            f.settings().unwrap().server.spin_window
        };
        assert_eq!(window("hybrid", None), Duration::from_micros(20));
        assert_eq!(window("cadence", None), Duration::from_micros(500));
        assert_eq!(window("hybrid", Some(300)), Duration::from_micros(300));
    }

    #[test]
    fn a_config_file_with_an_unknown_key_is_refused_by_name() {
        let p = std::env::temp_dir().join(format!("bas-serve-config-{}.toml", std::process::id()));
        std::fs::write(&p, "service = \"bas/x\"\nbogus = 1\n").unwrap();
        let e = ServeFile::load(&p).unwrap_err().to_string();
        assert!(e.contains("invalid serve config") && e.contains("bogus"), "{e}");
        // gate_of reads the [gate] table only and ignores the other keys.
        assert_eq!(ServeFile::gate_of(Some(&p)).unwrap(), GateConfig::default());
        std::fs::remove_file(&p).unwrap();
        let (_, info) = load_checkpoint(None).unwrap();
        assert_eq!(info["source"], "embedded default");
    }

    /// The gate configurations the README and the reproduction scripts name load as written.
    #[test]
    fn the_shipped_serve_configs_load_and_say_what_they_change() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/serve");
        let gate = |name: &str| ServeFile::load(&dir.join(name)).unwrap().gate.unwrap();
        assert_eq!(gate("gate-chunks.toml").kappa_sem, GateConfig::default().kappa_sem);
        assert_eq!(gate("probe-always.toml").alpha, 1.0);
        let action = gate("gate-action.toml");
        assert_eq!((action.kappa_act, action.alpha, action.horizon), (0.083, 0.25, 8.0));
        // Always open: no phase limit, the visual factor saturated, the semantic factor 1.
        let blend = gate("blend-action-gap.toml");
        assert_eq!((blend.kappa_act, blend.alpha), (0.083, 1.0));
        assert!(blend.horizon >= 1e6 && blend.kappa_vis <= 1e-9 && blend.kappa_sem >= 1e9);
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 4, "a new config gets a line here");
    }
}
