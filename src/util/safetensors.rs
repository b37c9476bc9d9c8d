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

    /// Every element of `name` as f64, for the dtypes in `allowed` (`kind` names them in
    /// the error). Integers up to 2^53 and every float convert exactly.
    fn decoded(&self, name: &str, allowed: &[Dtype], kind: &str) -> Result<Loaded<f64>> {
        let v = self.tensor_view(name)?;
        let dtype = v.dtype();
        if !allowed.contains(&dtype) {
            bail!(
                "{}: tensor `{name}` has dtype {dtype:?}, expected {kind}",
                self.path.display()
            );
        }
        let width = dtype.bitsize() / 8;
        let word = |c: &[u8]| -> f64 {
            match dtype {
                Dtype::F32 => f32::from_le_bytes(c.try_into().unwrap()) as f64,
                Dtype::F64 => f64::from_le_bytes(c.try_into().unwrap()),
                Dtype::I64 => i64::from_le_bytes(c.try_into().unwrap()) as f64,
                Dtype::I32 => i32::from_le_bytes(c.try_into().unwrap()) as f64,
                _ => u32::from_le_bytes(c.try_into().unwrap()) as f64,
            }
        };
        Ok(Loaded {
            shape: v.shape().to_vec(),
            data: v.data().chunks_exact(width).map(word).collect(),
        })
    }

    /// Any float or integer tensor as f32 (F64 and I64 are rounded).
    pub fn f32(&self, name: &str) -> Result<Loaded<f32>> {
        let t = self.decoded(name, &[Dtype::F32, Dtype::F64, Dtype::I64], "a float")?;
        Ok(Loaded {
            shape: t.shape,
            data: t.data.iter().map(|&x| x as f32).collect(),
        })
    }

    /// Any float tensor as f64.
    pub fn f64(&self, name: &str) -> Result<Loaded<f64>> {
        self.decoded(name, &[Dtype::F32, Dtype::F64], "a float")
    }

    /// An integer tensor (I64, I32 or U32) as i64.
    pub fn i64(&self, name: &str) -> Result<Loaded<i64>> {
        let v = self.tensor_view(name)?;
        if v.dtype() == Dtype::I64 {
            // Exact for the whole range (the f64 path would round above 2^53).
            let data = v
                .data()
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect();
            return Ok(Loaded {
                shape: v.shape().to_vec(),
                data,
            });
        }
        let t = self.decoded(name, &[Dtype::I32, Dtype::U32], "an integer")?;
        Ok(Loaded {
            shape: t.shape,
            data: t.data.iter().map(|&x| x as i64).collect(),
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

/// Writes tensors and string metadata to `path` atomically. The header is built here with
/// sorted keys (metadata first, then tensors in the given order), so the same content always
/// gives the same bytes; a HashMap-ordered header would not.
pub fn write(path: &Path, tensors: &[Out], metadata: HashMap<String, String>) -> Result<()> {
    let mut header = serde_json::Map::new();
    let meta: std::collections::BTreeMap<String, String> = metadata.into_iter().collect();
    if !meta.is_empty() {
        header.insert("__metadata__".into(), serde_json::to_value(meta)?);
    }
    let mut data: Vec<u8> = Vec::new();
    let mut entries = Vec::with_capacity(tensors.len());
    for t in tensors {
        let (name, dtype, shape, bytes): (&str, &str, &Vec<usize>, &[u8]) = match t {
            Out::F32(n, s, d) => (n, "F32", s, bytemuck::cast_slice(d)),
            Out::I64(n, s, d) => (n, "I64", s, bytemuck::cast_slice(d)),
        };
        let want = shape.iter().product::<usize>() * if dtype == "F32" { 4 } else { 8 };
        if bytes.len() != want {
            bail!(
                "{}: tensor `{name}` has {} bytes for shape {shape:?}",
                path.display(),
                bytes.len()
            );
        }
        if entries.iter().any(|(n, _)| n == name) {
            bail!("{}: tensor `{name}` written twice", path.display());
        }
        let start = data.len();
        data.extend_from_slice(bytes);
        entries.push((
            name.to_string(),
            serde_json::json!({"dtype": dtype, "shape": shape, "data_offsets": [start, data.len()]}),
        ));
    }
    // The format wants tensors ordered by offset; a JSON object keeps insertion order here
    // only with serde_json's preserve_order, so order by name and lay the data out the same way.
    entries.sort_by(|a, b| a.0.cmp(&b.0));
    let mut sorted_data = Vec::with_capacity(data.len());
    for (_, v) in entries.iter_mut() {
        let off = v["data_offsets"].as_array().unwrap();
        let (a, b) = (
            off[0].as_u64().unwrap() as usize,
            off[1].as_u64().unwrap() as usize,
        );
        let start = sorted_data.len();
        sorted_data.extend_from_slice(&data[a..b]);
        v["data_offsets"] = serde_json::json!([start, sorted_data.len()]);
    }
    for (n, v) in entries {
        header.insert(n, v);
    }
    let mut json = serde_json::to_vec(&serde_json::Value::Object(header))?;
    // Pad the header with spaces so the data starts 8-byte aligned.
    while (8 + json.len()) % 8 != 0 {
        json.push(b' ');
    }
    let mut bytes = Vec::with_capacity(8 + json.len() + sorted_data.len());
    bytes.extend_from_slice(&(json.len() as u64).to_le_bytes());
    bytes.extend_from_slice(&json);
    bytes.extend_from_slice(&sorted_data);
    crate::util::fsx::write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_content_same_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        let meta = || {
            (0..20)
                .map(|i| (format!("k{i}"), i.to_string()))
                .collect::<HashMap<_, _>>()
        };
        let t = [
            Out::F32("z", vec![1], &[1.0]),
            Out::F32("a", vec![2], &[2.0, 3.0]),
        ];
        write(&a, &t, meta()).unwrap();
        write(&b, &t, meta()).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        let f = StFile::open(&a).unwrap();
        assert_eq!(f.f32("a").unwrap().data, vec![2.0, 3.0]);
        assert_eq!(f.f32("z").unwrap().data, vec![1.0]);
    }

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
