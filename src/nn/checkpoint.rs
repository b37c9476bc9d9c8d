//! Named parameter tensors on the GPU (views into flat buffers) and their safetensors form:
//! `<prefix><name>` F32 tensors plus string metadata, written atomically.

use crate::gpu::{Batch, DType, GpuContext, Tensor};
use crate::util::safetensors::{self, StFile};
use anyhow::{Result, anyhow, bail};
use std::collections::HashMap;
use std::path::Path;

/// (name, shape) of every tensor, in a fixed order.
pub type Specs = [(String, Vec<usize>)];

/// Named f32 tensors in a fixed order, e.g. a model's parameters or their gradients, each a
/// view into a few flat buffers (`flats`): an optimiser then updates them all in one dispatch
/// per flat buffer instead of one per tensor. Two sets made from the same specs on the same
/// adapter share one layout, so their flats line up element for element.
pub struct ParamSet {
    pub names: Vec<String>,
    pub tensors: Vec<Tensor>,
    /// The flat buffers, whole; the gaps between tensors (alignment) hold zeros.
    pub flats: Vec<Tensor>,
    index: HashMap<String, usize>,
}

/// Where each tensor of `specs` sits: (flat buffer, first element), and each flat buffer's
/// length. Views start at the adapter's storage and uniform offset alignments; a flat buffer
/// is cut where the next tensor would pass the largest storage binding.
pub fn layout(l: &wgpu::Limits, specs: &Specs) -> (Vec<(usize, usize)>, Vec<usize>) {
    let align_bytes = l
        .min_storage_buffer_offset_alignment
        .max(l.min_uniform_buffer_offset_alignment)
        .max(4) as usize;
    let align = align_bytes / 4;
    let max_len = (l.max_storage_buffer_binding_size / 4) as usize;
    let (mut at, mut lens) = (Vec::with_capacity(specs.len()), vec![0usize]);
    for (_, shape) in specs {
        let n = shape.iter().product::<usize>();
        let last = lens.len() - 1;
        let start = lens[last].next_multiple_of(align);
        if lens[last] > 0 && start + n > max_len {
            lens.push(n);
            at.push((last + 1, 0));
        } else {
            lens[last] = start + n;
            at.push((last, start));
        }
    }
    (at, lens)
}

impl ParamSet {
    /// One view per spec, holding the host values; GPU tensors are named `<label><name>`.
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
        let (at, lens) = layout(&ctx.limits, specs);
        let flats = lens
            .iter()
            .enumerate()
            .map(|(i, &n)| ctx.zeros(&format!("{label}flat{i}"), &[n], DType::F32))
            .collect::<Result<Vec<_>>>()?;
        let mut tensors = Vec::with_capacity(specs.len());
        for (((name, shape), v), &(f, start)) in specs.iter().zip(values).zip(&at) {
            let t = flats[f].view(&format!("{label}{name}"), start, shape)?;
            ctx.write_f32(&t, v)?;
            tensors.push(t);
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
            flats,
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

    /// The (name, shape) of every tensor, in order.
    pub fn specs(&self) -> Vec<(String, Vec<usize>)> {
        self.names
            .iter()
            .cloned()
            .zip(self.tensors.iter().map(|t| t.shape.clone()))
            .collect()
    }

    /// Fails unless `other`'s flat buffers line up with these, element for element.
    pub fn expect_same_layout(&self, other: &ParamSet) -> Result<()> {
        let lens = |p: &ParamSet| p.flats.iter().map(|t| t.numel()).collect::<Vec<_>>();
        let offsets = |p: &ParamSet| p.tensors.iter().map(|t| t.offset).collect::<Vec<_>>();
        if lens(self) != lens(other) || offsets(self) != offsets(other) {
            bail!(
                "parameter sets `{}` and `{}` are laid out differently (flat lengths {:?} and {:?})",
                self.flats.first().map_or("", |t| t.name.as_str()),
                other.flats.first().map_or("", |t| t.name.as_str()),
                lens(self),
                lens(other)
            );
        }
        Ok(())
    }

    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.index
            .get(name)
            .map(|&i| &self.tensors[i])
            .ok_or_else(|| anyhow!("no parameter named `{name}`"))
    }

    /// The flat buffers copied back whole (alignment gaps included), one readback each.
    pub fn read_flats(&self, ctx: &GpuContext) -> Result<Vec<Vec<f32>>> {
        self.flats.iter().map(|f| ctx.read_f32(f)).collect()
    }

    /// Writes whole flat buffers as `read_flats` gives them (from a set of the same layout).
    pub fn write_flats(&self, ctx: &GpuContext, flats: &[Vec<f32>]) -> Result<()> {
        if flats.len() != self.flats.len() {
            bail!(
                "{} flat buffers for the set `{}` of {}",
                flats.len(),
                self.flats.first().map_or("", |t| t.name.as_str()),
                self.flats.len()
            );
        }
        for (f, v) in self.flats.iter().zip(flats) {
            ctx.write_f32(f, v)?;
        }
        Ok(())
    }

    /// Records `self += part` over two sets of one layout, flat buffer by flat buffer (a
    /// step's micro-batch gradients summed in order).
    pub fn record_add(&self, ctx: &GpuContext, batch: &mut Batch, part: &ParamSet) -> Result<()> {
        self.expect_same_layout(part)?;
        for (s, p) in self.flats.iter().zip(&part.flats) {
            crate::nn::ops::elementwise::axpy(ctx, batch, s, 1.0, p)?;
        }
        Ok(())
    }

    /// Copies these flat buffers (on `src`) into `to`'s (on `dst`): one readback and one write
    /// a flat buffer.
    pub fn copy_to(&self, src: &GpuContext, (dst, to): (&GpuContext, &ParamSet)) -> Result<()> {
        self.expect_same_layout(to)?;
        to.write_flats(dst, &self.read_flats(src)?)
    }

    /// Every tensor copied back, in order: one readback per flat buffer, not per tensor.
    pub fn read_all(&self, ctx: &GpuContext) -> Result<Vec<Vec<f32>>> {
        let flats = self.read_flats(ctx)?;
        self.tensors
            .iter()
            .map(|t| {
                let f = self
                    .flats
                    .iter()
                    .position(|f| std::sync::Arc::ptr_eq(&f.buffer, &t.buffer))
                    .ok_or_else(|| {
                        anyhow!("tensor `{}` is in none of its set's buffers", t.name)
                    })?;
                let start = ((t.offset - self.flats[f].offset) / 4) as usize;
                Ok(flats[f][start..start + t.numel()].to_vec())
            })
            .collect()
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
