//! `SampleWriter`: one sample = the messages of one log time (see docs/data.md#mcap-layout),
//! written into zstd-compressed chunks with message/chunk indexes and a summary so readers can
//! seek.
use super::codec::{self, ImageFormat};
use super::msgs::{self, EgoStateMsg, ExtrinsicsMsg, GeometryMsg, RatersMsg, TrajectoryMsg};
use super::viz::{self, yaw_quat};
use super::{data_err, topic};
use crate::data::sample::*;
use crate::error::{Error, Result};
use foxglove::messages as fm;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Compression {
    None,
    #[default]
    Zstd,
    Lz4,
}

#[derive(Clone, Debug)]
pub struct WriterOptions {
    /// Target uncompressed chunk size in bytes.
    pub chunk_size: u64,
    pub compression: Compression,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            chunk_size: 4 << 20,
            compression: Compression::Zstd,
        }
    }
}

pub struct SampleWriter {
    path: PathBuf,
    mcap: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<String, u16>,
    channels: HashMap<String, (u16, u32)>,
    image_format: ImageFormat,
    last_time: Option<u64>,
}

pub(crate) fn proto_schema<T: foxglove::Encode>() -> foxglove::Schema {
    T::get_schema().expect("foxglove message types carry their schema")
}

pub(crate) fn timestamp(ns: u64) -> fm::Timestamp {
    fm::Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

fn finite_poses(p: &[Pose2]) -> bool {
    p.iter()
        .all(|p| p.x.is_finite() && p.y.is_finite() && p.heading.is_finite())
}

/// The mcap writer settings of `opts`: chunked and compressed, the file's `profile`, ntr as
/// the library.
pub(crate) fn mcap_options(opts: &WriterOptions, profile: &str) -> mcap::WriteOptions {
    let compression = match opts.compression {
        Compression::None => None,
        Compression::Zstd => Some(mcap::Compression::Zstd),
        Compression::Lz4 => Some(mcap::Compression::Lz4),
    };
    mcap::WriteOptions::new()
        .compression(compression)
        .chunk_size(Some(opts.chunk_size.max(1024)))
        .profile(profile)
        .library(concat!("ntr ", env!("CARGO_PKG_VERSION")))
}

impl SampleWriter {
    pub fn create(path: &Path, opts: &WriterOptions) -> Result<Self> {
        let file = File::create(path).map_err(Error::io(path))?;
        let mcap = mcap_options(opts, "ntr")
            .create(BufWriter::new(file))
            .map_err(|e| data_err(format!("{}: {e}", path.display())))?;
        Ok(SampleWriter {
            path: path.to_path_buf(),
            mcap,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            image_format: ImageFormat::Png,
            last_time: None,
        })
    }

    /// Camera image encoding (PNG by default: lossless).
    pub fn with_image_format(mut self, fmt: ImageFormat) -> Self {
        self.image_format = fmt;
        self
    }

    fn err(&self, t: u64, what: impl std::fmt::Display) -> crate::Error {
        data_err(format!(
            "{}: sample at log time {t}: {what}",
            self.path.display()
        ))
    }

    fn schema_id(&mut self, name: &str, encoding: &str, data: &[u8]) -> Result<u16> {
        if let Some(&id) = self.schemas.get(name) {
            return Ok(id);
        }
        let id = self
            .mcap
            .add_schema(name, encoding, data)
            .map_err(|e| data_err(format!("{}: schema {name}: {e}", self.path.display())))?;
        self.schemas.insert(name.to_string(), id);
        Ok(id)
    }

    fn put(&mut self, topic: &str, schema: (u16, &str), t: u64, data: &[u8]) -> Result<()> {
        if !self.channels.contains_key(topic) {
            let id = self
                .mcap
                .add_channel(schema.0, topic, schema.1, &BTreeMap::new())
                .map_err(|e| self.err(t, format!("channel {topic}: {e}")))?;
            self.channels.insert(topic.to_string(), (id, 0));
        }
        let (id, seq) = self.channels.get_mut(topic).unwrap();
        *seq += 1;
        let header = mcap::records::MessageHeader {
            channel_id: *id,
            sequence: *seq,
            log_time: t,
            publish_time: t,
        };
        self.mcap
            .write_to_known_channel(&header, data)
            .map_err(|e| {
                data_err(format!(
                    "{}: {topic} at log time {t}: {e}",
                    self.path.display()
                ))
            })
    }

    fn put_proto<T: foxglove::Encode + prost::Message>(
        &mut self,
        topic: &str,
        t: u64,
        m: &T,
    ) -> Result<()> {
        let s = proto_schema::<T>();
        let id = self.schema_id(&s.name, "protobuf", &s.data)?;
        self.put(topic, (id, "protobuf"), t, &m.encode_to_vec())
    }

    fn put_json<T: serde::Serialize>(
        &mut self,
        topic: &str,
        schema: (&'static str, String),
        t: u64,
        m: &T,
    ) -> Result<()> {
        let id = self.schema_id(schema.0, "jsonschema", schema.1.as_bytes())?;
        let data = serde_json::to_vec(m).map_err(|e| self.err(t, format!("{topic}: {e}")))?;
        self.put(topic, (id, "json"), t, &data)
    }

    fn validate(&self, s: &Sample) -> Result<()> {
        let t = s.timestamp_ns;
        if let Some(last) = self.last_time {
            if t <= last {
                return Err(self.err(t, format!("log times must increase (previous {last})")));
            }
        }
        if s.cameras.is_empty() {
            return Err(self.err(t, "no cameras"));
        }
        if !finite_poses(&[s.ego.pose]) || !finite_poses(&s.expert.poses) {
            return Err(self.err(t, "non-finite ego pose or expert trajectory"));
        }
        if s.raters.iter().any(|r| !finite_poses(&r.trajectory.poses)) {
            return Err(self.err(t, "non-finite rater trajectory"));
        }
        for (i, c) in s.cameras.iter().enumerate() {
            let k = &c.calib;
            let n = k.width as usize * k.height as usize;
            if k.name.is_empty() || k.name.contains('/') {
                return Err(self.err(
                    t,
                    format!("camera name '{}' is not a topic segment", k.name),
                ));
            }
            if s.cameras[..i].iter().any(|o| o.calib.name == k.name) {
                return Err(self.err(t, format!("camera '{}' appears twice", k.name)));
            }
            if c.rgb.len() != n * 3 {
                return Err(self.err(
                    t,
                    format!(
                        "camera {}: {} rgb bytes for {}x{}",
                        k.name,
                        c.rgb.len(),
                        k.width,
                        k.height
                    ),
                ));
            }
            if !c.mask_bits.is_empty() && c.mask_bits.len() != n {
                return Err(self.err(
                    t,
                    format!(
                        "camera {}: {} mask bytes for {}x{}",
                        k.name,
                        c.mask_bits.len(),
                        k.width,
                        k.height
                    ),
                ));
            }
        }
        Ok(())
    }

    pub fn write(&mut self, s: &Sample) -> Result<()> {
        self.validate(s)?;
        let t = s.timestamp_ns;
        let ts = Some(timestamp(t));
        self.put_json(
            topic::EGO_STATE,
            ("ntr.EgoState", msgs::schema::ego_state()),
            t,
            &EgoStateMsg::from_sample(s),
        )?;
        let p = s.ego.pose;
        let world_pose = fm::Pose {
            position: Some(fm::Vector3 {
                x: p.x as f64,
                y: p.y as f64,
                z: 0.0,
            }),
            orientation: Some(yaw_quat(p.heading)),
        };
        self.put_proto(
            topic::EGO_POSE,
            t,
            &fm::PoseInFrame {
                timestamp: ts,
                frame_id: "world".into(),
                pose: Some(world_pose),
            },
        )?;
        let mut tf = vec![fm::FrameTransform {
            timestamp: ts,
            parent_frame_id: "world".into(),
            child_frame_id: "ego".into(),
            translation: world_pose.position,
            rotation: world_pose.orientation,
        }];
        for c in &s.cameras {
            let (_, q, tr) = c.calib.cam_to_ego.to_scale_rotation_translation();
            tf.push(fm::FrameTransform {
                timestamp: ts,
                parent_frame_id: "ego".into(),
                child_frame_id: format!("cam_{}", c.calib.name),
                translation: Some(fm::Vector3 {
                    x: tr.x as f64,
                    y: tr.y as f64,
                    z: tr.z as f64,
                }),
                rotation: Some(fm::Quaternion {
                    x: q.x as f64,
                    y: q.y as f64,
                    z: q.z as f64,
                    w: q.w as f64,
                }),
            });
        }
        self.put_proto(topic::TF, t, &fm::FrameTransforms { transforms: tf })?;
        for c in &s.cameras {
            self.write_camera(c, t)?;
        }
        self.put_json(
            topic::EXPERT,
            ("ntr.Trajectory", msgs::schema::trajectory()),
            t,
            &TrajectoryMsg::from_traj(&s.expert),
        )?;
        let ts = timestamp(t);
        self.put_proto(topic::EXPERT_POSES, t, &viz::poses_in_frame(&s.expert, ts))?;
        if !s.raters.is_empty() {
            self.put_json(
                topic::RATERS,
                ("ntr.RaterTrajectories", msgs::schema::raters()),
                t,
                &RatersMsg::from_raters(&s.raters),
            )?;
            for (k, r) in s.raters.iter().enumerate() {
                let m = viz::poses_in_frame(&r.trajectory, ts);
                self.put_proto(&topic::rater_poses(k), t, &m)?;
            }
        }
        if let Some(g) = &s.geometry {
            self.put_json(
                topic::GEOMETRY,
                ("ntr.SceneGeometry", msgs::schema::geometry()),
                t,
                &GeometryMsg::from_geometry(g),
            )?;
            self.put_proto(topic::SCENE, t, &viz::scene_update(g, ts))?;
        }
        self.last_time = Some(t);
        Ok(())
    }

    fn write_camera(&mut self, c: &CameraImage, t: u64) -> Result<()> {
        let k = &c.calib;
        let (name, frame) = (&k.name, format!("cam_{}", k.name));
        let ts = Some(timestamp(t));
        let (fx, fy, cx, cy) = (k.fx as f64, k.fy as f64, k.cx as f64, k.cy as f64);
        self.put_proto(
            &topic::camera(name, topic::CALIBRATION),
            t,
            &fm::CameraCalibration {
                timestamp: ts,
                frame_id: frame.clone(),
                width: k.width,
                height: k.height,
                distortion_model: "plumb_bob".into(),
                d: vec![0.0; 5],
                k: vec![fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: vec![fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            },
        )?;
        self.put_json(
            &topic::camera(name, topic::EXTRINSICS),
            ("ntr.CameraExtrinsics", msgs::schema::extrinsics()),
            t,
            &ExtrinsicsMsg::from_affine(name, &k.cam_to_ego),
        )?;
        let fmt = self.image_format;
        let data = codec::encode_rgb(&c.rgb, k.width, k.height, fmt)
            .map_err(|e| self.err(t, format!("camera {name}: {e}")))?;
        self.put_proto(
            &topic::camera(name, topic::IMAGE),
            t,
            &fm::CompressedImage {
                timestamp: ts,
                frame_id: frame.clone(),
                data: data.into(),
                format: fmt.name().into(),
            },
        )?;
        if !c.mask_bits.is_empty() {
            let data = codec::encode_mask(&c.mask_bits, k.width, k.height)
                .map_err(|e| self.err(t, format!("camera {name}: {e}")))?;
            self.put_proto(
                &topic::camera(name, topic::MASK),
                t,
                &fm::CompressedImage {
                    timestamp: ts,
                    frame_id: frame.clone(),
                    data: data.into(),
                    format: "png".into(),
                },
            )?;
            // Mono8 bits look black in an image panel: the same mask in palette colours.
            let rgb = viz::colorize_mask(&c.mask_bits);
            let data = codec::encode_rgb(&rgb, k.width, k.height, ImageFormat::Png)
                .map_err(|e| self.err(t, format!("camera {name}: {e}")))?;
            self.put_proto(
                &topic::camera(name, topic::MASK_COLOR),
                t,
                &fm::CompressedImage {
                    timestamp: ts,
                    frame_id: frame,
                    data: data.into(),
                    format: "png".into(),
                },
            )?;
        }
        Ok(())
    }

    /// Flush the last chunk and write the summary (schemas, channels, statistics, chunk
    /// indexes) and footer.
    pub fn finish(mut self) -> Result<()> {
        self.mcap
            .finish()
            .map_err(|e| data_err(format!("{}: finish: {e}", self.path.display())))?;
        use std::io::Write;
        self.mcap
            .into_inner()
            .flush()
            .map_err(|e| data_err(format!("{}: flush: {e}", self.path.display())))
    }
}
