//! Streaming sample reader: iterates an MCAP file's messages in file order (one chunk in
//! memory at a time), groups them into samples by log time, and decodes each sample's images
//! only when it is handed out.
//!
//! Grouping: a group opens at the first image / mask / ntr-plan message; later such messages
//! join while their log time is within `tolerance_ns` of the group's first one and their slot
//! (one image per camera, ...) is free. Calibrations, extrinsics and poses are side streams:
//! the latest calibration per camera is taken, poses are interpolated.
//!
//! Two layouts (docs/data.md#mcap-layout): ntr files carry `/ego/state` and `/plan/expert` in
//! each group; other tools' files (nuScenes-to-MCAP style) carry only images and poses, and the
//! ego state and future trajectory are derived from the pose stream, so a sample is handed out
//! only once the poses reach `horizon * dt` past it.
use super::codec;
use super::msgs::{EgoStateMsg, ExtrinsicsMsg, GeometryMsg, RatersMsg, TrajectoryMsg};
use super::source::{self, MessageSource, SourceError};
use super::{data_err, topic};
use crate::data::sample::*;
use crate::error::{Error, Result};
use crate::geom::wrap;
use foxglove::messages as fm;
use prost::Message as _;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::{Path, PathBuf};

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
    fn drop_group(&mut self, reason: String) {
        *self.dropped.entry(reason).or_default() += 1;
    }
    fn warn(&mut self, w: String) {
        if !self.warnings.contains(&w) {
            self.warnings.push(w);
        }
    }
}

/// `open_samples`' iterator. Memory stays bounded by one chunk plus the pending window.
pub struct SampleStream {
    files: VecDeque<PathBuf>,
    opts: ReadOptions,
    current: Option<FileReader>,
    report: ReadReport,
    done: bool,
}

/// The `.mcap` files below a directory (recursively, sorted by path), or the file itself.
pub fn mcap_files(path: &Path) -> Result<Vec<PathBuf>> {
    if path.is_dir() {
        let mut v = Vec::new();
        collect_mcap(path, &mut v)?;
        v.sort();
        if v.is_empty() {
            return Err(data_err(format!(
                "{}: no .mcap files in directory or its subdirectories",
                path.display()
            )));
        }
        Ok(v)
    } else if path.is_file() {
        Ok(vec![path.to_path_buf()])
    } else {
        Err(data_err(format!(
            "{}: no such file or directory",
            path.display()
        )))
    }
}

/// Every `.mcap` below `dir` (a dataset root holds train/val/test subdirectories).
fn collect_mcap(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    for e in std::fs::read_dir(dir).map_err(Error::io(dir))? {
        let p = e.map_err(Error::io(dir))?.path();
        if p.is_dir() {
            collect_mcap(&p, out)?;
        } else if p.extension().is_some_and(|x| x == "mcap") {
            out.push(p);
        }
    }
    Ok(())
}

/// Open a `.mcap` file, or every `.mcap` file below a directory (sorted by path).
pub fn open_samples(path: &Path, opts: &ReadOptions) -> Result<SampleStream> {
    Ok(SampleStream {
        files: mcap_files(path)?.into(),
        opts: opts.clone(),
        current: None,
        report: ReadReport::default(),
        done: false,
    })
}

impl SampleStream {
    pub fn report(&self) -> &ReadReport {
        &self.report
    }
    pub fn into_report(self) -> ReadReport {
        self.report
    }
}

impl Iterator for SampleStream {
    type Item = Result<Sample>;
    fn next(&mut self) -> Option<Result<Sample>> {
        while !self.done {
            if self.current.is_none() {
                let path = self.files.pop_front()?;
                self.report.files.push(path.clone());
                match FileReader::open(&path, &self.opts, &mut self.report) {
                    Ok(r) => self.current = Some(r),
                    Err(e) => match self.fail(path, e) {
                        Some(e) => return Some(Err(e)),
                        None => continue,
                    },
                }
            }
            let r = self.current.as_mut().unwrap();
            match r.next_sample(&self.opts, &mut self.report) {
                Some(Ok(s)) => {
                    self.report.samples += 1;
                    return Some(Ok(s));
                }
                Some(Err(e)) => {
                    let path = r.path.clone();
                    self.current = None;
                    if let Some(e) = self.fail(path, e) {
                        return Some(Err(e));
                    }
                }
                None => self.current = None,
            }
        }
        None
    }
}

impl SampleStream {
    /// Skip the file (returns None) or end the stream with the error.
    fn fail(&mut self, path: PathBuf, e: Error) -> Option<Error> {
        if self.opts.skip_bad_files {
            let msg = match e {
                Error::Data(m) => m,
                other => other.to_string(),
            };
            if !quiet(&self.opts) {
                eprintln!("ntr: skipping bad file: {msg}");
            }
            self.report.skipped_files.push((path, msg));
            None
        } else {
            self.done = true;
            Some(e)
        }
    }
}

/// `ReadOptions::quiet` or `NTR_QUIET` set (other than 0): print nothing to stderr.
fn quiet(opts: &ReadOptions) -> bool {
    opts.quiet || std::env::var("NTR_QUIET").is_ok_and(|v| v != "0")
}

