//! `ntr grad-dump`: one training step written for another implementation to check.
use ntr::checkpoint;
use ntr::model::{Arm, Config, Model};
use ntr::train::dump::write_dump;
use ntr::Result;
use std::path::PathBuf;

/// `ntr grad-dump`.
#[derive(clap::Args, Debug)]
pub struct GradDumpArgs {
    /// A preset (`small`, `vit-s14`) or a TOML file.
    #[arg(long, default_value = "small")]
    pub config: String,
    /// Output safetensors file.
    #[arg(long)]
    pub out: PathBuf,
    /// none, frozen-random, frozen-semantic, ema-random or ema-semantic (default: the config's).
    #[arg(long)]
    pub arm: Option<String>,
    /// Data directory (default: the config's, else the embedded dataset).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Samples in the batch.
    #[arg(long, default_value_t = 2)]
    pub batch: usize,
    /// Dump from a training checkpoint (`step-*.safetensors`): its config, online parameters
    /// and teacher (a trained state, LoRA B no longer zero) instead of a fresh model of
    /// `--config`. The dump's AdamW step still starts from zero moments (t = 1).
    #[arg(long, conflicts_with = "config")]
    pub checkpoint: Option<PathBuf>,
}

pub fn run(args: &GradDumpArgs) -> Result<i32> {
    let ck = args
        .checkpoint
        .as_deref()
        .map(checkpoint::Checkpoint::load)
        .transpose()?;
    let cfg = match &ck {
        Some(ck) => ntr::model::saved::config_of(ck)?,
        None => Config::load(&args.config)?,
    };
    let arm = match &args.arm {
        Some(a) => Arm::parse(a)?,
        None => cfg.train.arm,
    };
    let root = ntr::model::data::data_root(&cfg, args.data.as_deref())?;
    let loader = ntr::model::data::loader(&cfg, &root, "train", args.batch, false)?;
    let hb = loader.epoch(0).next().ok_or_else(|| {
        ntr::Error::Data(format!("grad-dump: no samples under {}", root.display()))
    })??;
    let model = Model::new(&cfg.model, arm, cfg.train.seed)?;
    if let Some(ck) = &ck {
        ntr::model::saved::load_model(ck, &model)?;
        // the checkpoint's teacher where it has one (an arm with reconstruction), else a
        // copy of its online encoder
        model.reset_teacher()?;
        for (t, _) in model.teacher_pairs() {
            let name = format!("teacher.{}", t.name);
            if ck.shape(&name).is_some() {
                ck.load_into(&name, &t.value)?;
            }
        }
    }
    write_dump(&cfg, &model, &hb, &args.out)?;
    println!(
        "grad-dump: arm {}, {} samples, {} trainable tensors -> {}",
        arm.name(),
        hb.batch,
        model.trainable().len(),
        args.out.display()
    );
    Ok(0)
}
