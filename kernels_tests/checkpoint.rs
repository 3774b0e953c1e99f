//! safetensors checkpoints: exact round trips (f32 bits, u32, views of a `Packed` buffer),
//! the on-disk format read back by hand (header length, JSON header, little-endian data),
//! atomic replacement, errors that name the file and the tensor, and the Python safetensors
//! package reading our files (required in CI: NTR_REQUIRE_PY_SAFETENSORS=1).
mod common;
use common::Rng;
use ntr::checkpoint::{self, Checkpoint};
use ntr::tensor::Packed;
use ntr::Tensor;
use std::collections::HashMap;
use std::path::PathBuf;

fn scratch_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ntr-ckpt-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn meta(step: u32) -> HashMap<String, String> {
    HashMap::from([
        ("step".to_string(), step.to_string()),
        ("config".to_string(), "small".to_string()),
    ])
}

fn random(rng: &mut Rng, shape: &[usize]) -> Tensor {
    let n = shape.iter().product();
    common::upload(&rng.vec(n, 3.0), shape)
}

#[test]
fn round_trip_is_exact() {
    let dir = scratch_dir("round-trip");
    let path = dir.join("model.safetensors");
    let mut rng = Rng::new(1);
    let w = random(&mut rng, &[5, 7]);
    let packed = Packed::zeros(&[&[3], &[2, 9]]).unwrap();
    packed.parts[1].write(&[1.5; 18]).unwrap();
    let idx = Tensor::from_u32(&[0, 7, u32::MAX], &[3]).unwrap();
    let special = Tensor::from_slice(&[f32::MIN_POSITIVE, -0.0, 1e-42, f32::MAX], &[4]).unwrap();
    let tensors = [
        ("blocks.0.attn.qkv.weight", &w),
        ("scene_tokens", &packed.parts[1]),
        ("winner", &idx),
        ("special", &special),
    ];
    checkpoint::save(&path, &tensors, &meta(42)).unwrap();

    let ck = Checkpoint::load(&path).unwrap();
    assert_eq!(ck.metadata, meta(42));
    assert_eq!(
        ck.names(),
        [
            "blocks.0.attn.qkv.weight",
            "scene_tokens",
            "special",
            "winner"
        ]
    );
    assert_eq!(ck.shape("scene_tokens"), Some(&[2usize, 9][..]));
    for (name, t) in tensors {
        let back = match t.dtype() {
            ntr::tensor::DType::F32 => Tensor::zeros(t.shape()).unwrap(),
            ntr::tensor::DType::U32 => Tensor::from_u32(&vec![0; t.numel()], t.shape()).unwrap(),
        };
        ck.load_into(name, &back).unwrap();
        match t.dtype() {
            ntr::tensor::DType::F32 => {
                let bits = |x: &Tensor| x.to_vec().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&back), bits(t), "{name}");
            }
            ntr::tensor::DType::U32 => assert_eq!(back.to_u32(), t.to_u32(), "{name}"),
        }
    }
    // loading into a view writes only that part
    let target = Packed::zeros(&[&[3], &[2, 9]]).unwrap();
    ck.load_into("scene_tokens", &target.parts[1]).unwrap();
    assert_eq!(target.parts[0].to_vec(), vec![0.0; 3]);
    assert_eq!(target.parts[1].to_vec(), vec![1.5; 18]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn file_is_standard_safetensors() {
    let dir = scratch_dir("format");
    let path = dir.join("a.safetensors");
    let t = Tensor::from_slice(&[1.0, -2.0, 0.5], &[3, 1]).unwrap();
    checkpoint::save(&path, &[("x", &t)], &meta(3)).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    assert_eq!(header["__metadata__"]["step"], "3");
    assert_eq!(header["x"]["dtype"], "F32");
    assert_eq!(header["x"]["shape"], serde_json::json!([3, 1]));
    let offs = header["x"]["data_offsets"].as_array().unwrap();
    let (a, b) = (
        offs[0].as_u64().unwrap() as usize,
        offs[1].as_u64().unwrap() as usize,
    );
    let data: Vec<f32> = bytes[8 + n + a..8 + n + b]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(data, [1.0, -2.0, 0.5]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn saves_replace_atomically_and_failures_keep_the_old_file() {
    let dir = scratch_dir("atomic");
    let path = dir.join("last.safetensors");
    let a = Tensor::from_slice(&[1.0, 2.0], &[2]).unwrap();
    checkpoint::save(&path, &[("p", &a)], &meta(1)).unwrap();
    let b = Tensor::from_slice(&[3.0, 4.0], &[2]).unwrap();
    checkpoint::save(&path, &[("p", &b)], &meta(2)).unwrap();
    assert_eq!(Checkpoint::load(&path).unwrap().metadata["step"], "2");

    // a save that fails (duplicate names) leaves the last good file and no temporary
    let msg = checkpoint::save(&path, &[("p", &a), ("p", &b)], &meta(3))
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("last.safetensors") && msg.contains("`p` appears twice"),
        "{msg}"
    );
    // so does one whose rename fails (the destination is a non-empty directory)
    let blocked = dir.join("blocked.safetensors");
    std::fs::create_dir_all(blocked.join("inside")).unwrap();
    assert!(checkpoint::save(&blocked, &[("p", &a)], &meta(4)).is_err());
    let ck = Checkpoint::load(&path).unwrap();
    assert_eq!(ck.metadata["step"], "2");
    let p = Tensor::zeros(&[2]).unwrap();
    ck.load_into("p", &p).unwrap();
    assert_eq!(p.to_vec(), [3.0, 4.0]);
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.contains(".tmp-")), "{names:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn errors_name_the_file_and_tensor() {
    let dir = scratch_dir("errors");
    let path = dir.join("c.safetensors");
    let t = Tensor::zeros(&[2, 3]).unwrap();
    checkpoint::save(&path, &[("w", &t)], &HashMap::new()).unwrap();
    let ck = Checkpoint::load(&path).unwrap();
    let msg = ck.load_into("v", &t).unwrap_err().to_string();
    assert!(
        msg.contains("c.safetensors") && msg.contains("no tensor `v`"),
        "{msg}"
    );
    let msg = ck
        .load_into("w", &Tensor::zeros(&[3, 2]).unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("`w` is F32 [2, 3]") && msg.contains("[3, 2]"),
        "{msg}"
    );

    // truncated file
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() - 5]).unwrap();
    let msg = Checkpoint::load(&cut).err().unwrap().to_string();
    assert!(msg.contains("cut.safetensors"), "{msg}");
    // missing file
    let msg = Checkpoint::load(&dir.join("none.safetensors"))
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains("none.safetensors"), "{msg}");
    // a dtype ntr does not train in
    let half = [0u8; 4];
    let view =
        safetensors::tensor::TensorView::new(safetensors::Dtype::F16, vec![2], &half).unwrap();
    let f16 = dir.join("f16.safetensors");
    std::fs::write(&f16, safetensors::serialize([("h", view)], None).unwrap()).unwrap();
    let msg = Checkpoint::load(&f16).err().unwrap().to_string();
    assert!(
        msg.contains("f16.safetensors") && msg.contains("`h` has dtype F16"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn python_safetensors_reads_our_checkpoints() {
    let dir = scratch_dir("python");
    let path = dir.join("py.safetensors");
    let w = Tensor::from_slice(&[0.5, -1.25, 2.0, 4.0, 0.125, 1.0], &[2, 3]).unwrap();
    let idx = Tensor::from_u32(&[1, 2, 3], &[3]).unwrap();
    checkpoint::save(&path, &[("w", &w), ("idx", &idx)], &meta(9)).unwrap();
    let Some(stdout) = common::run_python(
        "safetensors, numpy",
        "NTR_REQUIRE_PY_SAFETENSORS",
        "read_safetensors.py",
        &[&path],
    ) else {
        return;
    };
    assert!(stdout.contains("w float32 [2, 3] 6.375"), "{stdout}");
    assert!(stdout.contains("idx uint32 [3] 6.0"), "{stdout}");
    assert!(
        stdout.contains("meta step 9") && stdout.contains("meta config small"),
        "{stdout}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_same_tensors_and_metadata_give_the_same_bytes() {
    let d = scratch_dir("bytes");
    let mut rng = Rng::new(9);
    let (a, b) = (random(&mut rng, &[3, 5]), random(&mut rng, &[7]));
    // two maps built apart hash their 16 keys in different orders
    // (and one value long enough that the header passes 64 KiB, as a model's does)
    let build = || -> HashMap<String, String> {
        let mut m: HashMap<String, String> = (0..16)
            .map(|i| (format!("key{i}"), format!("value {i}")))
            .collect();
        m.insert("config".into(), "x = 1\n".repeat(12_000));
        m
    };
    let (p1, p2) = (d.join("one.safetensors"), d.join("two.safetensors"));
    checkpoint::save(&p1, &[("a", &a), ("b", &b)], &build()).unwrap();
    checkpoint::save(&p2, &[("b", &b), ("a", &a)], &build()).unwrap();
    let (f1, f2) = (std::fs::read(&p1).unwrap(), std::fs::read(&p2).unwrap());
    assert_eq!(f1, f2, "same content, different bytes");
    let back = Checkpoint::load(&p1).unwrap();
    assert_eq!(back.metadata, build());
    assert_eq!(back.f32_data("a").unwrap(), a.to_vec());
    let _ = std::fs::remove_dir_all(&d);
}