// ---- per file ----

const EGO_FRAMES: [&str; 6] = [
    "ego",
    "base_link",
    "base_footprint",
    "vehicle",
    "ego_vehicle",
    "body",
];

#[derive(Clone, Debug)]
enum Role {
    Image(String),
    Mask(String),
    Calibration(String),
    Extrinsics(String),
    EgoState,
    Expert,
    Raters,
    Geometry,
    PoseInFrame,
    Transform,
    Transforms,
    Ignored,
}

/// Camera name of a topic: `/cam/<name>/...` -> name; `/CAM_FRONT_LEFT/...` -> `front_left`.
pub fn camera_name(topic: &str) -> String {
    let seg: Vec<&str> = topic.trim_matches('/').split('/').collect();
    let first = seg[0].to_ascii_lowercase();
    if seg.len() >= 3 && matches!(first.as_str(), "cam" | "camera" | "cameras") {
        return seg[1].to_string();
    }
    first
        .strip_prefix("cam_")
        .or_else(|| first.strip_prefix("camera_"))
        .unwrap_or(&first)
        .to_string()
}

fn classify(ch: &mcap::Channel) -> Role {
    let schema = ch.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
    let t = ch.topic.as_str();
    let proto = ch.message_encoding == "protobuf";
    let json = ch.message_encoding == "json";
    match schema {
        // The colourised mask is for viewing only.
        _ if t.starts_with("/cam/") && t.ends_with(topic::MASK_COLOR) => Role::Ignored,
        "foxglove.CompressedImage" | "foxglove.RawImage" if proto => {
            if t.starts_with("/cam/") && t.ends_with(topic::MASK) {
                Role::Mask(camera_name(t))
            } else {
                Role::Image(camera_name(t))
            }
        }
        "foxglove.CameraCalibration" if proto => Role::Calibration(camera_name(t)),
        "foxglove.PoseInFrame" if proto => Role::PoseInFrame,
        "foxglove.FrameTransform" if proto => Role::Transform,
        "foxglove.FrameTransforms" if proto => Role::Transforms,
        _ if json && t == topic::EGO_STATE => Role::EgoState,
        _ if json && t == topic::EXPERT => Role::Expert,
        _ if json && t == topic::RATERS => Role::Raters,
        _ if json && t == topic::GEOMETRY => Role::Geometry,
        _ if json && t.starts_with("/cam/") && t.ends_with(topic::EXTRINSICS) => {
            Role::Extrinsics(camera_name(t))
        }
        _ => Role::Ignored,
    }
}

enum Payload {
    Compressed {
        format: String,
        data: prost::bytes::Bytes,
    },
    Raw {
        w: u32,
        h: u32,
        encoding: String,
        step: u32,
        data: prost::bytes::Bytes,
    },
}

struct ImageMsg {
    topic: String,
    time: u64,
    payload: Payload,
}

#[derive(Clone)]
struct Calib {
    topic: String,
    frame_id: String,
    msg: fm::CameraCalibration,
}

#[derive(Default)]
struct Group {
    t0: u64,
    images: HashMap<String, ImageMsg>,
    masks: HashMap<String, ImageMsg>,
    ego: Option<(u64, EgoStateMsg)>,
    expert: Option<TrajectoryMsg>,
    raters: Option<RatersMsg>,
    geometry: Option<GeometryMsg>,
}

struct Pending {
    /// ntr samples: the ego state's time; others: the group's first message.
    time: u64,
    group: Group,
    /// Explicit (ReadOptions) or ntr rig; None: the file's rig, fixed at the first sample.
    cameras: Option<Vec<String>>,
    calibs: HashMap<String, Calib>,
    extrinsics: HashMap<String, glam::Affine3A>,
    tf: HashMap<String, glam::Affine3A>,
}

/// Time-sorted poses of one source, interpolated linearly (heading unwrapped).
#[derive(Default)]
struct PoseTrack(BTreeMap<u64, Pose2>);

fn lerp_pose(a: Pose2, b: Pose2, f: f64) -> Pose2 {
    let l = |x: f32, y: f32| (x as f64 + (y as f64 - x as f64) * f) as f32;
    Pose2 {
        x: l(a.x, b.x),
        y: l(a.y, b.y),
        heading: wrap((a.heading as f64 + wrap(b.heading - a.heading) as f64 * f) as f32),
    }
}

impl PoseTrack {
    fn at(&self, t: u64) -> Option<Pose2> {
        let (&ta, &a) = self.0.range(..=t).next_back()?;
        if ta == t {
            return Some(a);
        }
        let (&tb, &b) = self.0.range(t..).next()?;
        Some(lerp_pose(a, b, (t - ta) as f64 / (tb - ta) as f64))
    }
    fn first(&self) -> Option<u64> {
        self.0.keys().next().copied()
    }
    /// The gap between the poses around `t` (the one at or before it and the next), or the
    /// last gap when `t` is at or past the last pose.
    fn spacing_at(&self, t: u64) -> Option<u64> {
        use std::ops::Bound::{Excluded, Unbounded};
        let (&ta, _) = self.0.range(..=t).next_back()?;
        match self.0.range((Excluded(ta), Unbounded)).next() {
            Some((&tb, _)) => Some(tb - ta),
            None => self.0.range(..ta).next_back().map(|(&tp, _)| ta - tp),
        }
    }
    fn last(&self) -> Option<u64> {
        self.0.keys().next_back().copied()
    }
}

