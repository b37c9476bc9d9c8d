//! Named parameter tensors on the GPU (one buffer per tensor) and their safetensors form:
//! `<prefix><name>` F32 tensors plus string metadata, written atomically.

use crate::gpu::{GpuContext, Tensor};
use crate::util::safetensors::{self, StFile};
use anyhow::{Result, anyhow};
use std::collections::HashMap;
use std::path::Path;

/// (name, shape) of every tensor, in a fixed order.
pub type Specs = [(String, Vec<usize>)];

/// Named f32 tensors in a fixed order, e.g. a model's parameters or their gradients.
pub struct ParamSet {
    pub names: Vec<String>,
    pub tensors: Vec<Tensor>,
    index: HashMap<String, usize>,
}

impl ParamSet {
    /// One tensor per spec from host values; GPU tensors are named `<label><name>`.
    pub fn from_host(
        ctx: &GpuContext,
        specs: &Specs,
        values: &[Vec<f32>],
        label: &str,
    ) -> Result<ParamSet> {
        if values.len() != specs.len() {
            return Err(anyhow!(
                "{} values for {} parameters",
                values.len(),
                specs.len()
            ));
        }
        let mut tensors = Vec::with_capacity(specs.len());
        for ((name, shape), v) in specs.iter().zip(values) {
            tensors.push(ctx.upload_f32(&format!("{label}{name}"), shape, v)?);
        }
        let names: Vec<String> = specs.iter().map(|(n, _)| n.clone()).collect();
        let index = names
            .iter()
            .enumerate()
            .map(|(i, n)| (n.clone(), i))
            .collect();
        Ok(ParamSet {
            names,
            tensors,
            index,
        })
    }

    /// Zero-filled tensors of the given shapes.
    pub fn zeros(ctx: &GpuContext, specs: &Specs, label: &str) -> Result<ParamSet> {
        let values: Vec<Vec<f32>> = specs
            .iter()
            .map(|(_, s)| vec![0.0; s.iter().product()])
            .collect();
        Self::from_host(ctx, specs, &values, label)
    }

    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.index
            .get(name)
            .map(|&i| &self.tensors[i])
            .ok_or_else(|| anyhow!("no parameter named `{name}`"))
    }

    /// Every tensor copied back, in order.
    pub fn read_all(&self, ctx: &GpuContext) -> Result<Vec<Vec<f32>>> {
        self.tensors.iter().map(|t| ctx.read_f32(t)).collect()
    }
}

/// Checks that `f` holds `<prefix><name>` for every spec with that shape, before anything is
/// read or uploaded; the error names the tensor, both shapes and `whose` shapes the specs are.
pub fn check_shapes(f: &StFile, prefix: &str, specs: &Specs, whose: &str) -> Result<()> {
    let p = f.path.display();
    for (name, shape) in specs {
        let key = format!("{prefix}{name}");
        if !f.contains(&key) {
            return Err(anyhow!(
                "{p}: tensor `{key}` is missing, {whose} has it with shape {shape:?}"
            ));
        }
        let got = f.shape(&key)?;
        if &got != shape {
            return Err(anyhow!(
                "{p}: tensor `{key}` has shape {got:?}, {whose} wants {shape:?}"
            ));
        }
    }
    Ok(())
}

/// `<prefix><name>` for every spec from `f`, each checked against its shape.
pub fn load_values(f: &StFile, prefix: &str, specs: &Specs) -> Result<Vec<Vec<f32>>> {
    specs
        .iter()
        .map(|(name, shape)| f.f32_shaped(&format!("{prefix}{name}"), shape))
        .collect()
}

/// Writes `<prefix><name>` tensors and `metadata` to `path` atomically.
pub fn save(
    path: &Path,
    prefix: &str,
    specs: &Specs,
    values: &[Vec<f32>],
    metadata: HashMap<String, String>,
) -> Result<()> {
    let keys: Vec<String> = specs.iter().map(|(n, _)| format!("{prefix}{n}")).collect();
    let outs: Vec<safetensors::Out> = keys
        .iter()
        .zip(specs.iter().zip(values))
        .map(|(k, ((_, shape), v))| safetensors::Out::F32(k, shape.clone(), v))
        .collect();
    safetensors::write(path, &outs, metadata)
}
