use anyhow::{Result, anyhow};
use bas_core::records;
use bas_core::synth::{SHAPES, SynthConfig, generate, named_shape};
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum RecordsCommand {
    /// Synthetic triplet records of a stale carrier (see bas_core::synth for the model).
    Synth(SynthArgs),
    /// Validate a records file and print its shape and sha256.
    Check { path: PathBuf },
}

#[derive(Args, Clone, Debug)]
pub struct SynthArgs {
    #[arg(long)]
    pub out: PathBuf,
    /// Scene states, one record each.
    #[arg(long, default_value_t = 400)]
    pub states: usize,
    /// step (1x7), pi05 (10x7), oft (8x7), pi0 (50x7)
    #[arg(long, default_value = "step")]
    pub shape: String,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Leave out break_expert_action.
    #[arg(long)]
    pub no_break_expert: bool,
}

impl SynthArgs {
    pub fn config(&self) -> Result<SynthConfig> {
        let (h, _) = named_shape(&self.shape)
            .ok_or_else(|| anyhow!("unknown shape `{}`, expected one of: {SHAPES}", self.shape))?;
        let cfg = SynthConfig {
            states: self.states,
            horizon: h,
            seed: self.seed,
            break_expert: !self.no_break_expert,
            ..SynthConfig::default()
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

pub fn run(c: RecordsCommand) -> Result<()> {
    match c {
        RecordsCommand::Synth(a) => {
            let recs = generate(&a.config()?);
            records::save(&recs, &a.out)?;
            eprintln!(
                "wrote {} records ({} values each) to {}",
                recs.len(),
                recs[0].clean_base_action.len(),
                a.out.display()
            );
        }
        RecordsCommand::Check { path } => {
            let set = records::RecordSet::load(&path)?;
            let count = |s| set.split(s).len();
            println!(
                "{}: {} records (train {}, val {}, test {}), {} values each, sha256 {}",
                path.display(),
                set.records.len(),
                count(records::Split::Train),
                count(records::Split::Val),
                count(records::Split::Test),
                set.action_dim,
                set.sha256
            );
        }
    }
    Ok(())
}