struct FileReader {
    path: PathBuf,
    source: MessageSource,
    roles: HashMap<u16, (Role, String)>,
    group: Option<Group>,
    pending: VecDeque<Pending>,
    cameras: Option<Vec<String>>,
    image_cams: Vec<String>,
    /// Cameras with a calibration channel (from the summary, or seen so far): only their
    /// images open and split groups; other image topics only fill free slots.
    confirmed: std::collections::HashSet<String>,
    calibs: HashMap<String, Calib>,
    extrinsics: HashMap<String, glam::Affine3A>,
    tf: HashMap<String, glam::Affine3A>,
    /// Pose sources by preference: tf (world -> ego), PoseInFrame in a world frame.
    tf_poses: PoseTrack,
    frame_poses: PoseTrack,
    sizes: HashMap<String, (u32, u32)>,
    last: Option<(u64, String)>,
    eof: bool,
    /// The error that ended the message stream early, handed out after the samples before it.
    cut: Option<Error>,
}

/// Seconds a derived expert trajectory covers when `ReadOptions::horizon` is 0 ("as
/// stored": a log without `/plan/expert` stores none): the model's 5 s (10 poses at 0.5 s).
pub const DERIVED_HORIZON_S: f32 = 5.0;

/// Poses of a derived expert trajectory: `horizon`, or with `horizon = 0` those covering
/// `DERIVED_HORIZON_S` at `dt`. Waiting for the poses (`need`) and deriving use the same
/// count; they used to differ at `horizon = 0` (one pose waited for, eight needed), which
/// dropped every sample of a foreign log in `ntr data-info`.
fn derived_horizon(opts: &ReadOptions) -> usize {
    if opts.horizon > 0 {
        opts.horizon
    } else {
        ((DERIVED_HORIZON_S / opts.dt) - 1e-4).ceil().max(1.0) as usize
    }
}

fn ns(s: f32) -> u64 {
    (s as f64 * 1e9).round().max(0.0) as u64
}

fn yaw(q: &fm::Quaternion) -> f64 {
    (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z))
}

fn camera_order(names: &mut [String]) {
    let rank = |n: &String| {
        CAMERA_NAMES
            .iter()
            .position(|c| c == n)
            .unwrap_or(CAMERA_NAMES.len())
    };
    names.sort_by(|a, b| rank(a).cmp(&rank(b)).then(a.cmp(b)));
}

impl FileReader {
    fn open(path: &Path, opts: &ReadOptions, report: &mut ReadReport) -> Result<Self> {
        let cannot = |e: std::io::Error| data_err(format!("{}: cannot open: {e}", path.display()));
        if let Some(why) = source::not_mcap(path).map_err(cannot)? {
            return Err(data_err(format!(
                "{}: not an MCAP file ({why})",
                path.display()
            )));
        }
        let (source, fallback) = MessageSource::open(path).map_err(cannot)?;
        if let Some(why) = fallback {
            let w = format!(
                "{}: {why}; reading in file order (messages out of log-time order are dropped)",
                path.display()
            );
            if !quiet(opts) {
                eprintln!("ntr: warning: {w}");
            }
            report.warn(w);
        }
        let confirmed = source
            .channels()
            .map(|chs| {
                chs.filter_map(|c| match classify(c) {
                    Role::Calibration(cam) => Some(cam),
                    _ => None,
                })
                .collect()
            })
            .unwrap_or_default();
        Ok(FileReader {
            path: path.to_path_buf(),
            source,
            roles: HashMap::new(),
            group: None,
            pending: VecDeque::new(),
            cameras: None,
            image_cams: Vec::new(),
            confirmed,
            calibs: HashMap::new(),
            extrinsics: HashMap::new(),
            tf: HashMap::new(),
            tf_poses: PoseTrack::default(),
            frame_poses: PoseTrack::default(),
            sizes: HashMap::new(),
            last: None,
            eof: false,
            cut: None,
        })
    }

    fn err(&self, topic: &str, t: u64, what: impl std::fmt::Display) -> Error {
        data_err(format!(
            "{}: {topic} at log time {t}: {what}",
            self.path.display()
        ))
    }

    fn mcap_err(&self, e: SourceError) -> Error {
        use mcap::McapError as E;
        let kind = match &e.err {
            E::UnexpectedEof | E::UnexpectedEoc | E::BadFooter => "truncated file",
            E::BadChunkCrc { .. } | E::BadDataCrc { .. } | E::BadSummaryCrc { .. } => "bad CRC",
            E::BadMagic => "not an MCAP file",
            _ => "corrupt MCAP",
        };
        let mut at = match &self.last {
            Some((t, topic)) => format!("after log time {t} (last message on {topic})"),
            None => "before the first message".into(),
        };
        if let Some(c) = e.chunk {
            at += &format!(
                ", in the chunk at byte {} with log times {}..{}",
                c.start_offset, c.start_time, c.end_time
            );
        }
        data_err(format!("{}: {kind} {at}: {}", self.path.display(), e.err))
    }

