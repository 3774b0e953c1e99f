//! The `ntr` command line.
mod cli;

use clap::{Parser, Subcommand};
use ntr::device::{self, DeviceOptions};

#[derive(Parser)]
#[command(
    name = "ntr",
    version,
    about = "Train end-to-end driving planners with Neural Token Reconstruction on any GPU"
)]
struct Cli {
    /// Backend: vulkan, metal, dx12, gl or all [env: NTR_BACKEND]
    #[arg(long, global = true, env = "NTR_BACKEND")]
    backend: Option<String>,
    /// Use the first adapter whose name contains this [env: NTR_ADAPTER]
    #[arg(long, global = true, env = "NTR_ADAPTER")]
    adapter: Option<String>,
    /// Only accept a software adapter (lavapipe) [env: NTR_SOFTWARE]
    #[arg(long, global = true)]
    software: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print the adapter ntr picks, its limits and the adapters it can see.
    Info,
    /// Generate a synthetic driving dataset (MCAP, train/val/test splits).
    GenData(cli::gen_data::GenArgs),
    /// Summarise an MCAP file or directory as driving samples; exit 1 if unusable.
    DataInfo(cli::data_info::DataInfoArgs),
    /// One training step on one batch, written as a safetensors file (parameters, gradients,
    /// batch, losses, the AdamW and EMA step) for checking against another implementation.
    GradDump(cli::grad_dump::GradDumpArgs),
    /// Train a model (an arm of the ablation) with progress, a JSONL log and checkpoints.
    Train(cli::train::TrainArgs),
    /// Evaluate a training checkpoint's planner on a split (ADE, FDE, RFS, PDMS) next to a
    /// constant-velocity baseline and the expert; prints a table and writes a JSON report.
    Eval(cli::eval::EvalArgs),
    /// Scene-token diagnostics of a training checkpoint on a split (similarity and effective
    /// rank per camera), the scene tokens' last-block attention over the image patches and
    /// top-down views of the proposals; prints a table, writes diagnose.json and PNGs.
    Diagnose(cli::diagnose::DiagnoseArgs),
    /// Run a training checkpoint's planner over every sample of an MCAP log and write a copy
    /// of the log with the plans added as Foxglove topics (/ntr/plan/selected, /ntr/plan/proposals,
    /// /ntr/plan/scores).
    Plan(cli::plan::PlanArgs),
    /// Pretrain the config's ViT backbone on the synthetic images (per-patch semantic mask
    /// fractions) and write it with timm names for `backbone = "..."` in `[model]`.
    Pretrain(cli::pretrain::PretrainArgs),
    /// The paper's core ablation: train the five arms (same seed, data and budget; resumable),
    /// evaluate each (RFS, ADE, PDMS, scene-token rank and similarity) and write the table,
    /// its JSON and the loss and metric plots.
    Ablate(cli::ablate::AblateArgs),
    /// Check this adapter: each kernel family once against an f64 reference at a small size,
    /// and one training step of the small preset (every pipeline it uses); exit 1 on a failure.
    Selftest {
        /// Run once per backend that has an adapter here (each in its own process).
        #[arg(long)]
        each_backend: bool,
        /// Also write the report as JSON.
        #[arg(long)]
        json: Option<std::path::PathBuf>,
    },
}

/// `ntr selftest --each-backend`: this binary's `selftest` once per backend with an adapter.
fn selftest_each_backend(opts: &DeviceOptions) -> ntr::Result<i32> {
    // each backend on its own: with all of them enabled wgpu lists GL only where nothing
    // else is found
    let mut backends = Vec::new();
    for b in ["vulkan", "metal", "dx12", "gl"] {
        let one = DeviceOptions {
            backend: Some(b.into()),
            adapter: None,
            ..opts.clone()
        };
        if device::enumerate_adapters(&one).is_ok_and(|a| !a.is_empty()) {
            backends.push(b.to_string());
        }
    }
    let exe = std::env::current_exe()
        .map_err(|e| ntr::Error::Io(format!("selftest: this binary's path: {e}")))?;
    let mut failed = Vec::new();
    for b in &backends {
        println!("== backend {b}");
        let status = std::process::Command::new(&exe)
            .args(["selftest", "--backend", b])
            .status()
            .map_err(|e| ntr::Error::Io(format!("selftest: running {}: {e}", exe.display())))?;
        if !status.success() {
            failed.push(b.clone());
        }
    }
    match failed.is_empty() {
        true => println!("selftest passed on {}", backends.join(", ")),
        false => println!("selftest FAILED on {}", failed.join(", ")),
    }
    Ok(i32::from(!failed.is_empty()))
}

