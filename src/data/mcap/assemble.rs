//! A pending sample assembled into a `Sample`: the rig fixed, the ego state and expert
//! trajectory taken (ntr logs) or derived from the pose stream (other logs), each camera's
//! image decoded with its calibration, extrinsics and mask.
use super::codec;
use super::file::*;
use super::options::{ReadOptions, ReadReport};
use super::poses::lerp_pose;
use super::topic;
use crate::data::sample::*;
use crate::error::Result;
use crate::geom::wrap;

impl FileReader {
    pub(super) fn missing(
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

    pub(super) fn build(
        &mut self,
        mut p: Pending,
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
                let expert = resample(&x.to_traj(), &self.opts)
                    .map_err(|m| self.err(topic::EXPERT, *te, m))?;
                (ego, expert)
            }
            None => match self.derive(t) {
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
        if self.opts.images {
            for cam in cams {
                cameras.push(self.camera(cam, &p, report)?);
            }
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
    pub(super) fn derive(&self, t: u64) -> std::result::Result<(EgoState, Trajectory), String> {
        let track = self.poses().ok_or("no ego pose")?;
        let p0 = track.at(t).ok_or("no ego pose at the sample time")?;
        // Differences over the pose spacing where poses are coarser than `diff_dt`: over
        // linearly interpolated poses a finer step sees one segment's slope, a step of the
        // spacing sees the interpolation error cancel (exact for constant acceleration).
        let h = ns(self.opts.diff_dt)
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
        let horizon = derived_horizon(&self.opts);
        let mut poses = Vec::with_capacity(horizon);
        for k in 1..=horizon {
            let q = at(t + ns(self.opts.dt * k as f32))?;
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
            Trajectory {
                dt: self.opts.dt,
                poses,
            },
        ))
    }

    pub(super) fn decode(&self, m: &ImageMsg, mono: bool) -> Result<codec::Decoded> {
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

    pub(super) fn camera(
        &mut self,
        cam: &str,
        p: &Pending,
        report: &mut ReadReport,
    ) -> Result<CameraImage> {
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
pub(super) fn resample(
    tr: &Trajectory,
    opts: &ReadOptions,
) -> std::result::Result<Trajectory, String> {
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