    /// Pose source used for derived ego states.
    fn poses(&self) -> Option<&PoseTrack> {
        [&self.tf_poses, &self.frame_poses]
            .into_iter()
            .find(|p| !p.0.is_empty())
    }

    /// Seconds of poses a derived sample needs before (`back`) and after (`ahead`) its time.
    fn need(opts: &ReadOptions) -> (u64, u64) {
        let back = ns(opts.diff_dt);
        let ahead = ns(opts.dt * derived_horizon(opts) as f32).max(2 * back);
        (back, ahead)
    }

    fn ready(&self, p: &Pending, opts: &ReadOptions) -> bool {
        if self.eof || p.group.ego.is_some() {
            return true;
        }
        let (_, ahead) = Self::need(opts);
        let latest = self.last.as_ref().map_or(0, |l| l.0);
        let poses = self.poses();
        let pose_end = poses.and_then(|p| p.last()).unwrap_or(0);
        // The differences may step over coarse poses (`derive`).
        let ahead = ahead.max(2 * poses.and_then(|tr| tr.spacing_at(p.time)).unwrap_or(0));
        // Also give up waiting 2 s past the need, so memory stays bounded without poses.
        let t = p.time + opts.tolerance_ns;
        pose_end >= t + ahead || latest > t + ahead + 2_000_000_000
    }

    fn next_sample(
        &mut self,
        opts: &ReadOptions,
        report: &mut ReadReport,
    ) -> Option<Result<Sample>> {
        loop {
            if let Some(p) = self.pending.front() {
                if self.ready(p, opts) {
                    let p = self.pending.pop_front().unwrap();
                    match self.build(p, opts, report) {
                        Ok(Some(s)) => return Some(Ok(s)),
                        Ok(None) => continue,
                        Err(e) => return Some(Err(e)),
                    }
                }
            }
            if self.eof {
                return self.cut.take().map(Err);
            }
            match self.source.next_message() {
                None => {
                    self.eof = true;
                    if let Some(g) = self.group.take() {
                        self.close(g, opts);
                    }
                }
                Some(Err(e)) => {
                    // The samples before the error come out first; the open group may lack
                    // messages that were in the lost part, so it is dropped.
                    self.eof = true;
                    self.cut = Some(self.mcap_err(e));
                    if self.group.take().is_some() {
                        report.drop_group(
                            "possibly incomplete: the readable part of the file ends in it".into(),
                        );
                    }
                }
                Some(Ok(m)) => {
                    if let Err(e) = self.on_message(m, opts, report) {
                        return Some(Err(e));
                    }
                }
            }
        }
    }

