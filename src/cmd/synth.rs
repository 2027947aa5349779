use anyhow::Result;
use bas_core::records;
use bas_core::synth::{SynthOptions, generate};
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
    #[command(flatten)]
    pub options: SynthOptions,
}

pub fn run(c: RecordsCommand) -> Result<()> {
    match c {
        RecordsCommand::Synth(a) => {
            let recs = generate(&a.options.config()?);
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
