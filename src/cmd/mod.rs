pub mod bench;
pub mod calibrate;
#[cfg(feature = "sim")]
pub mod carrier;
#[cfg(feature = "sim")]
pub mod demo;
#[cfg(feature = "sim")]
pub mod eval;
#[cfg(feature = "torch-import")]
pub mod import;
pub mod info;
pub mod piper;
pub mod proxy;
#[cfg(feature = "sim")]
pub mod report;
pub mod serve;
#[cfg(feature = "sim")]
pub mod shard;
#[cfg(feature = "sim")]
pub mod sim;
pub mod synth;
pub mod train;

/// Writes JSON pretty-printed, naming the file on failure.
pub fn write_json(path: &std::path::Path, value: &impl serde::Serialize) -> anyhow::Result<()> {
    use anyhow::Context;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let text = serde_json::to_string_pretty(value)?;
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}
