//! One file's messages grouped by log time into pending samples: each message's role by
//! topic and schema, the side streams (calibrations, extrinsics, transforms, poses), and the
//! window that decides when a pending sample is complete (its assembly: `assemble.rs`).
use super::msgs::{EgoStateMsg, ExtrinsicsMsg, GeometryMsg, RatersMsg, TrajectoryMsg};
use super::options::{quiet, PoseFrame, ReadOptions, ReadReport};
use super::poses::PoseTrack;
use super::source::{self, MessageSource, SourceError};
use super::{data_err, topic};
use crate::data::sample::*;
use crate::error::{Error, Result};
use foxglove::messages as fm;
use prost::Message as _;
use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub(super) const EGO_FRAMES: [&str; 6] = [
    "ego",
    "base_link",
    "base_footprint",
    "vehicle",
    "ego_vehicle",
    "body",
];

#[derive(Clone, Debug)]
pub(super) enum Role {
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

pub(super) fn classify(ch: &mcap::Channel) -> Role {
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

pub(super) enum Payload {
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

pub(super) struct ImageMsg {
    pub(super) topic: String,
    pub(super) time: u64,
    pub(super) payload: Payload,
}

#[derive(Clone)]
pub(super) struct Calib {
    pub(super) topic: String,
    pub(super) frame_id: String,
    pub(super) msg: fm::CameraCalibration,
}

#[derive(Default)]
pub(super) struct Group {
    pub(super) t0: u64,
    pub(super) images: HashMap<String, ImageMsg>,
    pub(super) masks: HashMap<String, ImageMsg>,
    pub(super) ego: Option<(u64, EgoStateMsg)>,
    pub(super) expert: Option<TrajectoryMsg>,
    pub(super) raters: Option<RatersMsg>,
    pub(super) geometry: Option<GeometryMsg>,
}

pub(super) struct Pending {
    /// ntr samples: the ego state's time; others: the group's first message.
    pub(super) time: u64,
    pub(super) group: Group,
    /// Explicit (ReadOptions) or ntr rig; None: the file's rig, fixed at the first sample.
    pub(super) cameras: Option<Vec<String>>,
    pub(super) calibs: Arc<HashMap<String, Calib>>,
    pub(super) extrinsics: Arc<HashMap<String, glam::Affine3A>>,
    pub(super) tf: Arc<HashMap<String, glam::Affine3A>>,
}

pub(super) struct FileReader {
    pub(super) opts: ReadOptions,
    pub(super) path: PathBuf,
    pub(super) source: MessageSource,
    pub(super) roles: HashMap<u16, (Role, String)>,
    pub(super) group: Option<Group>,
    pub(super) pending: VecDeque<Pending>,
    pub(super) cameras: Option<Vec<String>>,
    pub(super) image_cams: Vec<String>,
    /// Cameras with a calibration channel (from the summary, or seen so far): only their
    /// images open and split groups; other image topics only fill free slots.
    pub(super) confirmed: std::collections::HashSet<String>,
    /// The latest calibration, extrinsics and ego -> sensor transform per camera; a closed
    /// group takes a snapshot (shared until the next change, copied on write).
    pub(super) calibs: Arc<HashMap<String, Calib>>,
    pub(super) extrinsics: Arc<HashMap<String, glam::Affine3A>>,
    pub(super) tf: Arc<HashMap<String, glam::Affine3A>>,
    /// Pose sources by preference: tf (world -> ego), PoseInFrame in a world frame.
    pub(super) tf_poses: PoseTrack,
    pub(super) frame_poses: PoseTrack,
    pub(super) sizes: HashMap<String, (u32, u32)>,
    pub(super) last: Option<(u64, String)>,
    pub(super) eof: bool,
    /// The error that ended the message stream early, handed out after the samples before it.
    pub(super) cut: Option<Error>,
}

/// Seconds a derived expert trajectory covers when `ReadOptions::horizon` is 0 ("as
/// stored": a log without `/plan/expert` stores none): the model's 5 s (10 poses at 0.5 s).
pub const DERIVED_HORIZON_S: f32 = 5.0;

/// Poses of a derived expert trajectory: `horizon`, or with `horizon = 0` those covering
/// `DERIVED_HORIZON_S` at `dt`. Waiting for the poses (`need`) and deriving use the same
/// count; they used to differ at `horizon = 0` (one pose waited for, eight needed), which
/// dropped every sample of a foreign log in `ntr data-info`.
pub(super) fn derived_horizon(opts: &ReadOptions) -> usize {
    if opts.horizon > 0 {
        opts.horizon
    } else {
        ((DERIVED_HORIZON_S / opts.dt) - 1e-4).ceil().max(1.0) as usize
    }
}

pub(super) fn ns(s: f32) -> u64 {
    (s as f64 * 1e9).round().max(0.0) as u64
}

pub(super) fn yaw(q: &fm::Quaternion) -> f64 {
    (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z))
}

pub(super) fn camera_order(names: &mut [String]) {
    let rank = |n: &String| {
        CAMERA_NAMES
            .iter()
            .position(|c| c == n)
            .unwrap_or(CAMERA_NAMES.len())
    };
    names.sort_by(|a, b| rank(a).cmp(&rank(b)).then(a.cmp(b)));
}

impl FileReader {
    pub(super) fn open(path: &Path, opts: &ReadOptions, report: &mut ReadReport) -> Result<Self> {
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
            opts: opts.clone(),
            path: path.to_path_buf(),
            source,
            roles: HashMap::new(),
            group: None,
            pending: VecDeque::new(),
            cameras: None,
            image_cams: Vec::new(),
            confirmed,
            calibs: Arc::default(),
            extrinsics: Arc::default(),
            tf: Arc::default(),
            tf_poses: PoseTrack::default(),
            frame_poses: PoseTrack::default(),
            sizes: HashMap::new(),
            last: None,
            eof: false,
            cut: None,
        })
    }