    fn on_message(
        &mut self,
        m: mcap::Message<'static>,
        opts: &ReadOptions,
        report: &mut ReadReport,
    ) -> Result<()> {
        if !self.roles.contains_key(&m.channel.id) {
            let mut role = classify(&m.channel);
            if let (Role::Image(cam), Some(rig)) = (&role, &self.cameras) {
                if !rig.contains(cam) && opts.cameras.is_empty() {
                    report.warn(format!(
                        "{}: image topic {} (camera '{cam}') first appears at log time {}, after the rig {rig:?} was fixed; ignored",
                        self.path.display(), m.channel.topic, m.log_time
                    ));
                    role = Role::Ignored;
                }
            }
            self.roles
                .insert(m.channel.id, (role, m.channel.topic.clone()));
        }
        let role = self.roles[&m.channel.id].0.clone();
        let t = m.log_time;
        let topic = m.channel.topic.clone();
        let stats = report.topics.entry(topic.clone()).or_default();
        stats.messages += 1;
        if stats.schema.is_empty() {
            stats.schema = m
                .channel
                .schema
                .as_ref()
                .map_or("(none)".into(), |s| s.name.clone());
        }
        if matches!(role, Role::Ignored) {
            return Ok(());
        }
        stats.used = true;
        self.last = Some((t, topic.clone()));
        // A used message past the open group's window closes it (side streams included, so
        // the group snapshots the calibration of its own time).
        if let Some(g) = &self.group {
            if t > g.t0 + opts.tolerance_ns {
                let g = self.group.take().unwrap();
                self.close(g, opts);
            }
        }
        let data = &m.data[..];
        let bad =
            |what: &dyn std::fmt::Display| self.err(&topic, t, format!("cannot decode: {what}"));
        match role {
            Role::Image(cam) | Role::Mask(cam) => {
                let is_mask = matches!(self.roles[&m.channel.id].0, Role::Mask(_));
                let schema = m.channel.schema.as_ref().map_or("", |s| s.name.as_str());
                let payload = if schema == "foxglove.RawImage" {
                    let r = fm::RawImage::decode(data).map_err(|e| bad(&e))?;
                    Payload::Raw {
                        w: r.width,
                        h: r.height,
                        encoding: r.encoding,
                        step: r.step,
                        data: r.data,
                    }
                } else {
                    let c = fm::CompressedImage::decode(data).map_err(|e| bad(&e))?;
                    Payload::Compressed {
                        format: c.format,
                        data: c.data,
                    }
                };
                if !is_mask && !self.image_cams.contains(&cam) {
                    self.image_cams.push(cam.clone());
                }
                let msg = ImageMsg {
                    topic: topic.clone(),
                    time: t,
                    payload,
                };
                let free =
                    |g: &Group| !(if is_mask { &g.masks } else { &g.images }).contains_key(&cam);
                let camera =
                    is_mask || self.confirmed.contains(&cam) || opts.cameras.contains(&cam);
                let group = if camera {
                    self.group_for(t, opts, report, &topic, free)
                } else {
                    // Not (yet) known as a camera: fills a free slot, never opens or splits a group.
                    self.group.as_mut().filter(|g| free(g))
                };
                if let Some(g) = group {
                    (if is_mask { &mut g.masks } else { &mut g.images }).insert(cam, msg);
                }
            }
            Role::EgoState | Role::Expert | Role::Raters | Role::Geometry => {
                let parse_err =
                    |e: serde_json::Error| self.err(&topic, t, format!("bad JSON: {e}"));
                enum J {
                    E(EgoStateMsg),
                    X(TrajectoryMsg),
                    R(RatersMsg),
                    G(GeometryMsg),
                }
                let j = match role {
                    Role::EgoState => J::E(serde_json::from_slice(data).map_err(parse_err)?),
                    Role::Expert => J::X(serde_json::from_slice(data).map_err(parse_err)?),
                    Role::Raters => J::R(serde_json::from_slice(data).map_err(parse_err)?),
                    _ => J::G(serde_json::from_slice(data).map_err(parse_err)?),
                };
                let free = |g: &Group| match &j {
                    J::E(_) => g.ego.is_none(),
                    J::X(_) => g.expert.is_none(),
                    J::R(_) => g.raters.is_none(),
                    J::G(_) => g.geometry.is_none(),
                };
                if let Some(g) = self.group_for(t, opts, report, &topic, free) {
                    match j {
                        J::E(e) => g.ego = Some((t, e)),
                        J::X(x) => g.expert = Some(x),
                        J::R(r) => g.raters = Some(r),
                        J::G(x) => g.geometry = Some(x),
                    }
                }
            }
            Role::Calibration(cam) => {
                let c = fm::CameraCalibration::decode(data).map_err(|e| bad(&e))?;
                if c.k.len() != 9 || c.k.iter().any(|v| !v.is_finite()) {
                    return Err(self.err(&topic, t, "calibration K must be 9 finite numbers"));
                }
                let frame_id = c.frame_id.clone();
                self.calibs.insert(
                    cam,
                    Calib {
                        topic: topic.clone(),
                        frame_id,
                        msg: c,
                    },
                );
            }
            Role::Extrinsics(cam) => {
                let e: ExtrinsicsMsg = serde_json::from_slice(data)
                    .map_err(|e| self.err(&topic, t, format!("bad JSON: {e}")))?;
                if e.matrix.iter().any(|v| !v.is_finite()) {
                    return Err(self.err(&topic, t, "non-finite extrinsics"));
                }
                self.extrinsics.insert(cam, e.to_affine());
            }
            Role::PoseInFrame => {
                let p = fm::PoseInFrame::decode(data).map_err(|e| bad(&e))?;
                let pose = p.pose.unwrap_or_default();
                let (pos, q) = (
                    pose.position.unwrap_or_default(),
                    pose.orientation.unwrap_or_default(),
                );
                if ![pos.x, pos.y, pos.z, q.x, q.y, q.z, q.w]
                    .iter()
                    .all(|v| v.is_finite())
                {
                    return Err(self.err(&topic, t, "NaN or infinite value in pose"));
                }
                if !EGO_FRAMES.contains(&p.frame_id.as_str()) {
                    report
                        .pose_frames
                        .entry(self.path.clone())
                        .or_insert_with(|| PoseFrame::World(p.frame_id.clone()));
                    self.frame_poses.0.insert(
                        t,
                        Pose2 {
                            x: pos.x as f32,
                            y: pos.y as f32,
                            heading: yaw(&q) as f32,
                        },
                    );
                }
            }
            Role::Transform | Role::Transforms => {
                let list = if matches!(role, Role::Transform) {
                    vec![fm::FrameTransform::decode(data).map_err(|e| bad(&e))?]
                } else {
                    fm::FrameTransforms::decode(data)
                        .map_err(|e| bad(&e))?
                        .transforms
                };
                for tr in list {
                    let (p, q) = (
                        tr.translation.unwrap_or_default(),
                        tr.rotation.unwrap_or_default(),
                    );
                    if ![p.x, p.y, p.z, q.x, q.y, q.z, q.w]
                        .iter()
                        .all(|v| v.is_finite())
                    {
                        return Err(self.err(
                            &topic,
                            t,
                            format!(
                                "NaN or infinite value in transform {} -> {}",
                                tr.parent_frame_id, tr.child_frame_id
                            ),
                        ));
                    }
                    let parent_is_ego = EGO_FRAMES.contains(&tr.parent_frame_id.as_str());
                    if EGO_FRAMES.contains(&tr.child_frame_id.as_str()) && !parent_is_ego {
                        if !matches!(report.pose_frames.get(&self.path), Some(PoseFrame::Ego(_))) {
                            let f = PoseFrame::Ego(tr.child_frame_id.clone());
                            report.pose_frames.insert(self.path.clone(), f);
                        }
                        self.tf_poses.0.insert(
                            t,
                            Pose2 {
                                x: p.x as f32,
                                y: p.y as f32,
                                heading: yaw(&q) as f32,
                            },
                        );
                    } else if parent_is_ego {
                        let rot =
                            glam::Quat::from_xyzw(q.x as f32, q.y as f32, q.z as f32, q.w as f32)
                                .normalize();
                        let a = glam::Affine3A::from_rotation_translation(
                            rot,
                            glam::Vec3::new(p.x as f32, p.y as f32, p.z as f32),
                        );
                        self.tf.insert(tr.child_frame_id.to_ascii_lowercase(), a);
                    }
                }
            }
            Role::Ignored => {}
        }
        Ok(())
    }

