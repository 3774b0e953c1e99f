//! `ntr plan` end to end on a tiny untrained checkpoint and one synthetic scene: the output
//! holds every input record unchanged plus the three plan topics, one message per sample;
//! `/ntr/plan/selected` is what the model selects for that sample; the proposals and scores
//! agree with it; the same inputs give the same file; bad inputs are errors naming the file.
mod common;
use foxglove::messages as fm;
use ntr::checkpoint::Checkpoint;
use ntr::data::loader::make_batch;
use ntr::data::mcap::open_samples;
use ntr::data::Sample;
use ntr::model::{data, saved};
use ntr::model::{Arm, Config, Model, ModelConfig};
use ntr::plan::{plan_log, topics};
use ntr::train::{optimizer::Optimizer, state};
use ntr::world::{self, gen, WorldConfig};
use prost::Message as _;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// 2 cameras, 6 poses at 0.5 s.
fn tiny() -> ModelConfig {
    common::tiny_model(&["front", "left"], 6)
}

const POSES: usize = 6;

fn scene() -> Vec<Sample> {
    let wc = WorldConfig {
        cameras: 2,
        width: 64,
        height: 32,
        horizon: POSES,
        dt: 0.5,
        samples_per_scene: 3,
        ..WorldConfig::default()
    };
    world::generate_scene(5, &wc).unwrap()
}

/// A log of one scene and a checkpoint of `model`.
fn fixture(name: &str, model_cfg: ModelConfig) -> (PathBuf, PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("ntr_plan_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("scene-0.mcap");
    gen::write_scene(&log, &scene()).unwrap();
    let mut cfg = Config::load("small").unwrap();
    cfg.model = model_cfg;
    cfg.validate().unwrap();
    let model = Model::new(&cfg.model, Arm::EmaSemantic, 3).unwrap();
    let opt = Optimizer::new(&cfg.train, &model.trainable()).unwrap();
    let ck = state::save(&dir.join("run"), 0, &cfg, &model, &opt, 1, &[]).unwrap();
    (dir, ck, log)
}

/// Per topic: schema name, schema encoding, message encoding, channel metadata, and every
/// message as (sequence, log time, publish time, bytes) in file order.
type Topic = (
    String,
    String,
    String,
    BTreeMap<String, String>,
    Vec<(u32, u64, u64, Vec<u8>)>,
);

fn topics_of(path: &Path) -> BTreeMap<String, Topic> {
    let bytes = std::fs::read(path).unwrap();
    let mut out: BTreeMap<String, Topic> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let c = &m.channel;
        let (name, enc) = c
            .schema
            .as_ref()
            .map_or((String::new(), String::new()), |s| {
                (s.name.clone(), s.encoding.clone())
            });
        let e = out.entry(c.topic.clone()).or_insert_with(|| {
            (
                name,
                enc,
                c.message_encoding.clone(),
                c.metadata.clone(),
                vec![],
            )
        });
        e.4.push((m.sequence, m.log_time, m.publish_time, m.data.to_vec()));
    }
    out
}

/// What the library's planner selects for each sample of `log`, in batches of `batch`:
/// (log time, selected index, its [T, 3] poses).
fn selections(ck: &Path, log: &Path, batch: usize) -> Vec<(u64, usize, Vec<f32>)> {
    let ck = Checkpoint::load(ck).unwrap();
    let cfg = saved::config_of(&ck).unwrap();
    let model = Model::planner_only(&cfg.model, cfg.train.seed).unwrap();
    saved::load_model(&ck, &model).unwrap();
    let samples: Vec<Arc<Sample>> = open_samples(log, &data::read_options(&cfg))
        .unwrap()
        .map(|s| Arc::new(s.unwrap()))
        .collect();
    let lc = data::loader_config(&cfg, batch, false);
    let mut out = vec![];
    for chunk in samples.chunks(batch) {
        let hb = make_batch(chunk.to_vec(), &lc).unwrap();
        let gb = hb.upload().unwrap();
        let plan = model
            .plan(&ntr::autodiff::Graph::new(), &gb.images, &gb.ego)
            .unwrap();
        for (s, (i, poses)) in chunk.iter().zip(model.select(&plan)) {
            out.push((s.timestamp_ns, i, poses));
        }
    }
    out
}

fn yaw(q: &fm::Quaternion) -> f64 {
    2.0 * q.z.atan2(q.w)
}