fn device_options(cli: &Cli) -> DeviceOptions {
    let env = DeviceOptions::from_env();
    DeviceOptions {
        backend: cli.backend.clone(),
        adapter: cli.adapter.clone(),
        force_software: cli.software || env.force_software,
        quiet: env.quiet,
    }
}

/// The device, with the warm start of the pipelines the last `ntr KIND` compiled.
fn warm_init(opts: &DeviceOptions, kind: &str) -> ntr::Result<()> {
    ntr::kernels::variants::warm_start(device::init(opts)?, kind);
    Ok(())
}

fn run(cli: Cli) -> ntr::Result<i32> {
    let opts = device_options(&cli);
    match cli.command {
        Command::Info => {
            // the listing ignores the name and software filters: it shows what there is
            let opts_seen = DeviceOptions {
                adapter: None,
                force_software: false,
                ..opts.clone()
            };
            let gpu = device::init(&DeviceOptions {
                quiet: true,
                ..opts
            })?;
            println!("adapter: {}", gpu.describe());
            // every adapter the same options can see, the chosen one marked
            println!("adapters:");
            for a in device::enumerate_adapters(&opts_seen)? {
                let i = a.get_info();
                let chosen = i.name == gpu.info.name && i.backend == gpu.info.backend;
                println!(
                    "  {} {} ({:?}, {:?})",
                    if chosen { "*" } else { " " },
                    i.name,
                    i.backend,
                    i.device_type
                );
            }
            println!("driver: {} {}", gpu.info.driver, gpu.info.driver_info);
            println!(
                "limits: storage binding {} MiB, buffer {} MiB, workgroup storage {} KiB, {} invocations, views aligned to {} bytes",
                gpu.limits.max_storage_buffer_binding_size >> 20,
                gpu.limits.max_buffer_size >> 20,
                gpu.limits.max_compute_workgroup_storage_size >> 10,
                gpu.limits.max_compute_invocations_per_workgroup,
                gpu.view_align()
            );
            println!("timestamp queries: {}", gpu.has_timestamps());
            println!("tuning: {:?}", gpu.tuning);
            match gpu.pipeline_cache_file() {
                Some((path, bytes)) => {
                    println!("pipeline cache: {} ({bytes} bytes read)", path.display());
                    // the warm start's lists beside it, one per kind of command
                    for (kind, n) in gpu.warm_start_lists() {
                        println!("  warm start for `{kind}`: {n} pipelines listed");
                    }
                }
                None => println!("pipeline cache: off"),
            }
            Ok(0)
        }
        Command::Selftest {
            each_backend: true, ..
        } => selftest_each_backend(&opts),
        Command::Selftest { json, .. } => {
            device::init(&opts)?;
            let r = ntr::selftest::run()?;
            print!("{}", r.render());
            if let Some(path) = json {
                let text = serde_json::to_string_pretty(&r)
                    .map_err(|e| ntr::Error::Misuse(format!("selftest report: {e}")))?;
                ntr::checkpoint::write_atomic(&path, text.as_bytes())?;
            }
            Ok(i32::from(!r.ok()))
        }
        Command::GenData(args) => cli::gen_data::run(&args),
        Command::DataInfo(args) => cli::data_info::run(&args),
        Command::GradDump(args) => {
            device::init(&opts)?;
            cli::grad_dump::run(&args)
        }
        Command::Train(args) => {
            warm_init(&opts, "train")?;
            cli::train::run(&args)
        }
        Command::Eval(args) => {
            warm_init(&opts, "eval")?;
            cli::eval::run(&args)
        }
        Command::Diagnose(args) => {
            warm_init(&opts, "diagnose")?;
            cli::diagnose::run(&args)
        }
        Command::Plan(args) => {
            warm_init(&opts, "plan")?;
            cli::plan::run(&args)
        }
        Command::Pretrain(args) => {
            warm_init(&opts, "pretrain")?;
            cli::pretrain::run(&args)
        }
        Command::Ablate(args) => {
            warm_init(&opts, "ablate")?;
            cli::ablate::run(&args)
        }
    }
}

fn main() {
    let cli = Cli::parse();
    let result = run(cli);
    device::stop_warm_start();
    match result {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("ntr: {e}");
            std::process::exit(2);
        }
    }
}