    /// A message of `topic` at log time `t` that does not decode as its schema.
    fn undecodable(&self, topic: &str, t: u64, e: impl std::fmt::Display) -> Error {
        self.err(topic, t, format!("cannot decode: {e}"))
    }

    pub(super) fn err(&self, topic: &str, t: u64, what: impl std::fmt::Display) -> Error {
        data_err(format!(
            "{}: {topic} at log time {t}: {what}",
            self.path.display()
        ))
    }

    pub(super) fn mcap_err(&self, e: SourceError) -> Error {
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
    pub(super) fn poses(&self) -> Option<&PoseTrack> {
        [&self.tf_poses, &self.frame_poses]
            .into_iter()
            .find(|p| !p.0.is_empty())
    }

    /// Seconds of poses a derived sample needs before (`back`) and after (`ahead`) its time.
    pub(super) fn need(&self) -> (u64, u64) {
        let back = ns(self.opts.diff_dt);
        let ahead = ns(self.opts.dt * derived_horizon(&self.opts) as f32).max(2 * back);
        (back, ahead)
    }

    pub(super) fn ready(&self, p: &Pending) -> bool {
        if self.eof || p.group.ego.is_some() {
            return true;
        }
        let (_, ahead) = self.need();
        let latest = self.last.as_ref().map_or(0, |l| l.0);
        let poses = self.poses();
        let pose_end = poses.and_then(|p| p.last()).unwrap_or(0);
        // The differences may step over coarse poses (`derive`).
        let ahead = ahead.max(2 * poses.and_then(|tr| tr.spacing_at(p.time)).unwrap_or(0));
        // Also give up waiting 2 s past the need, so memory stays bounded without poses.
        let t = p.time + self.opts.tolerance_ns;
        pose_end >= t + ahead || latest > t + ahead + 2_000_000_000
    }

    pub(super) fn next_sample(&mut self, report: &mut ReadReport) -> Option<Result<Sample>> {
        loop {
            if let Some(p) = self.pending.front() {
                if self.ready(p) {
                    let p = self.pending.pop_front().unwrap();
                    match self.build(p, report) {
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
                        self.close(g);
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
                    if let Err(e) = self.on_message(m, report) {
                        return Some(Err(e));
                    }
                }
            }
        }
    }

    pub(super) fn on_message(
        &mut self,
        m: mcap::Message<'static>,
        report: &mut ReadReport,
    ) -> Result<()> {
        if !self.roles.contains_key(&m.channel.id) {
            let mut role = classify(&m.channel);
            if let (Role::Image(cam), Some(rig)) = (&role, &self.cameras) {
                if !rig.contains(cam) && self.opts.cameras.is_empty() {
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
            if t > g.t0 + self.opts.tolerance_ns {
                let g = self.group.take().unwrap();
                self.close(g);
            }
        }
        let data = &m.data[..];
        let schema = m.channel.schema.as_ref().map_or("", |s| s.name.as_str());
        match role {
            Role::Image(cam) => self.on_image(cam, false, schema, data, t, &topic, report),
            Role::Mask(cam) => self.on_image(cam, true, schema, data, t, &topic, report),
            Role::EgoState | Role::Expert | Role::Raters | Role::Geometry => {
                self.on_json_member(&role, data, t, &topic, report)
            }
            Role::Calibration(cam) => self.on_calibration(cam, data, t, &topic),
            Role::Extrinsics(cam) => self.on_extrinsics(cam, data, t, &topic),
            Role::PoseInFrame => self.on_pose_in_frame(data, t, &topic, report),
            Role::Transform | Role::Transforms => {
                self.on_transforms(matches!(role, Role::Transforms), data, t, &topic, report)
            }
            Role::Ignored => Ok(()),
        }
    }

    /// An image or mask: into its camera's slot of the group (a camera not yet confirmed
    /// only fills a free slot).
    #[allow(clippy::too_many_arguments)]
    fn on_image(
        &mut self,
        cam: String,
        is_mask: bool,
        schema: &str,
        data: &[u8],
        t: u64,
        topic: &str,
        report: &mut ReadReport,
    ) -> Result<()> {
        let payload = if schema == "foxglove.RawImage" {
            let r = fm::RawImage::decode(data).map_err(|e| self.undecodable(topic, t, e))?;
            Payload::Raw {
                w: r.width,
                h: r.height,
                encoding: r.encoding,
                step: r.step,
                data: r.data,
            }
        } else {
            let c = fm::CompressedImage::decode(data).map_err(|e| self.undecodable(topic, t, e))?;
            Payload::Compressed {
                format: c.format,
                data: c.data,
            }
        };
        if !is_mask && !self.image_cams.contains(&cam) {
            self.image_cams.push(cam.clone());
        }
        let msg = ImageMsg {
            topic: topic.to_string(),
            time: t,
            payload,
        };
        let free = |g: &Group| !(if is_mask { &g.masks } else { &g.images }).contains_key(&cam);
        let camera = is_mask || self.confirmed.contains(&cam) || self.opts.cameras.contains(&cam);
        let group = if camera {
            self.group_for(t, report, topic, free)
        } else {
            // Not (yet) known as a camera: fills a free slot, never opens or splits a group.
            self.group.as_mut().filter(|g| free(g))
        };
        if let Some(g) = group {
            (if is_mask { &mut g.masks } else { &mut g.images }).insert(cam, msg);
        }
        Ok(())
    }

    /// The ego state, expert trajectory, raters or scene geometry (JSON) of the group.
    fn on_json_member(
        &mut self,
        role: &Role,
        data: &[u8],
        t: u64,
        topic: &str,
        report: &mut ReadReport,
    ) -> Result<()> {
        let parse_err = |e: serde_json::Error| self.err(topic, t, format!("bad JSON: {e}"));
        enum J {
            E(EgoStateMsg),
            X(TrajectoryMsg),
            R(RatersMsg),
            G(GeometryMsg),
        }
        let j = match *role {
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
        if let Some(g) = self.group_for(t, report, topic, free) {
            match j {
                J::E(e) => g.ego = Some((t, e)),
                J::X(x) => g.expert = Some(x),
                J::R(r) => g.raters = Some(r),
                J::G(x) => g.geometry = Some(x),
            }
        }
        Ok(())
    }

    /// A camera's calibration: the latest one is taken for the samples after it.
    fn on_calibration(&mut self, cam: String, data: &[u8], t: u64, topic: &str) -> Result<()> {
        let c = fm::CameraCalibration::decode(data).map_err(|e| self.undecodable(topic, t, e))?;
        if c.k.len() != 9 || c.k.iter().any(|v| !v.is_finite()) {
            return Err(self.err(topic, t, "calibration K must be 9 finite numbers"));
        }
        let frame_id = c.frame_id.clone();
        Arc::make_mut(&mut self.calibs).insert(
            cam,
            Calib {
                topic: topic.to_string(),
                frame_id,
                msg: c,
            },
        );
        Ok(())
    }

    /// A camera's extrinsics (ntr logs; other logs give them as transforms).
    fn on_extrinsics(&mut self, cam: String, data: &[u8], t: u64, topic: &str) -> Result<()> {
        let e: ExtrinsicsMsg = serde_json::from_slice(data)
            .map_err(|e| self.err(topic, t, format!("bad JSON: {e}")))?;
        if e.matrix.iter().any(|v| !v.is_finite()) {
            return Err(self.err(topic, t, "non-finite extrinsics"));
        }
        Arc::make_mut(&mut self.extrinsics).insert(cam, e.to_affine());
        Ok(())
    }

    /// An ego pose in a world frame (the pose source when no transform places the ego).
    fn on_pose_in_frame(
        &mut self,
        data: &[u8],
        t: u64,
        topic: &str,
        report: &mut ReadReport,
    ) -> Result<()> {
        let p = fm::PoseInFrame::decode(data).map_err(|e| self.undecodable(topic, t, e))?;
        let pose = p.pose.unwrap_or_default();
        let (pos, q) = (
            pose.position.unwrap_or_default(),
            pose.orientation.unwrap_or_default(),
        );
        if ![pos.x, pos.y, pos.z, q.x, q.y, q.z, q.w]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(self.err(topic, t, "NaN or infinite value in pose"));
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
        Ok(())
    }

    /// Transforms: world -> ego gives the preferred pose stream, ego -> sensor frames the
    /// cameras' extrinsics.
    fn on_transforms(
        &mut self,
        many: bool,
        data: &[u8],
        t: u64,
        topic: &str,
        report: &mut ReadReport,
    ) -> Result<()> {
        let list = if !many {
            vec![fm::FrameTransform::decode(data).map_err(|e| self.undecodable(topic, t, e))?]
        } else {
            fm::FrameTransforms::decode(data)
                .map_err(|e| self.undecodable(topic, t, e))?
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
                    topic,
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
                let rot = glam::Quat::from_xyzw(q.x as f32, q.y as f32, q.z as f32, q.w as f32)
                    .normalize();
                let a = glam::Affine3A::from_rotation_translation(
                    rot,
                    glam::Vec3::new(p.x as f32, p.y as f32, p.z as f32),
                );
                Arc::make_mut(&mut self.tf).insert(tr.child_frame_id.to_ascii_lowercase(), a);
            }
        }
        Ok(())
    }

    /// The group a member message at `t` goes into: the open one while `t` is in its window
    /// and the member's slot is `free`, else a new one (closing the open one). None for a
    /// message older than the open group (out of order), which is dropped.
    pub(super) fn group_for(
        &mut self,
        t: u64,
        report: &mut ReadReport,
        topic: &str,
        free: impl Fn(&Group) -> bool,
    ) -> Option<&mut Group> {
        if let Some(g) = &self.group {
            if t + self.opts.tolerance_ns < g.t0 {
                report.drop_group(format!(
                    "message older than its group (out of order) on {topic}"
                ));
                return None;
            }
            if !free(g) {
                let g = self.group.take().unwrap();
                self.close(g);
            }
        }
        Some(self.group.get_or_insert_with(|| Group {
            t0: t,
            ..Default::default()
        }))
    }

    pub(super) fn close(&mut self, g: Group) {
        let cameras = if !self.opts.cameras.is_empty() {
            Some(self.opts.cameras.clone())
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
    pub(super) fn fix_rig(&mut self, report: &mut ReadReport) -> Vec<String> {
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
    pub(super) fn image_topic(&self, cam: &str) -> String {
        self.roles
            .values()
            .find(|(r, _)| matches!(r, Role::Image(c) if c == cam))
            .map_or_else(|| topic::camera(cam, topic::IMAGE), |(_, t)| t.clone())
    }
}
