//! The store: `plan.json` and `episodes.jsonl` in a campaign directory, appended as episodes
//! finish and resumed (a torn last line run again, a duplicate or out-of-plan row refused).

use super::*;
use crate::rollout::EpisodeResult;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};

/// A finished episode as stored, one JSON line each: its key and what it did.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Row {
    #[serde(flatten)]
    pub key: Key,
    #[serde(flatten)]
    pub result: EpisodeResult,
}

#[derive(Debug, thiserror::Error)]
pub enum CampaignError {
    #[error("{path}: {message}")]
    File { path: String, message: String },
    #[error(
        "{path}: this directory holds a campaign of another plan ({what} differ); use a new --out or the same plan"
    )]
    OtherPlan { path: String, what: String },
    #[error(
        "{path}: {file} changed since this campaign started (sha256 {was}, now {now}); restore it or use a new --out"
    )]
    Changed { path: String, file: String, was: String, now: String },
    #[error("arm `{arm}`: {source}; expected MODE, NAME=MODE or NAME=MODE@CHECKPOINT")]
    Arm { arm: String, source: bas_gate::GateError },
    #[error("seed {seed}: expected a seed below 2^32")]
    SeedTooLarge { seed: u64 },
    #[error("{episodes} episodes: expected fewer than 2^32")]
    TooManyEpisodes { episodes: usize },
    #[error(
        "{path} line {line}: not a row ({message}); only a torn last line is cut, so nothing was deleted: repair or remove that line"
    )]
    BadLine { path: String, line: usize, message: String },
    #[error(
        "{path} line {line}: {key} is not an episode of this campaign's plan; nothing was deleted: remove that line or use the plan it belongs to"
    )]
    OutOfPlan { path: String, line: usize, key: String },
    #[error(
        "{path} line {line}: a second row for {key} (the first is on line {first}); nothing was deleted: keep one row per episode"
    )]
    Duplicate { path: String, line: usize, first: usize, key: String },
}

/// The campaign directory: `plan.json`, `episodes.jsonl`.
pub struct Store {
    dir: PathBuf,
    file: std::fs::File,
    /// The plan as stored: on resume, the campaign's own (its scene seeding included).
    pub plan: Plan,
    pub rows: Vec<Row>,
}

pub(crate) fn file_err(path: &Path, e: impl std::fmt::Display) -> CampaignError {
    CampaignError::File { path: path.display().to_string(), message: e.to_string() }
}

