//! The plan: tasks x conditions x arms x seeds x episodes, each episode's key and scene seed,
//! and the digests of the files it ran with.

use super::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One arm of a campaign: a name, the mode, and the checkpoint that mode's core uses.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Arm {
    pub name: String,
    pub mode: bas_gate::Mode,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<PathBuf>,
    /// pres with the expert as its gate (`oracle`): the probe view's chunk is executed on exactly
    /// the chunks where its first row is closer to the instruction's expert than a0's, a0
    /// elsewhere: the gate that is always right by the criterion of `false_activation` and
    /// `false_negative` (both 0). Simulation only; a greedy choice per chunk, so not a bound on
    /// what a gate can reach in closed loop.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub oracle_gate: bool,
}

impl Arm {
    /// `MODE`, `NAME=MODE` or `NAME=MODE@CHECKPOINT_DIR` (MODE `oracle`: pres with the expert as
    /// its gate); a mode that uses the core without a checkpoint of its own uses
    /// `default_checkpoint`.
    pub fn parse(s: &str, default_checkpoint: &Path) -> Result<Arm, CampaignError> {
        let (name, rest) = s.split_once('=').unwrap_or((s, s));
        let (mode, ckpt) =
            rest.split_once('@').map_or((rest, None), |(m, c)| (m, Some(PathBuf::from(c))));
        let oracle_gate = mode == "oracle";
        let mode: bas_gate::Mode = if oracle_gate { "pres" } else { mode }
            .parse()
            .map_err(|source| CampaignError::Arm { arm: s.to_string(), source })?;
        let checkpoint = match mode {
            bas_gate::Mode::Frozen => None,
            _ => Some(ckpt.unwrap_or_else(|| default_checkpoint.to_path_buf())),
        };
        Ok(Arm { name: name.to_string(), mode, checkpoint, oracle_gate })
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Plan {
    pub tasks: Vec<String>,
    pub conditions: Vec<String>,
    pub arms: Vec<Arm>,
    pub seeds: Vec<u64>,
    pub episodes: usize,
    /// Everything else an episode depends on (carrier, probe, mask, gate), compared on resume.
    #[serde(default)]
    pub settings: serde_json::Value,
    /// How scene seeds are made from (seed, episode); plans written before this field are legacy.
    #[serde(default)]
    pub scene_seeds: SceneSeeds,
    /// The sha256 of each file the episodes depend on (the carrier's and every checkpoint's
    /// files, by path): resuming against a changed file is refused.
    #[serde(default)]
    pub files: BTreeMap<String, String>,
}

/// How a key's scene seed is made from its (seed, episode).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SceneSeeds {
    /// `seed * 1000 + episode`: repeats once episodes reach 1000 (seed 7 episode 1000 is seed 8
    /// episode 0). Kept so campaigns written with it resume on the same scenes.
    #[default]
    Legacy,
    /// `seed * 2^32 + episode`: distinct for every seed and episode below 2^32.
    Wide,
}

/// The sha256 over the regular files directly in `dir` (names and bytes, in name order): what
/// identifies a carrier or checkpoint directory's contents.
pub fn digest_dir(dir: &Path) -> Result<String, CampaignError> {
    use sha2::{Digest, Sha256};
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| file_err(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    names.sort();
    let mut h = Sha256::new();
    for p in &names {
        let bytes = std::fs::read(p).map_err(|e| file_err(p, e))?;
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        h.update((name.len() as u64).to_le_bytes());
        h.update(name.as_bytes());
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// One episode of the plan. Its scene seed depends only on (seed, episode) (`Plan::scene_seed`),
/// so every condition and arm meets the same initial states (a paired design).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Key {
    pub task: String,
    pub condition: String,
    /// The arm's name.
    pub arm: String,
    pub seed: u64,
    pub episode: usize,
}

impl std::fmt::Display for Key {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "episode (task {}, condition {}, arm {}, seed {}, episode {})",
            self.task, self.condition, self.arm, self.seed, self.episode
        )
    }
}

impl Plan {
    pub fn scene_seed(&self, key: &Key) -> u64 {
        match self.scene_seeds {
            SceneSeeds::Legacy => key.seed * 1000 + key.episode as u64,
            SceneSeeds::Wide => (key.seed << 32) | key.episode as u64,
        }
    }

    /// Wide scene seeds need seeds and episodes below 2^32.
    pub fn validate(&self) -> Result<(), CampaignError> {
        if self.scene_seeds == SceneSeeds::Wide {
            if let Some(&seed) = self.seeds.iter().find(|&&s| s >= 1 << 32) {
                return Err(CampaignError::SeedTooLarge { seed });
            }
            if self.episodes as u64 >= 1 << 32 {
                return Err(CampaignError::TooManyEpisodes { episodes: self.episodes });
            }
        }
        Ok(())
    }

    /// Refuses `now` unless it is this plan again: the same tasks, conditions, arms, seeds,
    /// episodes and settings, and the same sha256 for every file this plan recorded (plans from
    /// before digests were recorded have none to compare). `dir` names the campaign in errors.
    pub fn check_same(&self, now: &Plan, dir: &Path) -> Result<(), CampaignError> {
        let differ: Vec<&str> = [
            ("tasks", self.tasks != now.tasks),
            ("conditions", self.conditions != now.conditions),
            ("arms", self.arms != now.arms),
            ("seeds", self.seeds != now.seeds),
            ("episodes", self.episodes != now.episodes),
            ("settings", self.settings != now.settings),
        ]
        .iter()
        .filter(|(_, d)| *d)
        .map(|(n, _)| *n)
        .collect();
        if !differ.is_empty() {
            return Err(CampaignError::OtherPlan {
                path: dir.display().to_string(),
                what: differ.join(", "),
            });
        }
        for (file, was) in &self.files {
            if let Some(now) = now.files.get(file).filter(|now| *now != was) {
                return Err(CampaignError::Changed {
                    path: dir.display().to_string(),
                    file: file.clone(),
                    was: was.clone(),
                    now: now.clone(),
                });
            }
        }
        Ok(())
    }

    /// Whether `key` is one of this plan's episodes (`keys` holds it).
    pub fn has(&self, key: &Key) -> bool {
        self.tasks.contains(&key.task)
            && self.conditions.contains(&key.condition)
            && self.arms.iter().any(|t| t.name == key.arm)
            && self.seeds.contains(&key.seed)
            && key.episode < self.episodes
    }

    pub fn keys(&self) -> Vec<Key> {
        let mut keys = Vec::new();
        for episode in 0..self.episodes {
            for &seed in &self.seeds {
                for task in &self.tasks {
                    for condition in &self.conditions {
                        for arm in &self.arms {
                            keys.push(Key {
                                task: task.clone(),
                                condition: condition.clone(),
                                arm: arm.name.clone(),
                                seed,
                                episode,
                            });
                        }
                    }
                }
            }
        }
        keys
    }
}
