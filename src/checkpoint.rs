//! Checkpoints as safetensors files: named f32/u32 tensors plus string metadata (step,
//! config, seed), readable by the Python `safetensors` package and other tools.
//!
//! Saving is atomic: the file is written next to its destination under a temporary name,
//! synced, then renamed over it, so a crash or a full disk mid-save leaves the previous
//! checkpoint intact. Loading checks every tensor's presence, dtype and shape and names the
//! file and tensor in its errors.
use crate::error::{Error, Result};
use crate::tensor::{DType, Tensor};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

fn err(path: &Path, what: impl std::fmt::Display) -> Error {
    Error::Checkpoint(format!("{}: {what}", path.display()))
}

/// Write `tensors` (unique names) and `metadata` to `path` atomically.
pub fn save(
    path: &Path,
    tensors: &[(&str, &Tensor)],
    metadata: &HashMap<String, String>,
) -> Result<()> {
    let mut seen = std::collections::HashSet::new();
    for (name, _) in tensors {
        if !seen.insert(*name) {
            return Err(err(path, format!("tensor name `{name}` appears twice")));
        }
    }
    // one read-back per tensor; checkpoints are rare next to steps
    let host: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(name, t)| {
            // safetensors data is little-endian whatever the host
            let (dtype, bytes): (Dtype, Vec<u8>) = match t.dtype() {
                DType::F32 => (
                    Dtype::F32,
                    t.to_vec().iter().flat_map(|v| v.to_le_bytes()).collect(),
                ),
                DType::U32 => (
                    Dtype::U32,
                    t.to_u32().iter().flat_map(|v| v.to_le_bytes()).collect(),
                ),
            };
            (name.to_string(), dtype, t.shape().to_vec(), bytes)
        })
        .collect();
    let views = host
        .iter()
        .map(|(name, dtype, shape, bytes)| {
            TensorView::new(*dtype, shape.clone(), bytes).map(|v| (name.as_str(), v))
        })
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| err(path, e))?;
    let bytes = safetensors::serialize(views, Some(metadata.clone())).map_err(|e| err(path, e))?;
    write_atomic(path, &sorted_header(bytes))
}

/// The file with its JSON header's keys in sorted order, so that the same tensors and
/// metadata give the same bytes: safetensors writes the metadata map in its random hash
/// order (safetensors issue #584). The header keeps its length (same entries, compact JSON,
/// padded with spaces as before), so the data offsets stand.
fn sorted_header(mut bytes: Vec<u8>) -> Vec<u8> {
    let Some(n) = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().unwrap()) as usize)
    else {
        return bytes;
    };
    let Some(header) = bytes.get(8..8 + n) else {
        return bytes;
    };
    // serde_json's maps are sorted (no preserve_order feature)
    let sorted = match serde_json::from_slice::<serde_json::Value>(header) {
        Ok(v) => v.to_string(),
        Err(_) => return bytes,
    };
    if sorted.len() <= n {
        let mut padded = sorted.into_bytes();
        padded.resize(n, b' ');
        bytes[8..8 + n].copy_from_slice(&padded);
    }
    bytes
}

/// Write `bytes` to `path` through a synced temporary file in the same directory.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| Error::Io(format!("{}: not a file path", path.display())))?
        .to_string_lossy();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        // the rename itself is durable once the directory is synced (where the OS allows)
        if let Ok(d) = std::fs::File::open(&dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path)(e)
    })
}

/// A checkpoint read into host memory.
pub struct Checkpoint {
    pub path: PathBuf,
    pub metadata: HashMap<String, String>,
    tensors: HashMap<String, (DType, Vec<usize>, Vec<u8>)>,
}

impl Checkpoint {
    pub fn load(path: &Path) -> Result<Checkpoint> {
        let bytes = std::fs::read(path).map_err(Error::io(path))?;
        let st = SafeTensors::deserialize(&bytes).map_err(|e| err(path, e))?;
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| err(path, e))?;
        let mut tensors = HashMap::new();
        for (name, view) in st.iter() {
            let dtype = match view.dtype() {
                Dtype::F32 => DType::F32,
                Dtype::U32 => DType::U32,
                other => {
                    return Err(err(
                        path,
                        format!("tensor `{name}` has dtype {other:?}; ntr reads F32 and U32"),
                    ))
                }
            };
            tensors.insert(
                name.to_string(),
                (dtype, view.shape().to_vec(), view.data().to_vec()),
            );
        }
        Ok(Checkpoint {
            path: path.to_path_buf(),
            metadata: header.metadata().clone().unwrap_or_default(),
            tensors,
        })
    }

    /// Tensor names, sorted.
    pub fn names(&self) -> Vec<&str> {
        let mut n: Vec<&str> = self.tensors.keys().map(|s| s.as_str()).collect();
        n.sort();
        n
    }

    /// Shape of tensor `name`, if present.
    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.tensors.get(name).map(|(_, s, _)| s.as_slice())
    }

    /// Dtype of tensor `name`, if present.
    pub fn dtype(&self, name: &str) -> Option<DType> {
        self.tensors.get(name).map(|(d, _, _)| *d)
    }

    /// Host copy of f32 tensor `name` (row-major), for loaders that transform weights
    /// before they reach the GPU (e.g. a resized positional embedding).
    pub fn f32_data(&self, name: &str) -> Result<Vec<f32>> {
        match self.tensors.get(name) {
            None => Err(err(&self.path, format!("has no tensor `{name}`"))),
            Some((DType::F32, _, bytes)) => Ok(le_words(bytes).map(f32::from_bits).collect()),
            Some((dtype, _, _)) => Err(err(
                &self.path,
                format!("tensor `{name}` is {dtype:?}, expected F32"),
            )),
        }
    }

    /// Upload tensor `name` into `dst`, which must have its dtype and shape.
    pub fn load_into(&self, name: &str, dst: &Tensor) -> Result<()> {
        let (dtype, shape, bytes) = self
            .tensors
            .get(name)
            .ok_or_else(|| err(&self.path, format!("has no tensor `{name}`")))?;
        if *dtype != dst.dtype() || shape.as_slice() != dst.shape() {
            return Err(err(
                &self.path,
                format!(
                    "tensor `{name}` is {dtype:?} {shape:?}, the model expects {:?} {:?}",
                    dst.dtype(),
                    dst.shape()
                ),
            ));
        }
        match dtype {
            // safetensors data is little-endian bytes without alignment guarantees
            DType::F32 => dst.write(&le_words(bytes).map(f32::from_bits).collect::<Vec<_>>()),
            DType::U32 => dst.write_u32(&le_words(bytes).collect::<Vec<_>>()),
        }
    }
}

fn le_words(bytes: &[u8]) -> impl Iterator<Item = u32> + '_ {
    bytes
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}
