//! Reading and writing safetensors files (checkpoints, datasets, fixtures) with errors that name
//! the file and the tensor. Reads convert F64 and I64 to the f32 / i64 the caller asks for.

use anyhow::{Context, Result, anyhow, bail};
use safetensors::{Dtype, SafeTensors};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// A whole safetensors file held in memory.
pub struct StFile {
    pub path: PathBuf,
    bytes: Vec<u8>,
    metadata: HashMap<String, String>,
}

/// One tensor, converted: shape and values.
#[derive(Clone, Debug, PartialEq)]
pub struct Loaded<T> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
}

impl StFile {
    pub fn open(path: &Path) -> Result<StFile> {
        let bytes =
            std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
        let (_, meta) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| anyhow!("{}: not a valid safetensors file: {e}", path.display()))?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        // Validate the whole layout once, so later lookups cannot fail on corruption.
        SafeTensors::deserialize(&bytes)
            .map_err(|e| anyhow!("{}: not a valid safetensors file: {e}", path.display()))?;
        Ok(StFile {
            path: path.to_path_buf(),
            bytes,
            metadata,
        })
    }

    fn view(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("validated in open")
    }

    pub fn names(&self) -> Vec<String> {
        let mut n: Vec<String> = self.view().names().into_iter().map(String::from).collect();
        n.sort();
        n
    }

    pub fn contains(&self, name: &str) -> bool {
        self.view().tensor(name).is_ok()
    }

    /// A metadata string.
    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| anyhow!("{}: no metadata key `{key}`", self.path.display()))
    }

    /// A metadata value that holds JSON.
    pub fn meta_json(&self, key: &str) -> Result<serde_json::Value> {
        let raw = self.meta(key)?;
        serde_json::from_str(raw)
            .map_err(|e| anyhow!("{}: metadata `{key}` is not JSON: {e}", self.path.display()))
    }

    pub fn shape(&self, name: &str) -> Result<Vec<usize>> {
        Ok(self.tensor_view(name)?.shape().to_vec())
    }

    fn tensor_view(&self, name: &str) -> Result<safetensors::tensor::TensorView<'_>> {
        self.view()
            .tensor(name)
            .map_err(|_| anyhow!("{}: no tensor `{name}`", self.path.display()))
    }

    /// Any float or integer tensor as f32 (F64 and I64 are rounded).
    pub fn f32(&self, name: &str) -> Result<Loaded<f32>> {
        let v = self.tensor_view(name)?;
        let d = v.data();
        let data: Vec<f32> = match v.dtype() {
            Dtype::F32 => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::F64 => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
                .collect(),
            Dtype::I64 => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f32)
                .collect(),
            other => bail!(
                "{}: tensor `{name}` has dtype {other:?}, expected a float",
                self.path.display()
            ),
        };
        Ok(Loaded {
            shape: v.shape().to_vec(),
            data,
        })
    }

    /// Any float tensor as f64.
    pub fn f64(&self, name: &str) -> Result<Loaded<f64>> {
        let v = self.tensor_view(name)?;
        let d = v.data();
        let data: Vec<f64> = match v.dtype() {
            Dtype::F32 => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            Dtype::F64 => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            other => bail!(
                "{}: tensor `{name}` has dtype {other:?}, expected a float",
                self.path.display()
            ),
        };
        Ok(Loaded {
            shape: v.shape().to_vec(),
            data,
        })
    }

    /// An integer tensor (I64, I32 or U32) as i64.
    pub fn i64(&self, name: &str) -> Result<Loaded<i64>> {
        let v = self.tensor_view(name)?;
        let d = v.data();
        let data: Vec<i64> = match v.dtype() {
            Dtype::I64 => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::I32 => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect(),
            Dtype::U32 => d
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect(),
            other => bail!(
                "{}: tensor `{name}` has dtype {other:?}, expected an integer",
                self.path.display()
            ),
        };
        Ok(Loaded {
            shape: v.shape().to_vec(),
            data,
        })
    }

    /// An f32 tensor whose shape must be `want`; the error names the tensor and both shapes.
    pub fn f32_shaped(&self, name: &str, want: &[usize]) -> Result<Vec<f32>> {
        let t = self.f32(name)?;
        if t.shape != want {
            bail!(
                "{}: tensor `{name}` has shape {:?}, expected {:?}",
                self.path.display(),
                t.shape,
                want
            );
        }
        Ok(t.data)
    }
}

/// A tensor to write: name, shape, values.
pub enum Out<'a> {
    F32(&'a str, Vec<usize>, &'a [f32]),
    I64(&'a str, Vec<usize>, &'a [i64]),
}

/// Writes tensors and string metadata to `path` atomically.
pub fn write(path: &Path, tensors: &[Out], metadata: HashMap<String, String>) -> Result<()> {
    let mut views = Vec::with_capacity(tensors.len());
    for t in tensors {
        let (name, dtype, shape, bytes): (&str, Dtype, &Vec<usize>, &[u8]) = match t {
            Out::F32(n, s, d) => (n, Dtype::F32, s, bytemuck::cast_slice(d)),
            Out::I64(n, s, d) => (n, Dtype::I64, s, bytemuck::cast_slice(d)),
        };
        let view = safetensors::tensor::TensorView::new(dtype, shape.clone(), bytes)
            .map_err(|e| anyhow!("{}: tensor `{name}` {shape:?}: {e}", path.display()))?;
        views.push((name.to_string(), view));
    }
    let bytes = safetensors::serialize(views, Some(metadata))
        .map_err(|e| anyhow!("{}: serialising: {e}", path.display()))?;
    crate::util::fsx::write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_named_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.safetensors");
        let meta = HashMap::from([("config".to_string(), "{\"a\":1}".to_string())]);
        write(
            &p,
            &[
                Out::F32("w", vec![2, 3], &[1., 2., 3., 4., 5., 6.]),
                Out::I64("t", vec![2], &[7, 9]),
            ],
            meta,
        )
        .unwrap();
        let f = StFile::open(&p).unwrap();
        assert_eq!(f.f32("w").unwrap().shape, vec![2, 3]);
        assert_eq!(f.i64("t").unwrap().data, vec![7, 9]);
        assert_eq!(f.f32("t").unwrap().data, vec![7.0, 9.0]);
        assert_eq!(f.meta_json("config").unwrap()["a"], 1);
        let e = f.f32_shaped("w", &[3, 2]).unwrap_err().to_string();
        assert!(
            e.contains("`w`") && e.contains("[2, 3]") && e.contains("[3, 2]"),
            "{e}"
        );
        let e = f.f32("missing").unwrap_err().to_string();
        assert!(e.contains("t.safetensors") && e.contains("missing"), "{e}");
        // Truncation is caught at open, naming the file.
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 5]).unwrap();
        let e = StFile::open(&p).err().unwrap().to_string();
        assert!(e.contains("t.safetensors"), "{e}");
    }
}
