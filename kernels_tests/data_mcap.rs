//! MCAP layout, writer and streaming reader: exact PNG round trip, JPEG round trip within a
//! tolerance, summary/index present, directory reading, other tools' foxglove layout (poses
//! from /tf, or only a /pose in `map` at another rate than the cameras'; derived trajectory /
//! velocity / acceleration), log-time order for files written
//! out of order (topic by topic, chunks reversed), damaged or missing summaries, the Foxglove
//! viewing topics, and one test per kind of bad input, each checking the error names the
//! file, the topic and the log time.
//! Tolerances: PNG round trip exact (Sample ==); JPEG (quality 90) mean abs error <= 3/255 and
//! max <= 40/255 per channel on smooth images; derived ego state (poses at 100 Hz,
//! constant acceleration 2 m/s^2): trajectory 1e-3 m / 1e-4 rad, velocity 1e-2 m/s,
//! acceleration 5e-2 m/s^2 (linear pose interpolation error a*dt^2/8 over the diff step^2).
mod common;
#[path = "data/synth.rs"]
mod synth;
use ntr::data::mcap::*;
use ntr::data::*;
use std::path::{Path, PathBuf};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ntr-data-mcap-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write(path: &Path, samples: &[Sample], opts: &WriterOptions, fmt: ImageFormat) {
    let mut w = SampleWriter::create(path, opts)
        .unwrap()
        .with_image_format(fmt);
    for s in samples {
        w.write(s).unwrap();
    }
    w.finish().unwrap();
}

fn read_all(path: &Path, opts: &ReadOptions) -> ntr::Result<Vec<Sample>> {
    open_samples(path, opts)?.collect()
}

fn expect_err(r: ntr::Result<Vec<Sample>>, parts: &[&str]) -> String {
    match r {
        Err(ntr::Error::Data(m)) => {
            for p in parts {
                assert!(m.contains(p), "error '{m}' should mention '{p}'");
            }
            m
        }
        Err(e) => panic!("expected Error::Data, got {e}"),
        Ok(v) => panic!("expected an error, got {} samples", v.len()),
    }
}

const SIZES: [(u32, u32); 3] = [(37, 23), (16, 9), (1, 1)];

#[test]
fn png_round_trip_is_exact() {
    let d = tmp("png");
    let samples = synth::samples(1, 7, &SIZES, true);
    for (i, compression) in [Compression::Zstd, Compression::Lz4, Compression::None]
        .into_iter()
        .enumerate()
    {
        let path = d.join(format!("rt{i}.mcap"));
        // Small chunks: every sample spans chunk boundaries.
        let opts = WriterOptions {
            chunk_size: 4096,
            compression,
        };
        write(&path, &samples, &opts, ImageFormat::Png);
        let back = read_all(&path, &ReadOptions::default()).unwrap();
        assert_eq!(back.len(), samples.len());
        for (a, b) in samples.iter().zip(&back) {
            assert_eq!(a, b, "{compression:?} sample at {}", a.timestamp_ns);
        }
    }
}

/// `images: false` gives the same samples without their cameras, and never decodes a pixel:
/// a file whose every image is corrupt still reads.
#[test]
fn reading_without_images_skips_the_pixels() {
    let d = tmp("noimg");
    let (path, samples) = good_file(&d, 4);
    let blind = ReadOptions {
        images: false,
        ..Default::default()
    };
    let back = read_all(&path, &blind).unwrap();
    assert_eq!(back.len(), samples.len());
    for (a, b) in samples.iter().zip(&back) {
        assert!(b.cameras.is_empty());
        assert_eq!(
            (a.timestamp_ns, &a.ego, &a.expert),
            (b.timestamp_ns, &b.ego, &b.expert)
        );
    }
    // PNG payloads garbled: a full read fails, a blind one does not
    let bad = d.join("garbled.mcap");
    rewrite(&path, &bad, |topic, _, data| {
        if !topic.ends_with("/image") {
            return Some(data.to_vec());
        }
        let mut m = foxglove::messages::CompressedImage::decode(data).unwrap();
        m.data = vec![0x42u8; 16].into();
        Some(m.encode_to_vec())
    });
    assert!(read_all(&bad, &ReadOptions::default()).is_err());
    assert_eq!(read_all(&bad, &blind).unwrap().len(), samples.len());
}

#[test]
fn summary_and_indexes_are_written() {
    let d = tmp("summary");
    let path = d.join("s.mcap");
    let samples = synth::samples(2, 5, &SIZES[..2], true);
    write(
        &path,
        &samples,
        &WriterOptions {
            chunk_size: 2048,
            compression: Compression::Zstd,
        },
        ImageFormat::Png,
    );
    let bytes = std::fs::read(&path).unwrap();
    let summary = ::mcap::Summary::read(&bytes)
        .unwrap()
        .expect("summary section");
    assert!(summary.chunk_indexes.len() > 1, "expected several chunks");
    assert!(summary
        .chunk_indexes
        .iter()
        .all(|c| c.compression == "zstd"));
    assert!(summary
        .chunk_indexes
        .iter()
        .all(|c| !c.message_index_offsets.is_empty()));
    let stats = summary.stats.expect("statistics");
    assert_eq!(stats.message_start_time, samples[0].timestamp_ns);
    assert_eq!(stats.message_end_time, samples[4].timestamp_ns);
    let topics: Vec<String> = summary.channels.values().map(|c| c.topic.clone()).collect();
    for t in [
        "/cam/front/image",
        "/cam/left/mask",
        "/cam/front/calibration",
        "/ego/pose",
        "/ego/state",
        "/plan/expert",
        "/tf",
    ] {
        assert!(
            topics.iter().any(|x| x == t),
            "missing channel {t} in {topics:?}"
        );
    }
    let schema = |t: &str| {
        summary
            .channels
            .values()
            .find(|c| c.topic == t)
            .unwrap()
            .schema
            .as_ref()
            .unwrap()
            .name
            .clone()
    };
    assert_eq!(schema("/cam/front/image"), "foxglove.CompressedImage");
    assert_eq!(
        schema("/cam/front/calibration"),
        "foxglove.CameraCalibration"
    );
    assert_eq!(schema("/ego/pose"), "foxglove.PoseInFrame");
    assert_eq!(schema("/tf"), "foxglove.FrameTransforms");
}

#[test]
fn jpeg_round_trip_within_tolerance() {
    let d = tmp("jpeg");
    let path = d.join("j.mcap");
    let samples = synth::samples(3, 3, &[(64, 48), (33, 17)], true);
    write(
        &path,
        &samples,
        &WriterOptions::default(),
        ImageFormat::Jpeg { quality: 90 },
    );
    let back = read_all(&path, &ReadOptions::default()).unwrap();
    assert_eq!(back.len(), 3);
    for (a, b) in samples.iter().zip(&back) {
        for (ca, cb) in a.cameras.iter().zip(&b.cameras) {
            assert_eq!(ca.calib, cb.calib);
            assert_eq!(ca.mask_bits, cb.mask_bits, "masks are PNG, exact");
            let diffs: Vec<f64> = ca
                .rgb
                .iter()
                .zip(&cb.rgb)
                .map(|(&x, &y)| (x as f64 - y as f64).abs())
                .collect();
            let mean = diffs.iter().sum::<f64>() / diffs.len() as f64;
            let max = diffs.iter().cloned().fold(0.0, f64::max);
            assert!(
                mean <= 3.0 && max <= 40.0,
                "jpeg error mean {mean} max {max}"
            );
        }
        let mut a2 = a.clone();
        a2.cameras.clone_from(&b.cameras);
        assert_eq!(&a2, b, "everything but pixels is exact");
    }
}

