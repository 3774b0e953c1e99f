//! `ntr gen-data`: its flags (the world's size and seed, `--preset benchmark`) and its summary.
use ntr::world::gen::{
    generate_dataset, write_scene, BENCHMARK_SAMPLES_PER_SCENE, BENCHMARK_SAMPLE_INTERVAL,
    BENCHMARK_SCENES, DEFAULT_SCENES, DEFAULT_SEED,
};
use ntr::world::WorldConfig;
use ntr::Result;
use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone)]
pub struct GenArgs {
    /// Output directory (gets train/, val/, test/ and dataset.json)
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenes (about 10% each go to val and test)
    #[arg(long, default_value_t = DEFAULT_SCENES)]
    pub scenes: usize,
    #[arg(long, default_value_t = DEFAULT_SEED)]
    pub seed: u64,
    #[arg(long, default_value_t = 4)]
    pub cameras: usize,
    #[arg(long, default_value_t = 224)]
    pub width: u32,
    #[arg(long, default_value_t = 128)]
    pub height: u32,
    /// Expert poses per trajectory
    #[arg(long, default_value_t = 10)]
    pub horizon: usize,
    /// Seconds between expert poses
    #[arg(long, default_value_t = 0.5)]
    pub dt: f32,
    #[arg(long, default_value_t = 4)]
    pub samples_per_scene: usize,
    /// Seconds between a scene's samples (rounded to the 0.1 s planning grid)
    #[arg(long, default_value_t = 1.0)]
    pub sample_interval: f32,
    /// Worker threads (0: all cores)
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// A named dataset size; sets --scenes, --samples-per-scene and --sample-interval
    /// (`benchmark`: 420 logs of 20 samples 1 s apart; 336 train / 42 val / 42 test scenes)
    #[arg(long, value_enum)]
    pub preset: Option<Preset>,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preset {
    Benchmark,
}

impl GenArgs {
    pub fn world(&self) -> WorldConfig {
        WorldConfig {
            cameras: self.cameras,
            width: self.width,
            height: self.height,
            horizon: self.horizon,
            dt: self.dt,
            samples_per_scene: self.samples_per_scene,
            sample_interval: self.sample_interval,
            ..WorldConfig::default()
        }
    }
}

/// `ntr gen-data`.
pub fn run(args: &GenArgs) -> Result<i32> {
    let mut args = args.clone();
    if args.preset == Some(Preset::Benchmark) {
        args.scenes = BENCHMARK_SCENES;
        args.samples_per_scene = BENCHMARK_SAMPLES_PER_SCENE;
        args.sample_interval = BENCHMARK_SAMPLE_INTERVAL;
    }
    let cfg = args.world();
    let s = generate_dataset(
        &args.out,
        args.scenes,
        args.seed,
        &cfg,
        args.threads,
        true,
        &write_scene,
    )?;
    println!(
        "wrote {} scenes / {} samples (train {}, val {}, test {}) to {} in {:.1} s; {} scenes re-drew their world ({} re-draws)",
        s.scenes,
        s.samples,
        s.per_split[0],
        s.per_split[1],
        s.per_split[2],
        s.root.display(),
        s.seconds,
        s.redrawn_scenes,
        s.redraws
    );
    let b = &s.behaviours;
    let shares: Vec<String> = b
        .named()
        .iter()
        .map(|(name, n)| {
            format!(
                "{name} {n} ({:.1}%)",
                100.0 * *n as f64 / b.samples.max(1) as f64
            )
        })
        .collect();
    println!("samples showing: {}", shares.join(", "));
    Ok(0)
}
