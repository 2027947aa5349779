use anyhow::Result;
use bas_core::records::RecordSet;
use bas_core::train::{TrainOptions, train_to};
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Clone, Debug)]
pub struct TrainArgs {
    /// Triplet records (reference JSON format).
    #[arg(long)]
    pub records: PathBuf,
    /// Checkpoint directory to write.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub options: TrainOptions,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

pub fn run(a: TrainArgs) -> Result<()> {
    let records = RecordSet::load(&a.records)?;
    let bar = (!a.quiet).then(|| {
        let b = indicatif::ProgressBar::new(a.options.epochs as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("train {bar:30} {pos}/{len} epochs  {msg}")
                .expect("static template"),
        );
        b
    });
    let out = train_to(&records, &a.out, &a.options, "bas train", &mut |row| {
        if let Some(b) = &bar {
            b.set_message(format!("train {:.4} val {:.4}", row.train.total, row.val.total));
            b.inc(1);
        }
    })?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    eprintln!(
        "best epoch {} (val loss {:.5}); val break-farther rate {:.3}, gap {:.4}; wrote {}",
        out.best_epoch,
        out.best_val_loss_total,
        out.val_metrics.break_gt_control_rate_clean_ref,
        out.val_metrics.mean_clean_ref_gap,
        a.out.display()
    );
    Ok(())
}