#[test]
fn writer_rejects_bad_samples() {
    let d = tmp("wbad");
    let mut s = synth::sample(4, 1000, &SIZES[..1], false);
    s.ego.pose.x = f32::NAN;
    let mut w = SampleWriter::create(&d.join("w.mcap"), &WriterOptions::default()).unwrap();
    let e = w.write(&s).unwrap_err().to_string();
    assert!(
        e.contains("w.mcap") && e.contains("1000") && e.contains("non-finite"),
        "{e}"
    );
    let mut s = synth::sample(4, 2000, &SIZES[..1], false);
    s.cameras[0].rgb.pop();
    let e = w.write(&s).unwrap_err().to_string();
    assert!(e.contains("rgb bytes"), "{e}");
    let s = synth::sample(4, 3000, &SIZES[..1], false);
    w.write(&s).unwrap();
    let e = w.write(&s).unwrap_err().to_string();
    assert!(e.contains("increase"), "{e}");
}

#[test]
fn trajectory_is_resampled_to_the_requested_horizon() {
    let d = tmp("resample");
    let path = d.join("r.mcap");
    let samples = synth::samples(5, 2, &SIZES[..1], false);
    write(&path, &samples, &WriterOptions::default(), ImageFormat::Png);
    let opts = ReadOptions {
        horizon: 4,
        dt: 1.0,
        ..Default::default()
    };
    let back = read_all(&path, &opts).unwrap();
    for (a, b) in samples.iter().zip(&back) {
        assert_eq!(b.expert.dt, 1.0);
        for k in 0..4 {
            let (p, q) = (a.expert.poses[2 * k + 1], b.expert.poses[k]);
            assert!(
                (p.x - q.x).abs() < 1e-5
                    && (p.y - q.y).abs() < 1e-5
                    && (p.heading - q.heading).abs() < 1e-5
            );
        }
    }
    // Halfway between stored poses: linear interpolation.
    let opts = ReadOptions {
        horizon: 16,
        dt: 0.25,
        ..Default::default()
    };
    let back = read_all(&path, &opts).unwrap();
    let (p0, p1, q) = (
        samples[0].expert.poses[0],
        samples[0].expert.poses[1],
        back[0].expert.poses[2],
    );
    assert!((q.x - (p0.x + p1.x) / 2.0).abs() < 1e-4);
    let too_long = ReadOptions {
        horizon: 20,
        dt: 0.5,
        ..Default::default()
    };
    expect_err(
        read_all(&path, &too_long),
        &["r.mcap", "/plan/expert", "log time 1000000000", "shorter"],
    );
}

#[test]
fn directory_is_read_in_file_order() {
    fn is_send<T: Send>(_: &T) {}
    let d = tmp("dir");
    let a = synth::samples(6, 3, &SIZES[..2], false);
    let mut b = synth::samples(7, 2, &SIZES[..2], false);
    for s in &mut b {
        s.timestamp_ns += 100_000_000_000;
    }
    // Written in reverse name order: the reader sorts by name.
    write(
        &d.join("b.mcap"),
        &b,
        &WriterOptions::default(),
        ImageFormat::Png,
    );
    write(
        &d.join("a.mcap"),
        &a,
        &WriterOptions::default(),
        ImageFormat::Png,
    );
    std::fs::write(d.join("notes.txt"), "not an mcap").unwrap();
    let stream = open_samples(&d, &ReadOptions::default()).unwrap();
    is_send(&stream);
    let got: Vec<Sample> = stream.map(|s| s.unwrap()).collect();
    assert_eq!(got, [a, b].concat());
    let empty = tmp("empty");
    assert!(open_samples(&empty, &ReadOptions::default()).is_err());
}

// ---- bad input: each error names the file, the topic and the log time ----

/// Copy `src` to `dst` message by message; `edit(topic, log_time, data)` returns the new
/// payload or None to drop the message.
fn rewrite(src: &Path, dst: &Path, mut edit: impl FnMut(&str, u64, &[u8]) -> Option<Vec<u8>>) {
    let bytes = std::fs::read(src).unwrap();
    let mut w =
        ::mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(dst).unwrap())).unwrap();
    for m in ::mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if let Some(data) = edit(&m.channel.topic, m.log_time, &m.data) {
            w.write(&::mcap::Message {
                data: data.into(),
                ..m
            })
            .unwrap();
        }
    }
    w.finish().unwrap();
}

fn good_file(d: &Path, n: usize) -> (PathBuf, Vec<Sample>) {
    let path = d.join("good.mcap");
    let s = synth::samples(8, n, &[(20, 10), (12, 8)], true);
    write(
        &path,
        &s,
        &WriterOptions {
            chunk_size: 8192,
            compression: Compression::Zstd,
        },
        ImageFormat::Png,
    );
    (path, s)
}

use prost::Message as _;

#[test]
fn missing_required_topic() {
    let d = tmp("missing");
    let (good, s) = good_file(&d, 4);
    let t2 = s[2].timestamp_ns;
    let bad = d.join("nolift.mcap");
    rewrite(&good, &bad, |topic, t, data| {
        (!(topic == "/cam/left/image" && t == t2)).then(|| data.to_vec())
    });
    expect_err(
        read_all(&bad, &ReadOptions::default()),
        &[
            "nolift.mcap",
            "/cam/left/image",
            &format!("log time {t2}"),
            "missing",
        ],
    );
    // No pose source at all (an ntr file stripped to images and calibrations).
    let bad = d.join("nopose.mcap");
    rewrite(&good, &bad, |topic, _, data| {
        (topic.starts_with("/cam/")).then(|| data.to_vec())
    });
    expect_err(
        read_all(&bad, &ReadOptions::default()),
        &[
            "nopose.mcap",
            "ego pose",
            "log time",
            "missing required topic",
        ],
    );
}

