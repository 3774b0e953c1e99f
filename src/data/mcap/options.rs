//! What a sample reader is asked to do (`ReadOptions`) and what it found (`ReadReport`).
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Clone, Debug)]
pub struct ReadOptions {
    /// Messages within this many ns of a group's first message belong to one sample.
    pub tolerance_ns: u64,
    /// In a directory, report a bad file in `SampleStream::report` and go on to the next.
    pub skip_bad_files: bool,
    /// Expert trajectory poses and their spacing in seconds (stored trajectories are
    /// resampled; derived ones are interpolated from the pose stream). `horizon = 0` keeps
    /// stored trajectories as they are and derives `DERIVED_HORIZON_S` (5 s) at `dt`.
    pub horizon: usize,
    pub dt: f32,
    /// Cameras to read, in this order (names as in `/cam/<name>/image`, or `front_left` for
    /// `/CAM_FRONT_LEFT/...`); empty: all cameras of the file.
    pub cameras: Vec<String>,
    /// Step in seconds of the finite differences giving velocity and acceleration from poses.
    pub diff_dt: f32,
    /// Do not print skipped files and file-order fallbacks to stderr (they are in the report
    /// either way; `NTR_QUIET=1` does the same).
    pub quiet: bool,
    /// Decode the camera images and masks (false: samples come with no cameras, for readers
    /// that need only the ego state, trajectory and scene, such as the blind baselines; the
    /// images' topics still group the samples, but their pixels are never decoded).
    pub images: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            tolerance_ns: 50_000_000,
            skip_bad_files: false,
            horizon: 8,
            dt: 0.5,
            cameras: Vec::new(),
            diff_dt: 0.1,
            quiet: false,
            images: true,
        }
    }
}

#[derive(Clone, Debug, Default)]
pub struct TopicStats {
    pub schema: String,
    pub messages: u64,
    /// Whether the reader used this topic (false: ignored).
    pub used: bool,
}

/// What a stream has seen so far: for `ntr data-info` and for logging skipped data.
#[derive(Clone, Debug, Default)]
pub struct ReadReport {
    pub files: Vec<PathBuf>,
    pub samples: u64,
    /// Files abandoned (with `skip_bad_files`) and why.
    pub skipped_files: Vec<(PathBuf, String)>,
    /// Groups of messages that did not become samples, by reason.
    pub dropped: BTreeMap<String, u64>,
    pub warnings: Vec<String>,
    /// Per topic (all files together).
    pub topics: BTreeMap<String, TopicStats>,
    /// Per file, the frame its ego pose comes in (`ntr plan` draws its plans there).
    pub pose_frames: BTreeMap<PathBuf, PoseFrame>,
}

/// Where a log's ego pose lives, as the log names it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PoseFrame {
    /// An ego frame that a transform from the world places (`ego` in ntr logs, `base_link`
    /// in nuScenes-to-MCAP ones): plans can be drawn in it as they are.
    Ego(String),
    /// No ego frame, only the ego pose in this world frame (a `PoseInFrame` on `/pose` in
    /// `map`, say): plans have to be placed in it with the sample's pose.
    World(String),
}

impl ReadReport {
    pub(super) fn drop_group(&mut self, reason: String) {
        *self.dropped.entry(reason).or_default() += 1;
    }
    pub(super) fn warn(&mut self, w: String) {
        if !self.warnings.contains(&w) {
            self.warnings.push(w);
        }
    }
}

/// `ReadOptions::quiet` or `NTR_QUIET` set (other than 0): print nothing to stderr.
pub(super) fn quiet(opts: &ReadOptions) -> bool {
    opts.quiet || std::env::var("NTR_QUIET").is_ok_and(|v| v != "0")
}
