//! `ntr pretrain`: the backbone's pretraining with the flags' overrides.
use ntr::model::Config;
use ntr::train::pretrain::{pretrain, DEFAULT_LR, DEFAULT_STEPS};
use ntr::Result;
use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone)]
pub struct PretrainArgs {
    /// A preset (`small`, `vit-s14`) or a TOML file.
    #[arg(long, default_value = "small")]
    pub config: String,
    /// Where the backbone is written (safetensors, timm names); the log goes beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// Optimizer steps.
    #[arg(long, default_value_t = DEFAULT_STEPS)]
    pub steps: usize,
    /// Data directory with train/val splits (default: the config's, else the embedded dataset).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Samples per batch (overrides the config).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Peak learning rate (replaces the config's `train.lr`, which is for adaptation).
    #[arg(long, default_value_t = DEFAULT_LR)]
    pub lr: f32,
}

/// `ntr pretrain`.
pub fn run(args: &PretrainArgs) -> Result<i32> {
    let mut cfg = Config::load(&args.config)?;
    if let Some(b) = args.batch {
        cfg.train.batch_size = b;
    }
    cfg.train.lr = args.lr;
    cfg.validate()?;
    // Ctrl-C: finish the step, write the backbone, exit 0 (a second Ctrl-C kills as usual)
    let stop = super::stop_on_ctrl_c("writing the backbone after this step");
    let s = pretrain(
        &cfg,
        &args.out,
        args.steps,
        args.data.as_deref(),
        true,
        Some(&stop),
    )?;
    if s.interrupted {
        println!(
            "pretrain: interrupted after {} of {} steps, train loss {:.4} -> {:.4}; wrote {} backbone tensors to {} (log {})",
            s.steps,
            args.steps,
            s.first_loss,
            s.last_loss,
            s.tensors,
            args.out.display(),
            s.log.display()
        );
        return Ok(0);
    }
    let val = match (s.val_loss, s.baseline_val_loss) {
        (Some(o), Some(b)) => {
            format!("; val loss {o:.4} (constant mean-fraction predictor {b:.4})")
        }
        _ => String::new(),
    };
    println!(
        "pretrain: {} steps, {:.0} ms/step, train loss {:.4} -> {:.4}{val}; wrote {} backbone tensors to {} (log {})",
        s.steps,
        s.ms_per_step,
        s.first_loss,
        s.last_loss,
        s.tensors,
        args.out.display(),
        s.log.display()
    );
    Ok(0)
}