#[test]
fn truncated_file() {
    let d = tmp("trunc");
    let (good, _) = good_file(&d, 6);
    let bytes = std::fs::read(&good).unwrap();
    let bad = d.join("cut.mcap");
    std::fs::write(&bad, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let m = expect_err(
        read_all(&bad, &ReadOptions::default()),
        &["cut.mcap", "truncated", "log time"],
    );
    assert!(m.contains("last message on /"), "{m}");
    // Streaming: the samples before the cut come out first.
    let mut st = open_samples(&bad, &ReadOptions::default()).unwrap();
    assert!(st.next().unwrap().is_ok());
}

#[test]
fn bad_crc() {
    let d = tmp("crc");
    let path = d.join("plain.mcap");
    let s = synth::samples(9, 3, &[(8, 8)], false);
    write(
        &path,
        &s,
        &WriterOptions {
            chunk_size: 1024,
            compression: Compression::None,
        },
        ImageFormat::Png,
    );
    let mut bytes = std::fs::read(&path).unwrap();
    // Flip a byte of the second sample's scene name, inside the (uncompressed) chunk.
    let needle = b"\"cameras\"";
    let pos = bytes
        .windows(needle.len())
        .enumerate()
        .filter(|(_, w)| w == needle)
        .nth(1)
        .unwrap()
        .0;
    bytes[pos + 3] ^= 0x20;
    let bad = d.join("flipped.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    expect_err(
        read_all(&bad, &ReadOptions::default()),
        &["flipped.mcap", "bad CRC", "log time"],
    );
    // Compressed chunk: decompression or the CRC catches it, either way an error naming the file.
    let path = d.join("z.mcap");
    write(&path, &s, &WriterOptions::default(), ImageFormat::Png);
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 3;
    bytes[mid] ^= 0xff;
    std::fs::write(&bad, &bytes).unwrap();
    expect_err(read_all(&bad, &ReadOptions::default()), &["flipped.mcap"]);
}

#[test]
fn image_size_mismatch() {
    let d = tmp("size");
    let (good, s) = good_file(&d, 3);
    let t1 = s[1].timestamp_ns;
    let bad = d.join("calib.mcap");
    rewrite(&good, &bad, |topic, t, data| {
        let mut data = data.to_vec();
        if topic == "/cam/front/calibration" && t == t1 {
            let mut c = foxglove::messages::CameraCalibration::decode(&data[..]).unwrap();
            c.width += 1;
            data = c.encode_to_vec();
        }
        Some(data)
    });
    expect_err(
        read_all(&bad, &ReadOptions::default()),
        &[
            "calib.mcap",
            "/cam/front/image",
            &format!("log time {t1}"),
            "size mismatch",
            "20x10",
            "21x10",
        ],
    );
    // Between frames: the second sample's left camera is smaller (calibration agrees).
    let mut s2 = synth::samples(10, 3, &[(20, 10), (12, 8)], false);
    s2[2] = synth::sample(11, s2[2].timestamp_ns, &[(20, 10), (10, 8)], false);
    let bad = d.join("frames.mcap");
    write(&bad, &s2, &WriterOptions::default(), ImageFormat::Png);
    expect_err(
        read_all(&bad, &ReadOptions::default()),
        &[
            "frames.mcap",
            "/cam/left/image",
            &format!("log time {}", s2[2].timestamp_ns),
            "between frames",
        ],
    );
    // Mask and image disagree.
    let bad = d.join("mask.mcap");
    rewrite(&good, &bad, |topic, _, data| {
        let mut data = data.to_vec();
        if topic == "/cam/left/mask" {
            let mut c = foxglove::messages::CompressedImage::decode(&data[..]).unwrap();
            let mut png = Vec::new();
            image::GrayImage::new(3, 3)
                .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
                .unwrap();
            c.data = png.into();
            data = c.encode_to_vec();
        }
        Some(data)
    });
    expect_err(
        read_all(&bad, &ReadOptions::default()),
        &["mask.mcap", "/cam/left/mask", "log time", "mask is 3x3"],
    );
}

#[test]
fn unknown_encoding() {
    let d = tmp("enc");
    let (good, s) = good_file(&d, 2);
    let bad = d.join("webp.mcap");
    rewrite(&good, &bad, |topic, _, data| {
        let mut data = data.to_vec();
        if topic == "/cam/left/image" {
            let mut c = foxglove::messages::CompressedImage::decode(&data[..]).unwrap();
            c.format = "webp".into();
            data = c.encode_to_vec();
        }
        Some(data)
    });
    expect_err(
        read_all(&bad, &ReadOptions::default()),
        &[
            "webp.mcap",
            "/cam/left/image",
            &format!("log time {}", s[0].timestamp_ns),
            "unknown image encoding 'webp'",
        ],
    );
}

#[test]
fn nan_in_pose() {
    let d = tmp("nan");
    let (good, s) = good_file(&d, 3);
    let t1 = s[1].timestamp_ns;
    let bad = d.join("nan.mcap");
    rewrite(&good, &bad, |topic, t, data| {
        let mut data = data.to_vec();
        if topic == "/ego/pose" && t == t1 {
            let mut p = foxglove::messages::PoseInFrame::decode(&data[..]).unwrap();
            p.pose.as_mut().unwrap().position.as_mut().unwrap().y = f64::NAN;
            data = p.encode_to_vec();
        }
        Some(data)
    });
    expect_err(
        read_all(&bad, &ReadOptions::default()),
        &["nan.mcap", "/ego/pose", &format!("log time {t1}"), "NaN"],
    );
}

#[test]
fn directory_with_a_bad_file() {
    let d = tmp("baddir");
    let a = synth::samples(12, 2, &SIZES[..1], false);
    let c = synth::samples(13, 3, &SIZES[..1], false);
    write(
        &d.join("a.mcap"),
        &a,
        &WriterOptions::default(),
        ImageFormat::Png,
    );
    write(
        &d.join("c.mcap"),
        &c,
        &WriterOptions::default(),
        ImageFormat::Png,
    );
    write(
        &d.join("b.mcap"),
        &c,
        &WriterOptions::default(),
        ImageFormat::Png,
    );
    let bytes = std::fs::read(d.join("b.mcap")).unwrap();
    std::fs::write(d.join("b.mcap"), &bytes[..bytes.len() / 2]).unwrap();
    expect_err(
        read_all(&d, &ReadOptions::default()),
        &["b.mcap", "truncated"],
    );
    let opts = ReadOptions {
        skip_bad_files: true,
        ..Default::default()
    };
    let mut st = open_samples(&d, &opts).unwrap();
    let got: Vec<Sample> = st.by_ref().map(|s| s.unwrap()).collect();
    // b.mcap's samples before the cut may have come out; a's and c's all do.
    assert!(
        got.starts_with(&a) && got.ends_with(&c),
        "{} samples",
        got.len()
    );
    let rep = st.report();
    assert_eq!(rep.skipped_files.len(), 1);
    assert!(rep.skipped_files[0].0.ends_with("b.mcap"));
    assert!(rep.skipped_files[0].1.contains("truncated"));
    assert_eq!(rep.files.len(), 3);
}

// ---- other tools' layout: nuScenes-to-MCAP style ----

struct FxWriter {
    w: ::mcap::Writer<std::io::BufWriter<std::fs::File>>,
    chans: std::collections::HashMap<String, u16>,
}

impl FxWriter {
    fn new(path: &Path) -> Self {
        FxWriter {
            w: ::mcap::Writer::new(std::io::BufWriter::new(
                std::fs::File::create(path).unwrap(),
            ))
            .unwrap(),
            chans: Default::default(),
        }
    }
    fn log<T: foxglove::Encode + prost::Message>(&mut self, topic: &str, t: u64, m: &T) {
        let id = match self.chans.get(topic) {
            Some(&id) => id,
            None => {
                let s = T::get_schema().unwrap();
                let sid = self.w.add_schema(&s.name, "protobuf", &s.data).unwrap();
                let id = self
                    .w
                    .add_channel(sid, topic, "protobuf", &Default::default())
                    .unwrap();
                self.chans.insert(topic.into(), id);
                id
            }
        };
        let header = ::mcap::records::MessageHeader {
            channel_id: id,
            sequence: 0,
            log_time: t,
            publish_time: t,
        };
        self.w
            .write_to_known_channel(&header, &m.encode_to_vec())
            .unwrap();
    }
    fn finish(mut self) {
        self.w.finish().unwrap();
    }
}

/// Straight drive along heading 0.3 with s(t) = 5 t + t^2 (speed 5 + 2t, acceleration 2).
fn world_pose(t: f64) -> (f64, f64, f64) {
    let s = 5.0 * t + t * t;
    (100.0 + s * 0.3f64.cos(), -20.0 + s * 0.3f64.sin(), 0.3)
}

fn q_yaw(h: f64) -> foxglove::messages::Quaternion {
    foxglove::messages::Quaternion {
        x: 0.0,
        y: 0.0,
        z: (h / 2.0).sin(),
        w: (h / 2.0).cos(),
    }
}

fn write_nuscenes_like(path: &Path, seconds: f64, nan_at: Option<u64>) -> Vec<u64> {
    use foxglove::messages as fm;
    let mut w = FxWriter::new(path);
    let t0 = 1_600_000_000_000_000_000u64;
    let ms = 1_000_000u64;
    let png = |wd: u32, ht: u32, v: u8| {
        let mut out = Vec::new();
        image::RgbImage::from_pixel(wd, ht, image::Rgb([v, 2 * v, 255 - v]))
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    };
    let mut front_times = Vec::new();
    // Merge three streams in time order: /tf at 100 Hz, cameras at 12 Hz (back 20 ms later).
    let mut events: Vec<(u64, u8)> = Vec::new();
    let n_tf = (seconds * 100.0) as u64;
    events.extend((0..=n_tf).map(|i| (t0 + i * 10 * ms, 0)));
    let n_cam = (seconds * 12.0) as u64;
    events.extend((0..n_cam).map(|i| (t0 + 5 * ms + i * 1_000_000_000 / 12, 1)));
    events.extend((0..n_cam).map(|i| (t0 + 25 * ms + i * 1_000_000_000 / 12, 2)));
    events.sort();
    for (t, kind) in events {
        let ts = Some(fm::Timestamp::new(
            (t / 1_000_000_000) as u32,
            (t % 1_000_000_000) as u32,
        ));
        match kind {
            0 => {
                let (x, y, h) = world_pose((t - t0) as f64 * 1e-9);
                let y = if nan_at == Some(t) { f64::NAN } else { y };
                w.log(
                    "/tf",
                    t,
                    &fm::FrameTransform {
                        timestamp: ts,
                        parent_frame_id: "map".into(),
                        child_frame_id: "base_link".into(),
                        translation: Some(fm::Vector3 { x, y, z: 0.0 }),
                        rotation: Some(q_yaw(h)),
                    },
                );
                // Ignored topics and an identity /pose in the ego frame (as nuscenes2mcap writes).
                w.log(
                    "/LIDAR_TOP",
                    t,
                    &fm::CompressedImage {
                        timestamp: ts,
                        frame_id: "lidar_top".into(),
                        data: vec![1, 2, 3].into(),
                        format: "bin".into(),
                    }
                    .clone(),
                );
                w.log(
                    "/pose",
                    t,
                    &fm::PoseInFrame {
                        timestamp: ts,
                        frame_id: "base_link".into(),
                        pose: Some(fm::Pose {
                            position: Some(fm::Vector3 {
                                x: 0.0,
                                y: 0.0,
                                z: 0.0,
                            }),
                            orientation: Some(q_yaw(0.0)),
                        }),
                    },
                );
            }
            1 => {
                front_times.push(t);
                w.log(
                    "/tf",
                    t,
                    &fm::FrameTransform {
                        timestamp: ts,
                        parent_frame_id: "base_link".into(),
                        child_frame_id: "cam_front".into(),
                        translation: Some(fm::Vector3 {
                            x: 1.5,
                            y: 0.0,
                            z: 1.6,
                        }),
                        rotation: Some(fm::Quaternion {
                            x: -0.5,
                            y: 0.5,
                            z: -0.5,
                            w: 0.5,
                        }),
                    },
                );
                w.log(
                    "/CAM_FRONT/image_rect_compressed",
                    t,
                    &fm::CompressedImage {
                        timestamp: ts,
                        frame_id: "cam_front".into(),
                        data: png(16, 8, 10).into(),
                        format: "png".into(),
                    },
                );
                w.log(
                    "/CAM_FRONT/camera_info",
                    t,
                    &fm::CameraCalibration {
                        timestamp: ts,
                        frame_id: "cam_front".into(),
                        width: 16,
                        height: 8,
                        k: vec![20.0, 0.0, 8.0, 0.0, 21.0, 4.0, 0.0, 0.0, 1.0],
                        ..Default::default()
                    },
                );
            }
            _ => {
                // RawImage bgr8 with row padding.
                let (wd, ht, step) = (6u32, 4u32, 20u32);
                let mut data = vec![0u8; (step * ht) as usize];
                for r in 0..ht as usize {
                    for c in 0..wd as usize {
                        data[r * step as usize + c * 3..][..3].copy_from_slice(&[30, 20, 10]);
                    }
                }
                w.log(
                    "/CAM_BACK/image_raw",
                    t,
                    &fm::RawImage {
                        timestamp: ts,
                        frame_id: "cam_back".into(),
                        width: wd,
                        height: ht,
                        encoding: "bgr8".into(),
                        step,
                        data: data.into(),
                    },
                );
                w.log(
                    "/CAM_BACK/camera_info",
                    t,
                    &fm::CameraCalibration {
                        timestamp: ts,
                        frame_id: "cam_back".into(),
                        width: wd,
                        height: ht,
                        k: vec![5.0, 0.0, 3.0, 0.0, 5.0, 2.0, 0.0, 0.0, 1.0],
                        ..Default::default()
                    },
                );
            }
        }
    }
    w.finish();
    front_times
}

#[test]
fn reads_nuscenes_style_layout() {
    let d = tmp("nusc");
    let path = d.join("NuScenes-v1.0-mini-scene-0061.mcap");
    let fronts = write_nuscenes_like(&path, 6.0, None);
    let opts = ReadOptions::default(); // 8 poses at 0.5 s: the last 4 s have no future
    let mut st = open_samples(&path, &opts).unwrap();
    let got: Vec<Sample> = st.by_ref().map(|s| s.unwrap()).collect();
    let t0 = 1_600_000_000_000_000_000u64;
    let expected: Vec<u64> = fronts
        .iter()
        .copied()
        .filter(|&t| t + 4_000_000_000 <= t0 + 6_000_000_000)
        .collect();
    assert_eq!(
        got.iter().map(|s| s.timestamp_ns).collect::<Vec<_>>(),
        expected
    );
    for s in &got {
        assert_eq!(s.scene, "NuScenes-v1.0-mini-scene-0061");
        let names: Vec<&str> = s.cameras.iter().map(|c| c.calib.name.as_str()).collect();
        assert_eq!(names, ["front", "back"]);
        let (f, b) = (&s.cameras[0], &s.cameras[1]);
        assert_eq!(
            (
                f.calib.width,
                f.calib.height,
                f.calib.fx,
                f.calib.fy,
                f.calib.cx,
                f.calib.cy
            ),
            (16, 8, 20.0, 21.0, 8.0, 4.0)
        );
        assert_eq!(&f.rgb[..3], &[10, 20, 245]);
        assert_eq!(b.rgb.len(), 6 * 4 * 3);
        assert!(b.rgb.chunks(3).all(|p| p == [10, 20, 30]), "bgr8 -> rgb");
        assert!(f.mask_bits.is_empty());
        let fwd = f.calib.cam_to_ego.transform_vector3(glam::Vec3::Z);
        assert!(
            (fwd - glam::Vec3::X).length() < 1e-6,
            "optical z maps to ego x: {fwd}"
        );
        assert!((f.calib.cam_to_ego.translation - glam::Vec3A::new(1.5, 0.0, 1.6)).length() < 1e-6);
        assert_eq!(
            b.calib.cam_to_ego,
            glam::Affine3A::IDENTITY,
            "no tf for cam_back"
        );
        // Ego state and expert by finite differences / interpolation of the pose stream.
        let tt = (s.timestamp_ns - t0) as f64 * 1e-9;
        let (x, y, h) = world_pose(tt);
        assert!((s.ego.pose.x as f64 - x).abs() < 1e-3 && (s.ego.pose.y as f64 - y).abs() < 1e-3);
        assert!((s.ego.pose.heading as f64 - h).abs() < 1e-6);
        assert!(
            (s.ego.velocity[0] as f64 - (5.0 + 2.0 * tt)).abs() < 1e-2,
            "v {:?} at {tt}",
            s.ego.velocity
        );
        assert!(s.ego.velocity[1].abs() < 1e-2);
        assert!(
            (s.ego.acceleration[0] as f64 - 2.0).abs() < 5e-2,
            "a {:?} at {tt}",
            s.ego.acceleration
        );
        assert!(s.ego.acceleration[1].abs() < 5e-2);
        assert_eq!(s.ego.command, DrivingCommand::Straight);
        assert_eq!(s.expert.poses.len(), 8);
        assert_eq!(s.expert.dt, 0.5);
        let s0 = 5.0 * tt + tt * tt;
        for (k, p) in s.expert.poses.iter().enumerate() {
            let tk = tt + 0.5 * (k + 1) as f64;
            let ds = 5.0 * tk + tk * tk - s0;
            assert!(
                (p.x as f64 - ds).abs() < 1e-3 && p.y.abs() < 1e-3 && p.heading.abs() < 1e-4,
                "pose {k}: {p:?} vs {ds}"
            );
        }
        assert!(s.raters.is_empty() && s.geometry.is_none());
    }
    let rep = st.report();
    assert!(rep.topics["/LIDAR_TOP"].messages > 0 && !rep.topics["/LIDAR_TOP"].used);
    assert!(rep.topics["/CAM_FRONT/image_rect_compressed"].used);
    assert!(
        rep.dropped.keys().any(|k| k.contains("future")),
        "{:?}",
        rep.dropped
    );
    assert!(
        rep.warnings.iter().any(|w| w.contains("cam_back")),
        "{:?}",
        rep.warnings
    );
    // A 20-pose 4 Hz horizon (Waymo-style) from the same poses.
    let opts = ReadOptions {
        horizon: 20,
        dt: 0.25,
        cameras: vec!["back".into()],
        ..Default::default()
    };
    let got: Vec<Sample> = open_samples(&path, &opts)
        .unwrap()
        .map(|s| s.unwrap())
        .collect();
    assert_eq!(
        got.len(),
        (0..72u64)
            .filter(|k| 25_000_000 + k * 1_000_000_000 / 12 + 5_000_000_000 <= 6_000_000_000)
            .count(),
        "5 s horizon, back camera times"
    );
    assert!(got.iter().all(|s| s.expert.poses.len() == 20
        && s.cameras.len() == 1
        && s.cameras[0].calib.name == "back"));
}

/// A log whose ego pose is only a `foxglove.PoseInFrame` on `/pose` in frame `map` (no `/tf`),
/// the motion of `world_pose`: poses at `pose_hz` from t0 to t0 + `seconds`, the front camera
/// (PNG, its calibration beside it) at `cam_hz` from t0 + 3 ms on. In log-time order, or topic
/// by topic (every image and calibration, then every pose). Returns the image times and the
/// last pose time.
fn write_pose_only(
    path: &Path,
    seconds: f64,
    cam_hz: f64,
    pose_hz: f64,
    by_topic: bool,
) -> (Vec<u64>, u64) {
    use foxglove::messages as fm;
    let t0 = 1_600_000_000_000_000_000u64;
    let at = |i: u64, hz: f64, off: u64| t0 + off + (i as f64 * 1e9 / hz).round() as u64;
    let poses: Vec<u64> = (0..)
        .map(|i| at(i, pose_hz, 0))
        .take_while(|&t| t <= t0 + (seconds * 1e9) as u64)
        .collect();
    let images: Vec<u64> = (0..)
        .map(|i| at(i, cam_hz, 3_000_000))
        .take_while(|&t| t <= t0 + (seconds * 1e9) as u64)
        .collect();
    // (time, topic order, is pose)
    let mut events: Vec<(u64, u8, bool)> = images.iter().map(|&t| (t, 0, false)).collect();
    events.extend(poses.iter().map(|&t| (t, 1, true)));
    if by_topic {
        events.sort_by_key(|e| (e.1, e.0));
    } else {
        events.sort();
    }
    let mut png = Vec::new();
    image::RgbImage::from_pixel(8, 6, image::Rgb([40, 80, 120]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let mut w = FxWriter::new(path);
    for (t, _, is_pose) in events {
        let ts = Some(fm::Timestamp::new(
            (t / 1_000_000_000) as u32,
            (t % 1_000_000_000) as u32,
        ));
        if is_pose {
            let (x, y, h) = world_pose((t - t0) as f64 * 1e-9);
            w.log(
                "/pose",
                t,
                &fm::PoseInFrame {
                    timestamp: ts,
                    frame_id: "map".into(),
                    pose: Some(fm::Pose {
                        position: Some(fm::Vector3 { x, y, z: 0.0 }),
                        orientation: Some(q_yaw(h)),
                    }),
                },
            );
        } else {
            w.log(
                "/CAM_FRONT/image_rect_compressed",
                t,
                &fm::CompressedImage {
                    timestamp: ts,
                    frame_id: "cam_front".into(),
                    data: png.clone().into(),
                    format: "png".into(),
                },
            );
            w.log(
                "/CAM_FRONT/camera_info",
                t,
                &fm::CameraCalibration {
                    timestamp: ts,
                    frame_id: "cam_front".into(),
                    width: 8,
                    height: 6,
                    k: vec![10.0, 0.0, 4.0, 0.0, 10.0, 3.0, 0.0, 0.0, 1.0],
                    ..Default::default()
                },
            );
        }
    }
    w.finish();
    (images, *poses.last().unwrap())
}

/// Pose-only logs (`/pose` in `map`, no `/tf`) at pose rates other than the camera's 12 Hz, in
/// log-time order and written topic by topic: every camera frame with 5 s of future poses is a
/// sample, its ego state and expert from the interpolated poses; `ntr data-info` (stored
/// horizon, i.e. derived at 5 s) counts the same samples.
#[test]
fn reads_pose_only_logs_at_other_rates() {
    let d = tmp("pose_only");
    let t0 = 1_600_000_000_000_000_000u64;
    for (pose_hz, by_topic) in [(10.0, false), (10.0, true), (5.0, false), (20.0, true)] {
        let name = format!("pose{pose_hz}hz{}", if by_topic { "-by-topic" } else { "" });
        let path = d.join(format!("{name}.mcap"));
        let (images, last_pose) = write_pose_only(&path, 12.0, 12.0, pose_hz, by_topic);
        let want: Vec<u64> = images
            .iter()
            .copied()
            .filter(|&t| t + 5_000_000_000 <= last_pose)
            .collect();
        assert!(want.len() > 70, "{name}: {} frames", want.len());
        let opts = ReadOptions {
            horizon: 10,
            dt: 0.5,
            ..Default::default()
        };
        let mut st = open_samples(&path, &opts).unwrap();
        let got: Vec<Sample> = st.by_ref().map(|s| s.unwrap()).collect();
        let times: Vec<u64> = got.iter().map(|s| s.timestamp_ns).collect();
        assert_eq!(times, want, "{name}: {:?}", st.report().dropped);
        // Linear interpolation between poses `step` apart is off by up to a step^2 / 8 (a = 2).
        let step = 1.0 / pose_hz;
        for s in &got {
            let tt = (s.timestamp_ns - t0) as f64 * 1e-9;
            let (x, y, h) = world_pose(tt);
            let p = s.ego.pose;
            assert!(
                (p.x as f64 - x).hypot(p.y as f64 - y) < step * step / 4.0 + 1e-3
                    && (p.heading as f64 - h).abs() < 1e-6,
                "{name} at {tt}: pose {p:?}"
            );
            assert!(
                (s.ego.velocity[0] as f64 - (5.0 + 2.0 * tt)).abs() < 2e-2
                    && s.ego.velocity[1].abs() < 1e-2,
                "{name} at {tt}: velocity {:?}",
                s.ego.velocity
            );
            assert!(
                (s.ego.acceleration[0] as f64 - 2.0).abs() < 0.1,
                "{name} at {tt}: acceleration {:?}",
                s.ego.acceleration
            );
            assert_eq!(s.expert.poses.len(), 10);
            let s0 = 5.0 * tt + tt * tt;
            for (k, q) in s.expert.poses.iter().enumerate() {
                let tk = tt + 0.5 * (k + 1) as f64;
                let ds = 5.0 * tk + tk * tk - s0;
                assert!(
                    (q.x as f64 - ds).abs() < step * step / 4.0 + 1e-3 && q.y.abs() < 1e-3,
                    "{name} at {tt}, pose {k}: {q:?} vs {ds}"
                );
            }
            assert_eq!(s.cameras.len(), 1);
            assert_eq!(s.cameras[0].calib.name, "front");
        }
        // ntr data-info with its defaults: every sample that has 5 s of future poses.
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_ntr"))
            .arg("data-info")
            .arg(&path)
            .env("NTR_QUIET", "1")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            text.contains(&format!("samples:   {}\n", want.len()))
                && text.contains("10 poses at 0.5 s"),
            "{name}: want {} samples:\n{text}",
            want.len()
        );
    }
}

#[test]
fn nan_in_foreign_pose() {
    let d = tmp("nanf");
    let path = d.join("nan_tf.mcap");
    let t_bad = 1_600_000_000_000_000_000u64 + 1_230_000_000;
    write_nuscenes_like(&path, 3.0, Some(t_bad));
    expect_err(
        read_all(&path, &ReadOptions::default()),
        &["nan_tf.mcap", "/tf", &format!("log time {t_bad}"), "NaN"],
    );
}

#[test]
fn python_mcap_reads_our_files() {
    let d = tmp("py");
    let path = d.join("py.mcap");
    let mut samples = synth::samples(14, 3, &SIZES[..2], true);
    // Every sample with geometry and a rater, so that every Foxglove topic is there.
    let donor = synth::samples(21, 6, &SIZES[..2], true);
    let geometry = donor.iter().find_map(|x| x.geometry.clone());
    let rater = donor.iter().find_map(|x| x.raters.first().cloned());
    for x in &mut samples {
        x.geometry = geometry.clone();
        x.raters = rater.clone().into_iter().collect();
    }
    write(&path, &samples, &WriterOptions::default(), ImageFormat::Png);
    let Some(stdout) = common::run_python(
        "mcap, mcap_protobuf",
        "NTR_REQUIRE_PY_MCAP",
        "read_mcap.py",
        &[&path],
    ) else {
        return;
    };
    assert!(
        stdout.contains("/cam/front/image foxglove.CompressedImage 3"),
        "{stdout}"
    );
    assert!(stdout.contains("/ego/state ntr.EgoState 3"), "{stdout}");
    let (w, h) = SIZES[0];
    assert!(
        stdout.contains(&format!("decoded /cam/front/image png {w}x{h}")),
        "{stdout}"
    );
    let n = samples[0].expert.poses.len();
    for want in [
        "protobuf /scene/update SceneUpdate entities".to_string(),
        format!("protobuf /plan/expert/poses PosesInFrame poses {n} frame ego"),
        "protobuf /plan/raters/0/poses PosesInFrame".into(),
        "protobuf /cam/front/mask_color CompressedImage".into(),
        "/scene/update foxglove.SceneUpdate 3".into(),
    ] {
        assert!(stdout.contains(&want), "missing '{want}' in:\n{stdout}");
    }
}

#[test]
fn data_info_command() {
    let d = tmp("info");
    let (good, s) = good_file(&d, 3);
    let run = |p: &Path| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_ntr"))
            .arg("data-info")
            .arg(p)
            .env("NTR_QUIET", "1")
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
        )
    };
    let (code, out) = run(&good);
    assert_eq!(code, Some(0), "{out}");
    for want in [
        "samples:   3",
        "front        20x10 (3)",
        "left         12x8 (3)",
        "8 poses at 0.5 s (3)",
        "/cam/front/image",
        "foxglove.CompressedImage",
        "time span: 1.000000000 .. 2.000000000 (1.000 s)",
        "problems:  none",
        "verdict:   usable",
    ] {
        assert!(out.contains(want), "missing '{want}' in:\n{out}");
    }
    // A directory with a truncated file and a nuScenes-style file with ignored topics.
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(d.join("cut.mcap"), &bytes[..bytes.len() / 2]).unwrap();
    write_nuscenes_like(&d.join("nusc.mcap"), 5.0, None);
    let (code, out) = run(&d);
    assert_eq!(code, Some(1), "{out}");
    for want in [
        "3 files",
        "cut.mcap: truncated file",
        "/LIDAR_TOP",
        "topics ignored:",
        "not enough future",
        "NOT usable as it is",
    ] {
        assert!(out.contains(want), "missing '{want}' in:\n{out}");
    }
    let ignored = &out[out.find("topics ignored:").unwrap()..];
    assert!(ignored.contains("/LIDAR_TOP"));
    // Nothing usable at all.
    let empty = d.join("junk.mcap");
    std::fs::write(&empty, b"not an mcap file").unwrap();
    let (code, out) = run(&empty);
    assert_eq!(code, Some(1), "{out}");
    assert!(
        out.contains("not an MCAP file") && out.contains("verdict:   NOT usable"),
        "{out}"
    );
    let _ = s;
}