    /// The group a member message at `t` goes into: the open one while `t` is in its window
    /// and the member's slot is `free`, else a new one (closing the open one). None for a
    /// message older than the open group (out of order), which is dropped.
    fn group_for(
        &mut self,
        t: u64,
        opts: &ReadOptions,
        report: &mut ReadReport,
        topic: &str,
        free: impl Fn(&Group) -> bool,
    ) -> Option<&mut Group> {
        if let Some(g) = &self.group {
            if t + opts.tolerance_ns < g.t0 {
                report.drop_group(format!(
                    "message older than its group (out of order) on {topic}"
                ));
                return None;
            }
            if !free(g) {
                let g = self.group.take().unwrap();
                self.close(g, opts);
            }
        }
        Some(self.group.get_or_insert_with(|| Group {
            t0: t,
            ..Default::default()
        }))
    }

    fn close(&mut self, g: Group, opts: &ReadOptions) {
        let cameras = if !opts.cameras.is_empty() {
            Some(opts.cameras.clone())
        } else {
            g.ego.as_ref().map(|(_, e)| e.cameras.clone())
        };
        self.pending.push_back(Pending {
            time: g.ego.as_ref().map_or(g.t0, |e| e.0),
            cameras,
            calibs: self.calibs.clone(),
            extrinsics: self.extrinsics.clone(),
            tf: self.tf.clone(),
            group: g,
        });
    }

    /// The cameras of a file without an ntr rig: image topics that have a calibration by the
    /// first sample's end. Other image topics become ignored.
    fn fix_rig(&mut self, report: &mut ReadReport) -> Vec<String> {
        let mut rig: Vec<String> = self
            .image_cams
            .iter()
            .filter(|c| self.confirmed.contains(*c))
            .cloned()
            .collect();
        camera_order(&mut rig);
        for (role, topic) in self.roles.values_mut() {
            if let Role::Image(cam) = role {
                if !rig.contains(cam) {
                    report.warn(format!(
                        "{}: image topic {topic} has no foxglove.CameraCalibration on a sibling topic; not a camera, ignored",
                        self.path.display()
                    ));
                    *role = Role::Ignored;
                    if let Some(s) = report.topics.get_mut(topic) {
                        s.used = false;
                    }
                }
            }
        }
        rig
    }

    /// The image topic of a camera (for messages).
    fn image_topic(&self, cam: &str) -> String {
        self.roles
            .values()
            .find(|(r, _)| matches!(r, Role::Image(c) if c == cam))
            .map_or_else(|| topic::camera(cam, topic::IMAGE), |(_, t)| t.clone())
    }

    fn missing(
        &self,
        ntr: bool,
        topic: &str,
        t: u64,
        report: &mut ReadReport,
    ) -> Result<Option<Sample>> {
        if ntr {
            Err(self.err(topic, t, "missing required topic in this sample"))
        } else {
            report.drop_group(format!("incomplete (no {topic})"));
            Ok(None)
        }
    }