/// The summary of the campaign in `dir`, recomputed from its `plan.json` and `episodes.jsonl`
/// (or `episodes.jsonl.gz`, a finished campaign's rows as committed), with the meta of its
/// `campaign.json`. The rows are read as [`Store::open`] reads them, without changing the file: a
/// line that does not parse, other than a torn last line (skipped with a warning on stderr), a row
/// outside the plan and a second row for a key are refused with their line number, so every
/// planned episode counts once.
pub fn load_summary(dir: &Path) -> Result<Summary, CampaignError> {
    let plan_path = dir.join("plan.json");
    let text = std::fs::read_to_string(&plan_path).map_err(|e| file_err(&plan_path, e))?;
    let plan: Plan = serde_json::from_str(&text)
        .map_err(|e| file_err(&plan_path, format!("not a campaign plan: {e}")))?;
    let (plain, gz) = (dir.join("episodes.jsonl"), dir.join("episodes.jsonl.gz"));
    let (rows_path, bytes) = if !plain.exists() && gz.exists() {
        let f = std::fs::File::open(&gz).map_err(|e| file_err(&gz, e))?;
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(f), &mut bytes)
            .map_err(|e| file_err(&gz, e))?;
        (gz, bytes)
    } else {
        (plain.clone(), std::fs::read(&plain).map_err(|e| file_err(&plain, e))?)
    };
    let parsed = parse_rows(&rows_path, &bytes, &plan)?;
    if let Some(t) = &parsed.torn {
        eprintln!(
            "{} line {}: torn last line ({}), {} bytes not counted (the file is left as it is)",
            rows_path.display(),
            t.line,
            t.reason,
            bytes.len() - t.start
        );
    }
    let meta = std::fs::read_to_string(dir.join("campaign.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<Summary>(&t).ok())
        .map(|s| s.meta)
        .unwrap_or_default();
    Ok(summarize(&plan, &parsed.rows, meta))
}

/// A rows file read line by line: its rows (each in the plan, each key once) and, when its last
/// line is torn, where that line starts.
struct Parsed {
    rows: Vec<Row>,
    torn: Option<Torn>,
    /// The last row parsed but its newline was never written.
    unterminated: bool,
}

struct Torn {
    /// 1-based line number.
    line: usize,
    /// Byte offset of the torn line.
    start: usize,
    reason: String,
}

/// Reads the rows in `bytes` (the contents of `path`, named in errors). Only the last line may be
/// torn (no newline and not a row, or not a row at all); any other line that is not a row, a row
/// whose key is not in `plan`, and a second row for a key are errors naming their line.
fn parse_rows(path: &Path, bytes: &[u8], plan: &Plan) -> Result<Parsed, CampaignError> {
    let mut first: HashMap<Key, usize> = HashMap::new();
    let (mut start, mut line) = (0, 0);
    let mut out = Parsed { rows: Vec::new(), torn: None, unterminated: false };
    while start < bytes.len() {
        line += 1;
        let (end, next) = match bytes[start..].iter().position(|&b| b == b'\n') {
            Some(i) => (start + i, start + i + 1),
            None => (bytes.len(), bytes.len()),
        };
        let last = next == bytes.len();
        match serde_json::from_slice::<Row>(&bytes[start..end]) {
            Ok(row) => {
                if !plan.has(&row.key) {
                    return Err(CampaignError::OutOfPlan {
                        path: path.display().to_string(),
                        line,
                        key: row.key.to_string(),
                    });
                }
                if let Some(&was) = first.get(&row.key) {
                    return Err(CampaignError::Duplicate {
                        path: path.display().to_string(),
                        line,
                        first: was,
                        key: row.key.to_string(),
                    });
                }
                first.insert(row.key.clone(), line);
                out.rows.push(row);
                out.unterminated = end == bytes.len();
            }
            Err(e) if last => {
                let reason = if end == bytes.len() {
                    format!("no end of line and not a row: {e}")
                } else {
                    format!("not a row: {e}")
                };
                out.torn = Some(Torn { line, start, reason });
            }
            Err(e) => {
                return Err(CampaignError::BadLine {
                    path: path.display().to_string(),
                    line,
                    message: e.to_string(),
                });
            }
        }
        start = next;
    }
    Ok(out)
}

/// Writes `bytes` to a new file beside `path` (`NAME.torn-<unix time>`, a counter added when that
/// exists), synced before it returns its name.
fn keep_copy(path: &Path, bytes: &[u8]) -> Result<PathBuf, CampaignError> {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    for n in 0..1000 {
        let suffix = if n == 0 { String::new() } else { format!(".{n}") };
        let copy = path.with_file_name(format!("{name}.torn-{now}{suffix}"));
        match std::fs::OpenOptions::new().write(true).create_new(true).open(&copy) {
            Ok(mut f) => {
                f.write_all(bytes).and_then(|_| f.sync_all()).map_err(|e| file_err(&copy, e))?;
                return Ok(copy);
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(file_err(&copy, e)),
        }
    }
    Err(file_err(path, format!("no free name {name}.torn-{now}.N for the torn line's copy")))
}

impl Store {
    /// Opens (or starts) the campaign in `dir` for `plan`: a directory holding another plan, or
    /// whose files changed, is refused; rows of this plan already there are kept. Only a torn
    /// last line (a line being written when the campaign was killed) is cut off, its bytes first
    /// copied to `episodes.jsonl.torn-<unix time>` (said on stderr); any other line that is not a
    /// row, a row outside the plan and a second row for a key are refused with their line number,
    /// the file left as it is. A resumed campaign keeps its own scene seeding.
    pub fn open(dir: &Path, plan: &Plan) -> Result<Store, CampaignError> {
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir, e))?;
        let plan_path = dir.join("plan.json");
        let mut stored = plan.clone();
        if plan_path.exists() {
            let text = std::fs::read_to_string(&plan_path).map_err(|e| file_err(&plan_path, e))?;
            let old: Plan = serde_json::from_str(&text).map_err(|e| file_err(&plan_path, e))?;
            old.check_same(plan, dir)?;
            stored = old;
        } else {
            std::fs::write(
                &plan_path,
                serde_json::to_string_pretty(plan).expect("plan serialises"),
            )
            .map_err(|e| file_err(&plan_path, e))?;
        }
        let path = dir.join("episodes.jsonl");
        let parsed = match std::fs::read(&path) {
            Ok(bytes) => {
                let parsed = parse_rows(&path, &bytes, &stored)?;
                if let Some(t) = &parsed.torn {
                    let copy = keep_copy(&path, &bytes[t.start..])?;
                    let f = std::fs::OpenOptions::new()
                        .write(true)
                        .open(&path)
                        .map_err(|e| file_err(&path, e))?;
                    f.set_len(t.start as u64)
                        .and_then(|_| f.sync_all())
                        .map_err(|e| file_err(&path, e))?;
                    eprintln!(
                        "{} line {}: torn last line ({}) cut; its {} bytes are kept in {}",
                        path.display(),
                        t.line,
                        t.reason,
                        bytes.len() - t.start,
                        copy.display()
                    );
                }
                parsed
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                Parsed { rows: Vec::new(), torn: None, unterminated: false }
            }
            Err(e) => return Err(file_err(&path, e)),
        };
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| file_err(&path, e))?;
        if parsed.unterminated {
            // A whole row whose newline was never written: kept, its line ended.
            file.write_all(b"\n").and_then(|_| file.flush()).map_err(|e| file_err(&path, e))?;
        }
        Ok(Store { dir: dir.to_path_buf(), file, plan: stored, rows: parsed.rows })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn done(&self) -> HashSet<Key> {
        self.rows.iter().map(|r| r.key.clone()).collect()
    }

    /// Appends one finished episode, flushed to the file before it counts.
    pub fn append(&mut self, row: Row) -> Result<(), CampaignError> {
        let mut line = serde_json::to_string(&row).expect("rows serialise");
        line.push('\n');
        let path = self.dir.join("episodes.jsonl");
        self.file
            .write_all(line.as_bytes())
            .and_then(|_| self.file.flush())
            .map_err(|e| file_err(&path, e))?;
        self.rows.push(row);
        Ok(())
    }
}
