//! `ntr data-info`: its flags; the summary is `ntr::data::info`'s, the blind baselines `ntr::eval::baselines`'.
use ntr::data::info::{inspect, print};
use ntr::data::mcap::ReadOptions;
use ntr::Result;
use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone)]
pub struct DataInfoArgs {
    /// An .mcap file or a directory of them
    pub path: PathBuf,
    /// Messages within this many milliseconds belong to one sample
    #[arg(long, default_value_t = 50.0)]
    pub tolerance_ms: f64,
    /// Expert trajectory poses (0: as stored; a log without stored ones derives 5 s)
    #[arg(long, default_value_t = 0)]
    pub horizon: usize,
    /// Spacing of the expert trajectory poses in seconds
    #[arg(long, default_value_t = 0.5)]
    pub dt: f32,
    /// Only these cameras, in this order (comma separated)
    #[arg(long, value_delimiter = ',')]
    pub cameras: Vec<String>,
    /// Instead of the summary: ADE and PDMS of blind baselines (constant velocity, ridge on
    /// ego state + command) and of the expert on PATH, a split directory
    #[arg(long)]
    pub baselines: bool,
    /// Training split the ridge baseline is fit on (default: PATH's sibling `train`)
    #[arg(long)]
    pub train: Option<PathBuf>,
}

impl DataInfoArgs {
    /// The split the ridge baseline is fit on: `--train`, else PATH's sibling `train`.
    pub fn baseline_train(&self) -> PathBuf {
        self.train.clone().unwrap_or_else(|| {
            self.path
                .parent()
                .map_or_else(|| PathBuf::from("train"), |p| p.join("train"))
        })
    }
}

/// The summary (or the baselines); exit status 0 when the data is usable, 1 otherwise.
pub fn run(args: &DataInfoArgs) -> Result<i32> {
    if args.baselines {
        return ntr::eval::baselines::run(&args.path, &args.baseline_train());
    }
    let opts = ReadOptions {
        tolerance_ns: (args.tolerance_ms * 1e6).round().max(0.0) as u64,
        horizon: args.horizon,
        dt: args.dt,
        cameras: args.cameras.clone(),
        ..ReadOptions::default()
    };
    let info = inspect(&args.path, &opts)?;
    print(&info, &args.path);
    Ok(if info.usable() { 0 } else { 1 })
}