    fn build(
        &mut self,
        mut p: Pending,
        opts: &ReadOptions,
        report: &mut ReadReport,
    ) -> Result<Option<Sample>> {
        if p.cameras.is_none() {
            let rig = match &self.cameras {
                Some(r) => r.clone(),
                None => {
                    let r = self.fix_rig(report);
                    self.cameras = Some(r.clone());
                    r
                }
            };
            // A derived sample is at its first camera's image time.
            if let Some(img) = rig.first().and_then(|c| p.group.images.get(c)) {
                p.time = img.time;
            }
            p.cameras = Some(rig);
        }
        let t = p.time;
        let g = &p.group;
        let ntr = g.ego.is_some();
        // Poses older than this sample's history are no longer needed.
        let keep_from = t.saturating_sub(5_000_000_000);
        for track in [&mut self.tf_poses, &mut self.frame_poses] {
            track.0 = track.0.split_off(&keep_from);
        }
        let cams = p.cameras.as_deref().unwrap_or_default();
        if cams.is_empty() {
            return self.missing(
                ntr,
                "camera images (no image topic with a calibration)",
                t,
                report,
            );
        }
        for cam in cams {
            if !g.images.contains_key(cam) {
                let topic = self.image_topic(cam);
                return self.missing(ntr, &topic, t, report);
            }
            if !p.calibs.contains_key(cam) {
                return Err(self.err(
                    &format!("camera '{cam}' calibration"),
                    t,
                    "missing required topic (no foxglove.CameraCalibration for this camera so far)",
                ));
            }
        }
        let (ego, expert) = match &g.ego {
            Some((te, e)) => {
                let ego = e.to_ego().map_err(|m| self.err(topic::EGO_STATE, *te, m))?;
                let q = ego.pose;
                let finite = [q.x, q.y, q.heading]
                    .iter()
                    .chain(&ego.velocity)
                    .chain(&ego.acceleration)
                    .all(|v| v.is_finite());
                if !finite {
                    return Err(self.err(
                        topic::EGO_STATE,
                        *te,
                        "NaN or infinite value in ego pose/state",
                    ));
                }
                let Some(x) = &g.expert else {
                    return Err(self.err(
                        topic::EXPERT,
                        *te,
                        "missing required topic in this sample",
                    ));
                };
                let expert =
                    resample(&x.to_traj(), opts).map_err(|m| self.err(topic::EXPERT, *te, m))?;
                (ego, expert)
            }
            None => match self.derive(t, opts) {
                Ok(v) => v,
                Err(reason) => {
                    if self.poses().is_none() {
                        return Err(self.err(
                            "ego pose",
                            t,
                            format!("missing required topic: none of {} (ntr.EgoState), a foxglove.FrameTransform world -> base_link/ego (e.g. /tf) or a foxglove.PoseInFrame in a world frame (e.g. {}, /pose)", topic::EGO_STATE, topic::EGO_POSE),
                        ));
                    }
                    report.drop_group(reason);
                    return Ok(None);
                }
            },
        };
        let mut cameras = Vec::with_capacity(cams.len());
        for cam in cams {
            cameras.push(self.camera(cam, &p, report)?);
        }
        let scene = match &g.ego {
            Some((_, e)) => e.scene.clone(),
            None => self
                .path
                .file_stem()
                .map_or(String::new(), |s| s.to_string_lossy().into_owned()),
        };
        Ok(Some(Sample {
            timestamp_ns: t,
            scene,
            cameras,
            ego,
            expert,
            raters: g.raters.as_ref().map_or(Vec::new(), |r| r.to_raters()),
            geometry: match &g.geometry {
                Some(x) => Some(
                    x.to_geometry()
                        .map_err(|m| self.err(topic::GEOMETRY, t, m))?,
                ),
                None => None,
            },
        }))
    }

    /// Ego state and expert trajectory from the pose stream (other tools' files).
    fn derive(
        &self,
        t: u64,
        opts: &ReadOptions,
    ) -> std::result::Result<(EgoState, Trajectory), String> {
        let track = self.poses().ok_or("no ego pose")?;
        let p0 = track.at(t).ok_or("no ego pose at the sample time")?;
        // Differences over the pose spacing where poses are coarser than `diff_dt`: over
        // linearly interpolated poses a finer step sees one segment's slope, a step of the
        // spacing sees the interpolation error cancel (exact for constant acceleration).
        let h = ns(opts.diff_dt)
            .max(1)
            .max(track.spacing_at(t).unwrap_or(0));
        let hs = h as f64 * 1e-9;
        let at = |tt: u64| {
            track
                .at(tt)
                .ok_or_else(|| "not enough future ego poses (end of log)".to_string())
        };
        // Central differences where history exists, one-sided at the start of a log.
        let (a, b, c, mid) = if track.first().is_some_and(|f| f + h <= t) {
            (at(t - h)?, p0, at(t + h)?, true)
        } else {
            (p0, at(t + h)?, at(t + 2 * h)?, false)
        };
        let d = |u: Pose2, v: Pose2| {
            [
                (v.x as f64 - u.x as f64) / hs,
                (v.y as f64 - u.y as f64) / hs,
            ]
        };
        let (v1, v2) = (d(a, b), d(b, c));
        // Second order either way: central (v1 + v2) / 2, forward (3 v1 - v2) / 2.
        let vel = if mid {
            [(v1[0] + v2[0]) / 2.0, (v1[1] + v2[1]) / 2.0]
        } else {
            [(3.0 * v1[0] - v2[0]) / 2.0, (3.0 * v1[1] - v2[1]) / 2.0]
        };
        let acc = [(v2[0] - v1[0]) / hs, (v2[1] - v1[1]) / hs];
        let (s, co) = (p0.heading as f64).sin_cos();
        let to_ego = |w: [f64; 2]| {
            [
                (co * w[0] + s * w[1]) as f32,
                (-s * w[0] + co * w[1]) as f32,
            ]
        };
        let horizon = derived_horizon(opts);
        let mut poses = Vec::with_capacity(horizon);
        for k in 1..=horizon {
            let q = at(t + ns(opts.dt * k as f32))?;
            let e = to_ego([q.x as f64 - p0.x as f64, q.y as f64 - p0.y as f64]);
            poses.push(Pose2 {
                x: e[0],
                y: e[1],
                heading: wrap(q.heading - p0.heading),
            });
        }
        let lateral = poses.last().map_or(0.0, |p| p.y);
        let command = if lateral > 2.0 {
            DrivingCommand::Left
        } else if lateral < -2.0 {
            DrivingCommand::Right
        } else {
            DrivingCommand::Straight
        };
        Ok((
            EgoState {
                pose: p0,
                velocity: to_ego(vel),
                acceleration: to_ego(acc),
                command,
            },
            Trajectory { dt: opts.dt, poses },
        ))
    }