#[test]
fn plan_copies_the_log_and_adds_the_plans() {
    ntr::device::gpu();
    let (dir, ck, log) = fixture("ok", tiny());
    let s = plan_log(&ck, &log, None, 2).unwrap();
    let out = dir.join("scene-0.plan.mcap");
    assert_eq!(s.out, out);
    assert_eq!(s.samples, 3);

    // Every input topic: same schema, encodings, metadata and messages, byte for byte.
    let (input, output) = (topics_of(&log), topics_of(&out));
    let n_in: usize = input.values().map(|t| t.4.len()).sum();
    assert_eq!(s.copied.messages as usize, n_in);
    assert_eq!(s.copied.added, 9);
    for (topic, want) in &input {
        assert_eq!(
            output.get(topic),
            Some(want),
            "{topic} differs in the output"
        );
    }
    let new: Vec<&str> = output
        .keys()
        .filter(|t| !input.contains_key(*t))
        .map(String::as_str)
        .collect();
    assert_eq!(new, [topics::PROPOSALS, topics::SCORES, topics::SELECTED]);

    // One message per sample on each new topic, at the sample times.
    let picks = selections(&ck, &log, 2);
    let times: Vec<u64> = picks.iter().map(|p| p.0).collect();
    assert_eq!(times.len(), 3);
    for t in &new {
        let got: Vec<u64> = output[*t].4.iter().map(|m| m.1).collect();
        assert_eq!(got, times, "{t}");
    }
    let (schema, _, enc, _, sel) = &output[topics::SELECTED];
    assert_eq!(
        (schema.as_str(), enc.as_str()),
        ("foxglove.PosesInFrame", "protobuf")
    );
    let (_, _, _, _, props) = &output[topics::PROPOSALS];
    let (_, _, _, _, scores) = &output[topics::SCORES];
    let n = tiny().proposals;
    for (k, (t, i, poses)) in picks.iter().enumerate() {
        // the selected trajectory: the model's selection, pose for pose
        let m = fm::PosesInFrame::decode(&sel[k].3[..]).unwrap();
        assert_eq!(m.frame_id, "ego");
        assert_eq!(
            m.timestamp.unwrap(),
            fm::Timestamp::new((t / 1_000_000_000) as u32, (t % 1_000_000_000) as u32)
        );
        assert_eq!(m.poses.len(), POSES);
        for (p, want) in m.poses.iter().zip(poses.chunks_exact(3)) {
            let pos = p.position.unwrap();
            assert_eq!((pos.x as f32, pos.y as f32), (want[0], want[1]));
            let dh = yaw(&p.orientation.unwrap()) - want[2] as f64;
            assert!(dh.sin().abs() < 1e-6, "heading off by {dh}");
        }
        // every proposal a line from the ego origin; the selected one highlighted
        let u = fm::SceneUpdate::decode(&props[k].3[..]).unwrap();
        assert_eq!(u.entities.len(), n);
        for (j, e) in u.entities.iter().enumerate() {
            assert_eq!(
                (e.id.as_str(), e.frame_id.as_str()),
                (format!("proposal/{j}").as_str(), "ego")
            );
            let line = &e.lines[0];
            assert_eq!(line.points.len(), POSES + 1);
            let chosen = e.metadata.iter().find(|kv| kv.key == "selected").unwrap();
            assert_eq!(chosen.value, (j == *i).to_string());
            let a = line.color.unwrap().a;
            if j == *i {
                assert_eq!((line.thickness, a), (0.4, 1.0));
                let last = line.points.last().unwrap();
                let want = &poses[(POSES - 1) * 3..];
                assert_eq!((last.x as f32, last.y as f32), (want[0], want[1]));
            } else {
                assert!(
                    line.thickness < 0.4 && (0.15..=1.0).contains(&a),
                    "{line:?}"
                );
            }
        }
        // the scores: sub-scores in [0, 1], the selected index the best selection score
        let j: serde_json::Value = serde_json::from_slice(&scores[k].3).unwrap();
        assert_eq!(j["selected"].as_u64(), Some(*i as u64));
        assert_eq!(j["timestamp_ns"].as_u64(), Some(*t));
        let ps = j["proposals"].as_array().unwrap();
        assert_eq!(ps.len(), n);
        let score = |p: &serde_json::Value| p["score"].as_f64().unwrap();
        let best = ps.iter().map(score).fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(score(&ps[*i]), best);
        assert_eq!(j["selected_scores"], ps[*i]);
        for p in ps {
            for k in ["nc", "dac", "ddc", "ttc", "ep", "c"] {
                let v = p[k].as_f64().unwrap();
                assert!((0.0..=1.0).contains(&v), "{k} = {v}");
            }
        }
    }
    assert!(output[topics::SCORES].0.is_empty(), "schema-less JSON");

    // Same checkpoint and log: the same file, whatever the batch size of the command.
    let again = dir.join("again.mcap");
    let args = [
        "plan",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--mcap",
        log.to_str().unwrap(),
        "--out",
        again.to_str().unwrap(),
        "--batch",
        "2",
    ];
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_ntr"))
        .args(args)
        .env("NTR_QUIET", "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains(&format!(
            "planned 3 samples: {n_in} messages copied, 9 added"
        )) && stdout.contains(again.to_str().unwrap()),
        "{stdout}"
    );
    assert_eq!(std::fs::read(&again).unwrap(), std::fs::read(&out).unwrap());

    // Other tools open it.
    if let Some(py) = common::run_python(
        "mcap, mcap_protobuf",
        "NTR_REQUIRE_PY_MCAP",
        "read_mcap.py",
        &[&out],
    ) {
        for want in [
            format!("protobuf /ntr/plan/selected PosesInFrame poses {POSES} frame ego"),
            format!("protobuf /ntr/plan/proposals SceneUpdate entities {n}"),
            "/ntr/plan/scores (none) 3".into(),
            "/cam/front/image foxglove.CompressedImage 3".into(),
        ] {
            assert!(py.contains(&want), "missing '{want}' in:\n{py}");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Attachments, metadata and a channel without messages are copied too.
#[test]
fn plan_keeps_attachments_and_metadata() {
    ntr::device::gpu();
    let (dir, ck, log) = fixture("records", tiny());
    let extra = dir.join("extra.mcap");
    {
        let bytes = std::fs::read(&log).unwrap();
        let f = std::io::BufWriter::new(std::fs::File::create(&extra).unwrap());
        let mut w = mcap::WriteOptions::new()
            .profile("custom")
            .create(f)
            .unwrap();
        // publish times and sequence numbers of their own, to be kept
        for (k, m) in mcap::MessageStream::new(&bytes).unwrap().enumerate() {
            let m = m.unwrap();
            let publish_time = m.log_time + 1 + k as u64;
            w.write(&mcap::Message {
                sequence: 1000 + k as u32,
                publish_time,
                ..m
            })
            .unwrap();
        }
        w.attach(&mcap::Attachment {
            log_time: 7,
            create_time: 8,
            name: "calib.yaml".into(),
            media_type: "text/yaml".into(),
            data: b"k: 1".as_slice().into(),
        })
        .unwrap();
        let meta = BTreeMap::from([("vehicle".to_string(), "test".to_string())]);
        w.write_metadata(&mcap::records::Metadata {
            name: "run".into(),
            metadata: meta,
        })
        .unwrap();
        w.add_channel(0, "/silent", "json", &BTreeMap::new())
            .unwrap();
        w.finish().unwrap();
    }
    let s = plan_log(&ck, &extra, None, 3).unwrap();
    assert_eq!((s.copied.attachments, s.copied.metadata), (1, 1));
    let (input, output) = (topics_of(&extra), topics_of(&s.out));
    for (topic, want) in &input {
        assert_eq!(
            output.get(topic),
            Some(want),
            "{topic} differs in the output"
        );
    }
    let bytes = std::fs::read(&s.out).unwrap();
    let (mut attachments, mut metadata, mut channels, mut profile) = (vec![], vec![], vec![], None);
    for r in mcap::read::ChunkFlattener::new(&bytes).unwrap() {
        match r.unwrap() {
            mcap::records::Record::Header(h) => profile = Some(h.profile),
            mcap::records::Record::Attachment { header, data, .. } => attachments.push((
                header.name,
                header.media_type,
                header.log_time,
                data.to_vec(),
            )),
            mcap::records::Record::Metadata(m) => metadata.push((m.name, m.metadata)),
            mcap::records::Record::Channel(c) => channels.push(c.topic),
            _ => {}
        }
    }
    assert_eq!(profile.as_deref(), Some("custom"));
    assert_eq!(
        attachments,
        [("calib.yaml".into(), "text/yaml".into(), 7, b"k: 1".to_vec())]
    );
    assert_eq!(metadata[0].0, "run");
    assert_eq!(metadata[0].1["vehicle"], "test");
    assert!(channels.iter().any(|c| c == "/silent"), "{channels:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn plan_errors_name_the_file() {
    ntr::device::gpu();
    // A checkpoint whose horizon the log does not have: nothing is written.
    let (dir, ck, log) = fixture("misfit", ModelConfig { poses: 8, ..tiny() });
    let err = plan_log(&ck, &log, None, 2).unwrap_err().to_string();
    assert!(
        err.contains("scene-0.mcap") && err.contains("shorter than the requested 8 poses"),
        "{err}"
    );
    assert!(!dir.join("scene-0.plan.mcap").exists());
    std::fs::remove_dir_all(&dir).unwrap();

    let (dir, ck, log) = fixture("again", tiny());
    // The output may not replace the log.
    let err = plan_log(&ck, &log, Some(&log), 2).unwrap_err().to_string();
    assert!(
        err.contains("scene-0.mcap") && err.contains("replace the log"),
        "{err}"
    );
    // A planned log again: its plan topics would mix with the new ones.
    let planned = plan_log(&ck, &log, None, 2).unwrap().out;
    let err = plan_log(&ck, &planned, Some(&dir.join("twice.mcap")), 2)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("scene-0.plan.mcap") && err.contains("already has topic /ntr/plan/"),
        "{err}"
    );
    // Not an MCAP file.
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not mcap").unwrap();
    let err = plan_log(&ck, &junk, None, 2).unwrap_err().to_string();
    assert!(err.contains("junk.mcap"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A nuScenes-to-MCAP style log of `seconds`: `/tf` map -> base_link at 20 Hz (driving along
/// x at 5 m/s), one camera `/CAM_FRONT/...` at 2 Hz with its calibration and extrinsics; with
/// `pose_only` the ego pose is instead a `/pose` in `map` (no `/tf`, so no ego frame).
fn write_nuscenes_like(path: &Path, seconds: u64, pose_only: bool) {
    let mut w = mcap::Writer::new(std::io::BufWriter::new(
        std::fs::File::create(path).unwrap(),
    ))
    .unwrap();
    let mut chans: BTreeMap<String, u16> = BTreeMap::new();
    let mut log = |topic: &str, t: u64, s: foxglove::Schema, data: Vec<u8>| {
        let id = *chans.entry(topic.into()).or_insert_with(|| {
            let sid = w.add_schema(&s.name, "protobuf", &s.data).unwrap();
            w.add_channel(sid, topic, "protobuf", &BTreeMap::new())
                .unwrap()
        });
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: 0,
            log_time: t,
            publish_time: t,
        };
        w.write_to_known_channel(&header, &data).unwrap();
    };
    use foxglove::Encode as _;
    let (t0, ms) = (1_600_000_000_000_000_000u64, 1_000_000u64);
    let q = |z: f64, w: f64| {
        Some(fm::Quaternion {
            x: 0.0,
            y: 0.0,
            z,
            w,
        })
    };
    let tf = |parent: &str, child: &str, x: f64, ts| fm::FrameTransform {
        timestamp: ts,
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: Some(fm::Vector3 { x, y: 0.0, z: 0.0 }),
        rotation: q(0.0, 1.0),
    };
    let mut png = Vec::new();
    image::RgbImage::from_pixel(32, 16, image::Rgb([90, 120, 200]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    for i in 0..=seconds * 20 {
        let t = t0 + i * 50 * ms;
        let ts = Some(fm::Timestamp::new(
            (t / 1_000_000_000) as u32,
            (t % 1_000_000_000) as u32,
        ));
        let x = 5.0 * (i as f64 * 0.05);
        if pose_only {
            let pose = fm::PoseInFrame {
                timestamp: ts,
                frame_id: "map".into(),
                pose: Some(fm::Pose {
                    position: Some(fm::Vector3 { x, y: 0.0, z: 0.0 }),
                    orientation: q(0.0, 1.0),
                }),
            };
            log(
                "/pose",
                t,
                fm::PoseInFrame::get_schema().unwrap(),
                pose.encode_to_vec(),
            );
        } else {
            let pose = tf("map", "base_link", x, ts);
            log(
                "/tf",
                t,
                fm::FrameTransform::get_schema().unwrap(),
                pose.encode_to_vec(),
            );
        }
        if i % 10 != 0 || i == seconds * 20 {
            continue;
        }
        if !pose_only {
            let cam = tf("base_link", "cam_front", 1.5, ts);
            log(
                "/tf",
                t,
                fm::FrameTransform::get_schema().unwrap(),
                cam.encode_to_vec(),
            );
        }
        let img = fm::CompressedImage {
            timestamp: ts,
            frame_id: "cam_front".into(),
            data: png.clone().into(),
            format: "png".into(),
        };
        log(
            "/CAM_FRONT/image_rect_compressed",
            t,
            fm::CompressedImage::get_schema().unwrap(),
            img.encode_to_vec(),
        );
        let calib = fm::CameraCalibration {
            timestamp: ts,
            frame_id: "cam_front".into(),
            width: 32,
            height: 16,
            k: vec![20.0, 0.0, 16.0, 0.0, 20.0, 8.0, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        log(
            "/CAM_FRONT/camera_info",
            t,
            fm::CameraCalibration::get_schema().unwrap(),
            calib.encode_to_vec(),
        );
    }
    let _ = log; // ends the closure's borrow of the writer
    w.finish().unwrap();
}

/// A nuScenes-style log: one plan per sample the reader derives (those with 2 s of future),
/// drawn in the log's own ego frame (`base_link`; such logs have no `ego`). A log whose ego
/// pose is only a `/pose` in `map` gets its plans in `map`, placed at each sample's pose.
#[test]
fn plan_reads_nuscenes_style_logs() {
    ntr::device::gpu();
    let (dir, ck, _) = fixture("nusc", common::tiny_model(&["front"], 4));
    for pose_only in [false, true] {
        let log = dir.join(if pose_only {
            "pose-only.mcap"
        } else {
            "NuScenes-v1.0-mini-scene-0061.mcap"
        });
        write_nuscenes_like(&log, 4, pose_only);
        let picks = selections(&ck, &log, 3);
        assert_eq!(
            picks.len(),
            5,
            "camera frames at 0, 0.5, .. 3.5 s; 2 s of future up to 2 s"
        );
        let s = plan_log(&ck, &log, None, 3).unwrap();
        assert_eq!(s.samples, 5);
        let (input, output) = (topics_of(&log), topics_of(&s.out));
        for (topic, want) in &input {
            assert_eq!(
                output.get(topic),
                Some(want),
                "{topic} differs in the output"
            );
        }
        assert_eq!(output.len(), input.len() + 3);
        let sel = &output[topics::SELECTED].4;
        assert_eq!(
            sel.iter().map(|m| m.1).collect::<Vec<_>>(),
            picks.iter().map(|p| p.0).collect::<Vec<_>>()
        );
        let frame = if pose_only { "map" } else { "base_link" };
        let t0 = 1_600_000_000_000_000_000u64;
        for ((m, (t, _, poses)), u) in sel.iter().zip(&picks).zip(&output[topics::PROPOSALS].4) {
            let m = fm::PosesInFrame::decode(&m.3[..]).unwrap();
            assert_eq!(m.frame_id, frame);
            // the ego drives along x at 5 m/s, heading 0: world = ego position + plan
            let ego_x = if pose_only {
                5.0 * (t - t0) as f64 * 1e-9
            } else {
                0.0
            };
            for (p, want) in m.poses.iter().zip(poses.chunks_exact(3)) {
                let pos = p.position.unwrap();
                assert!(
                    (pos.x - ego_x - want[0] as f64).abs() < 1e-4
                        && (pos.y - want[1] as f64).abs() < 1e-4,
                    "{frame}: {pos:?} vs {want:?} from x {ego_x}"
                );
            }
            let u = fm::SceneUpdate::decode(&u.3[..]).unwrap();
            for e in &u.entities {
                assert_eq!(e.frame_id, frame);
                let origin = e.lines[0].pose.as_ref().and_then(|p| p.position);
                let x = origin.map_or(0.0, |o| o.x);
                assert!(
                    (x - ego_x).abs() < 1e-4,
                    "{frame}: lines drawn from {origin:?}"
                );
            }
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