// ---- log-time order, damaged summaries, files that are not MCAP ----

/// Every message of `src`, in file order (the file's bytes live until the test ends).
fn messages(src: &Path) -> Vec<::mcap::Message<'static>> {
    let bytes: &'static [u8] = Box::leak(std::fs::read(src).unwrap().into_boxed_slice());
    ::mcap::MessageStream::new(bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .collect()
}

/// Writes `groups` of messages in that order; each group ends its chunk when `chunk_per_group`
/// (so chunks follow the groups' order), else chunks are cut every 4 kB.
fn write_groups(dst: &Path, groups: &[Vec<::mcap::Message<'static>>], chunk_per_group: bool) {
    let f = std::io::BufWriter::new(std::fs::File::create(dst).unwrap());
    let mut w = ::mcap::WriteOptions::new()
        .chunk_size((!chunk_per_group).then_some(4096))
        .create(f)
        .unwrap();
    for g in groups {
        for m in g {
            w.write(m).unwrap();
        }
        if chunk_per_group {
            w.flush().unwrap();
        }
    }
    w.finish().unwrap();
}

fn read_with_report(path: &Path) -> (Vec<Sample>, ReadReport) {
    let mut st = open_samples(path, &ReadOptions::default()).unwrap();
    let v = st.by_ref().collect::<ntr::Result<Vec<_>>>().unwrap();
    (v, st.into_report())
}

#[test]
fn file_written_topic_by_topic_reads_in_log_time_order() {
    let d = tmp("topics");
    let (good, s) = good_file(&d, 4);
    let mut by_topic: std::collections::BTreeMap<String, Vec<_>> = Default::default();
    for m in messages(&good) {
        by_topic.entry(m.channel.topic.clone()).or_default().push(m);
    }
    let groups: Vec<_> = by_topic.into_values().collect();
    let path = d.join("by_topic.mcap");
    write_groups(&path, &groups, false);
    // The file really is out of order: log times go back between topics.
    let times: Vec<u64> = messages(&path).iter().map(|m| m.log_time).collect();
    assert!(times.windows(2).any(|w| w[1] < w[0]));
    let (got, report) = read_with_report(&path);
    assert_eq!(got, s);
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    assert!(report.dropped.is_empty(), "{:?}", report.dropped);
}

#[test]
fn chunks_in_reverse_time_order() {
    let d = tmp("chunks");
    let (good, s) = good_file(&d, 4);
    let mut by_time: std::collections::BTreeMap<u64, Vec<_>> = Default::default();
    for m in messages(&good) {
        by_time.entry(m.log_time).or_default().push(m);
    }
    let groups: Vec<_> = by_time.into_values().rev().collect();
    let path = d.join("reversed.mcap");
    write_groups(&path, &groups, true);
    let bytes = std::fs::read(&path).unwrap();
    let chunks = ::mcap::Summary::read(&bytes)
        .unwrap()
        .unwrap()
        .chunk_indexes;
    assert!(chunks.len() >= 4);
    assert!(chunks[0].message_start_time > chunks[chunks.len() - 1].message_start_time);
    let (got, report) = read_with_report(&path);
    assert_eq!(got, s);
    assert!(report.dropped.is_empty(), "{:?}", report.dropped);
}

#[test]
fn unchunked_file_reads_in_file_order_with_a_warning() {
    let d = tmp("unchunked");
    let (good, s) = good_file(&d, 3);
    let path = d.join("flat.mcap");
    let f = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let mut w = ::mcap::WriteOptions::new()
        .use_chunks(false)
        .create(f)
        .unwrap();
    for m in messages(&good) {
        w.write(&m).unwrap();
    }
    w.finish().unwrap();
    let (got, report) = read_with_report(&path);
    assert_eq!(got, s);
    assert!(
        report
            .warnings
            .iter()
            .any(|w| w.contains("flat.mcap") && w.contains("no chunk indexes")),
        "{:?}",
        report.warnings
    );
}

#[test]
fn cut_or_corrupt_summary_keeps_every_sample() {
    let d = tmp("summary_damage");
    let (good, s) = good_file(&d, 4);
    let bytes = std::fs::read(&good).unwrap();
    let cut = d.join("cut100.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() - 100]).unwrap();
    let (got, report) = read_with_report(&cut);
    assert_eq!(got, s);
    assert!(
        report
            .warnings
            .iter()
            .any(|w| w.contains("cut100.mcap") && w.contains("footer") && w.contains("file order")),
        "{:?}",
        report.warnings
    );
    // A flipped byte inside the summary section (its start is in the footer).
    let footer = bytes.len() - 8 - 29;
    let start = u64::from_le_bytes(bytes[footer + 9..footer + 17].try_into().unwrap()) as usize;
    let mut bad = bytes.clone();
    bad[start + 12] ^= 0x55;
    let corrupt = d.join("corrupt_summary.mcap");
    std::fs::write(&corrupt, &bad).unwrap();
    let (got, report) = read_with_report(&corrupt);
    assert_eq!(got, s);
    assert!(
        report
            .warnings
            .iter()
            .any(|w| w.contains("corrupt summary") && w.contains("file order")),
        "{:?}",
        report.warnings
    );
    // A chunk index pointing at the wrong byte (summary CRC left out, so only the chunk
    // header check sees it).
    let mut chunks = ::mcap::Summary::read(&bytes)
        .unwrap()
        .unwrap()
        .chunk_indexes;
    chunks[1].chunk_start_offset += 1;
    let moved = chunk_header_mismatch(&good, &d.join("moved_index.mcap"), &chunks);
    let (got, report) = read_with_report(&moved);
    assert_eq!(got, s);
    assert!(
        report
            .warnings
            .iter()
            .any(|w| w.contains("does not match its index")),
        "{:?}",
        report.warnings
    );
}

/// `src`'s data section followed by a summary holding `chunks` as its chunk indexes (and
/// the channels and schemas), with no summary CRC.
fn chunk_header_mismatch(
    src: &Path,
    dst: &Path,
    chunks: &[::mcap::records::ChunkIndex],
) -> PathBuf {
    use std::io::Write;
    let bytes = std::fs::read(src).unwrap();
    let summary = ::mcap::Summary::read(&bytes).unwrap().unwrap();
    let footer = bytes.len() - 8 - 29;
    let start = u64::from_le_bytes(bytes[footer + 9..footer + 17].try_into().unwrap()) as usize;
    let mut out = bytes[..start].to_vec();
    let record = |out: &mut Vec<u8>, op: u8, body: &[u8]| {
        out.push(op);
        out.extend((body.len() as u64).to_le_bytes());
        out.extend(body);
    };
    let summary_start = out.len() as u64;
    for c in chunks {
        let mut b = Vec::new();
        for v in [
            c.message_start_time,
            c.message_end_time,
            c.chunk_start_offset,
            c.chunk_length,
        ] {
            b.extend(v.to_le_bytes());
        }
        b.extend(((c.message_index_offsets.len() * 10) as u32).to_le_bytes());
        for (k, v) in &c.message_index_offsets {
            b.extend(k.to_le_bytes());
            b.extend(v.to_le_bytes());
        }
        b.extend(c.message_index_length.to_le_bytes());
        b.extend((c.compression.len() as u32).to_le_bytes());
        b.extend(c.compression.as_bytes());
        b.extend(c.compressed_size.to_le_bytes());
        b.extend(c.uncompressed_size.to_le_bytes());
        record(&mut out, ::mcap::records::op::CHUNK_INDEX, &b);
    }
    let str_ = |b: &mut Vec<u8>, s: &str| {
        b.extend((s.len() as u32).to_le_bytes());
        b.extend(s.as_bytes());
    };
    for sc in summary.schemas.values() {
        let mut b = sc.id.to_le_bytes().to_vec();
        str_(&mut b, &sc.name);
        str_(&mut b, &sc.encoding);
        b.extend((sc.data.len() as u32).to_le_bytes());
        b.extend(sc.data.iter());
        record(&mut out, ::mcap::records::op::SCHEMA, &b);
    }
    for ch in summary.channels.values() {
        let mut b = ch.id.to_le_bytes().to_vec();
        b.extend(ch.schema.as_ref().map_or(0, |s| s.id).to_le_bytes());
        str_(&mut b, &ch.topic);
        str_(&mut b, &ch.message_encoding);
        b.extend(0u32.to_le_bytes());
        record(&mut out, ::mcap::records::op::CHANNEL, &b);
    }
    let mut b = summary_start.to_le_bytes().to_vec();
    b.extend(0u64.to_le_bytes());
    b.extend(0u32.to_le_bytes());
    record(&mut out, ::mcap::records::op::FOOTER, &b);
    out.extend(::mcap::MAGIC);
    std::fs::File::create(dst).unwrap().write_all(&out).unwrap();
    dst.to_path_buf()
}

#[test]
fn empty_and_text_files_are_not_mcap() {
    let d = tmp("notmcap");
    for (name, bytes) in [
        ("empty.mcap", &b""[..]),
        (
            "notes.mcap",
            &b"just some text, long enough to look like a file\n"[..],
        ),
        ("short.mcap", &b"\x89MC"[..]),
    ] {
        let p = d.join(name);
        std::fs::write(&p, bytes).unwrap();
        let m = expect_err(
            read_all(&p, &ReadOptions::default()),
            &[name, "not an MCAP file"],
        );
        assert!(!m.contains("truncated"), "{m}");
    }
}

#[test]
fn truncated_data_section_yields_the_samples_before_the_cut() {
    let d = tmp("trunc_prefix");
    let (good, s) = good_file(&d, 6);
    let bytes = std::fs::read(&good).unwrap();
    let bad = d.join("cut.mcap");
    std::fs::write(&bad, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let mut got = Vec::new();
    let mut st = open_samples(&bad, &ReadOptions::default()).unwrap();
    let err = loop {
        match st.next() {
            Some(Ok(x)) => got.push(x),
            Some(Err(e)) => break e.to_string(),
            None => panic!("expected an error after {} samples", got.len()),
        }
    };
    assert!(err.contains("truncated"), "{err}");
    assert!(!got.is_empty() && got.len() < s.len());
    assert_eq!(got[..], s[..got.len()]);
    assert!(st.next().is_none());
}

// ---- Foxglove-standard topics ----

fn yaw_of(q: &foxglove::messages::Quaternion) -> f64 {
    (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z))
}

fn check_poses(m: &foxglove::messages::PosesInFrame, tr: &Trajectory) {
    assert_eq!(m.frame_id, "ego");
    assert_eq!(m.poses.len(), tr.poses.len());
    for (p, want) in m.poses.iter().zip(&tr.poses) {
        let pos = p.position.unwrap();
        assert_eq!((pos.x as f32, pos.y as f32), (want.x, want.y));
        let dh = yaw_of(&p.orientation.unwrap()) - want.heading as f64;
        assert!(dh.sin().abs() < 1e-6, "heading {dh}");
    }
}

#[test]
fn foxglove_topics_are_written_and_decode() {
    use foxglove::messages as fm;
    let d = tmp("foxglove");
    let path = d.join("fox.mcap");
    let (w, h) = (20, 10);
    let s = synth::samples(21, 6, &[(w, h)], true);
    assert!(s.iter().any(|x| x.geometry.is_some()) && s.iter().any(|x| !x.raters.is_empty()));
    write(&path, &s, &WriterOptions::default(), ImageFormat::Png);
    let at = |t: u64| s.iter().find(|x| x.timestamp_ns == t).unwrap();
    let mut counts: std::collections::BTreeMap<String, usize> = Default::default();
    for m in messages(&path) {
        let x = at(m.log_time);
        let schema = m.channel.schema.as_ref().unwrap().name.as_str();
        let topic = m.channel.topic.as_str();
        match topic {
            "/scene/update" => {
                assert_eq!(schema, "foxglove.SceneUpdate");
                let u = fm::SceneUpdate::decode(&m.data[..]).unwrap();
                let g = x.geometry.as_ref().unwrap();
                assert_eq!(u.deletions[0].r#type, 1, "delete all first");
                let e = |id: &str| u.entities.iter().find(|e| e.id == id).unwrap();
                assert!(u.entities.iter().all(|e| e.frame_id == "ego"));
                assert_eq!(e("drivable_area").lines.len(), g.drivable_area.len());
                assert_eq!(e("route").lines[0].points.len(), g.route.len());
                for (i, a) in g.agents.iter().enumerate() {
                    let c = &e(&format!("agent/{i}")).cubes[0];
                    let (size, pos) = (c.size.unwrap(), c.pose.unwrap().position.unwrap());
                    assert_eq!((size.x as f32, size.y as f32), (a.length, a.width));
                    assert_eq!(size.z, agent_height(a.kind));
                    assert_eq!((pos.x as f32, pos.y as f32), (a.poses[0].x, a.poses[0].y));
                }
                for (i, l) in g.traffic_lights.iter().enumerate() {
                    let e = e(&format!("traffic_light/{i}"));
                    let state = format!("{:?}", l.states[0]).to_lowercase();
                    assert_eq!(e.metadata[0].value, state);
                    let c = e.lines[0].color.unwrap();
                    let want = match l.states[0] {
                        LightState::Red => (1.0, 0.1),
                        LightState::Green => (0.1, 0.9),
                        LightState::Yellow => (1.0, 0.85),
                        LightState::Unknown => (0.5, 0.5),
                    };
                    assert_eq!((c.r, c.g), want, "{state}");
                }
            }
            "/plan/expert/poses" => {
                assert_eq!(schema, "foxglove.PosesInFrame");
                check_poses(&fm::PosesInFrame::decode(&m.data[..]).unwrap(), &x.expert);
            }
            t if t.starts_with("/plan/raters/") => {
                assert_eq!(schema, "foxglove.PosesInFrame");
                let k: usize = t.split('/').nth(3).unwrap().parse().unwrap();
                let tr = &x.raters[k].trajectory;
                check_poses(&fm::PosesInFrame::decode(&m.data[..]).unwrap(), tr);
            }
            "/cam/front/mask_color" => {
                assert_eq!(schema, "foxglove.CompressedImage");
                let c = fm::CompressedImage::decode(&m.data[..]).unwrap();
                assert_eq!(
                    (c.format.as_str(), c.frame_id.as_str()),
                    ("png", "cam_front")
                );
                let img = image::load_from_memory(&c.data).unwrap().to_rgb8();
                assert_eq!(img.dimensions(), (w, h));
                assert_eq!(img.into_raw(), colorize_mask(&x.cameras[0].mask_bits));
            }
            _ => continue,
        }
        *counts.entry(topic.to_string()).or_default() += 1;
    }
    let with_geometry = s.iter().filter(|x| x.geometry.is_some()).count();
    let max_raters = s.iter().map(|x| x.raters.len()).max().unwrap();
    assert_eq!(counts["/scene/update"], with_geometry);
    assert_eq!(counts["/plan/expert/poses"], s.len());
    assert_eq!(counts["/cam/front/mask_color"], s.len());
    for k in 0..max_raters {
        let n = s.iter().filter(|x| x.raters.len() > k).count();
        assert_eq!(counts[&format!("/plan/raters/{k}/poses")], n);
    }
    // The palette: top category wins, none is black.
    let px = colorize_mask(&[0, 1 << 3, 0b11, 0xff]);
    let want = [[0, 0, 0], MASK_PALETTE[3], MASK_PALETTE[1], MASK_PALETTE[1]].concat();
    assert_eq!(px, want);
    // The reader ignores the viewing topics and reads the same samples.
    let (got, report) = read_with_report(&path);
    assert_eq!(got, s);
    for t in [
        "/scene/update",
        "/plan/expert/poses",
        "/cam/front/mask_color",
    ] {
        assert!(!report.topics[t].used, "{t} should be ignored");
    }
}