    fn decode(&self, m: &ImageMsg, mono: bool) -> Result<codec::Decoded> {
        let r = match &m.payload {
            Payload::Compressed { format, data } => codec::decode_compressed(data, format, mono),
            Payload::Raw {
                w,
                h,
                encoding,
                step,
                data,
            } => codec::decode_raw(data, *w, *h, encoding, *step).map(|mut d| {
                if mono {
                    d.pixels = d.pixels.chunks_exact(3).map(|p| p[0]).collect();
                }
                d
            }),
        };
        r.map_err(|e| self.err(&m.topic, m.time, e))
    }

    fn camera(&mut self, cam: &str, p: &Pending, report: &mut ReadReport) -> Result<CameraImage> {
        let img = &p.group.images[cam];
        let cal = &p.calibs[cam];
        let k = &cal.msg.k;
        let rgb = self.decode(img, false)?;
        let (w, h) = (rgb.width, rgb.height);
        if (w, h) != (cal.msg.width, cal.msg.height) {
            return Err(self.err(
                &img.topic,
                img.time,
                format!(
                    "image size mismatch: image is {w}x{h}, its calibration {} says {}x{}",
                    cal.topic, cal.msg.width, cal.msg.height
                ),
            ));
        }
        if let Some(&(pw, ph)) = self.sizes.get(cam) {
            if (pw, ph) != (w, h) {
                return Err(self.err(
                    &img.topic,
                    img.time,
                    format!(
                        "image size mismatch between frames: {w}x{h}, earlier frames {pw}x{ph}"
                    ),
                ));
            }
        }
        self.sizes.insert(cam.to_string(), (w, h));
        let mask_bits = match p.group.masks.get(cam) {
            Some(m) => {
                let d = self.decode(m, true)?;
                if (d.width, d.height) != (w, h) {
                    return Err(self.err(
                        &m.topic,
                        m.time,
                        format!(
                            "image size mismatch: mask is {}x{}, image {w}x{h}",
                            d.width, d.height
                        ),
                    ));
                }
                d.pixels
            }
            None => Vec::new(),
        };
        let frame = if cal.frame_id.is_empty() {
            format!("cam_{cam}")
        } else {
            cal.frame_id.to_ascii_lowercase()
        };
        let cam_to_ego = match p.extrinsics.get(cam).or_else(|| p.tf.get(&frame)) {
            Some(a) => *a,
            None => {
                report.warn(format!(
                    "{}: no extrinsics for camera '{cam}' (no /cam/{cam}/extrinsics, no transform base_link -> {frame}); identity used",
                    self.path.display()
                ));
                glam::Affine3A::IDENTITY
            }
        };
        Ok(CameraImage {
            calib: CameraCalib {
                name: cam.to_string(),
                width: w,
                height: h,
                fx: k[0] as f32,
                fy: k[4] as f32,
                cx: k[2] as f32,
                cy: k[5] as f32,
                cam_to_ego,
            },
            rgb: rgb.pixels,
            mask_bits,
        })
    }
}

/// A stored trajectory at the requested horizon and spacing (linear interpolation from the
/// ego origin at t = 0); unchanged when it already matches or `horizon == 0`.
fn resample(tr: &Trajectory, opts: &ReadOptions) -> std::result::Result<Trajectory, String> {
    let n = tr.poses.len();
    if opts.horizon == 0 || (n == opts.horizon && tr.dt == opts.dt) {
        return Ok(tr.clone());
    }
    let have = tr.dt as f64 * n as f64;
    let want = opts.dt as f64 * opts.horizon as f64;
    if n == 0 || want > have + 1e-6 {
        return Err(format!(
            "trajectory of {n} poses at {} s ({have:.2} s) is shorter than the requested {} poses at {} s ({want:.2} s)",
            tr.dt, opts.horizon, opts.dt
        ));
    }
    let poses = (1..=opts.horizon)
        .map(|k| {
            let s = (opts.dt as f64 * k as f64 / tr.dt as f64).min(n as f64);
            let i = (s.floor() as usize).min(n - 1);
            let a = if i == 0 {
                Pose2::default()
            } else {
                tr.poses[i - 1]
            };
            let b = tr.poses[i.min(n - 1)];
            lerp_pose(a, b, s - i as f64)
        })
        .collect();
    Ok(Trajectory { dt: opts.dt, poses })
}
