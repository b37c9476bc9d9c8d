//! Typed GPU tensors: a storage buffer that knows its shape and element type.

use super::context::GpuContext;
use anyhow::{Result, anyhow, bail};
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    F32,
    U32,
}

impl DType {
    pub fn size(self) -> usize {
        4
    }
}

/// A buffer on the device with a shape, or a view into part of one (`offset` bytes in, e.g.
/// one parameter of a `ParamSet`'s flat buffer). Cloning shares the buffer.
#[derive(Clone)]
pub struct Tensor {
    pub buffer: Arc<wgpu::Buffer>,
    /// Where the elements start in `buffer`, in bytes.
    pub offset: u64,
    pub shape: Vec<usize>,
    pub dtype: DType,
    pub name: String,
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor({} {:?} {:?})", self.name, self.shape, self.dtype)
    }
}

pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

const USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::UNIFORM)
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

impl GpuContext {
    /// Checks a tensor's byte size against the adapter's limits before allocating it.
    pub fn check_size(&self, name: &str, shape: &[usize], dtype: DType) -> Result<u64> {
        // Checked: sizes come from configs and files, and a wrapped product would pass.
        let bytes = shape
            .iter()
            .try_fold(dtype.size() as u64, |acc, &d| acc.checked_mul(d as u64))
            .ok_or_else(|| anyhow!("tensor `{name}` {shape:?}: the byte size overflows 64 bits"))?;
        let max_buf = self.limits.max_buffer_size;
        let max_bind = self.limits.max_storage_buffer_binding_size;
        // the buffer holds a uniform window's spare room too (`zeros`)
        let padded = bytes.saturating_add(15) / 16 * 16 + super::pipeline_cache::UNIFORM_WINDOW;
        if padded > max_buf {
            bail!(
                "tensor `{name}` {shape:?} needs {bytes} bytes (its buffer {padded}, with the spare room of a uniform window), over the adapter's max_buffer_size of {max_buf}"
            );
        }
        if bytes > max_bind {
            bail!(
                "tensor `{name}` {shape:?} needs {bytes} bytes, over the adapter's max_storage_buffer_binding_size of {max_bind}"
            );
        }
        Ok(bytes.max(4))
    }

    /// A zero-filled tensor.
    pub fn zeros(&self, name: &str, shape: &[usize], dtype: DType) -> Result<Tensor> {
        let bytes = self.check_size(name, shape, dtype)?;
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(name),
            // spare room for a uniform window starting at any row (pipeline_cache::UNIFORM_WINDOW)
            size: bytes.next_multiple_of(16) + super::pipeline_cache::UNIFORM_WINDOW,
            usage: USAGE,
            mapped_at_creation: false,
        });
        Ok(Tensor {
            buffer: Arc::new(buffer),
            offset: 0,
            shape: shape.to_vec(),
            dtype,
            name: name.to_string(),
        })
    }

    fn upload_raw(
        &self,
        name: &str,
        shape: &[usize],
        dtype: DType,
        bytes: &[u8],
    ) -> Result<Tensor> {
        // Limits (and overflow) first, so the product below cannot wrap.
        self.check_size(name, shape, dtype)?;
        let want = numel(shape) * dtype.size();
        if bytes.len() != want {
            bail!(
                "tensor `{name}`: {} bytes given for shape {shape:?} ({want} expected)",
                bytes.len()
            );
        }
        let t = self.zeros(name, shape, dtype)?;
        self.write_bytes(&t, bytes);
        Ok(t)
    }

    /// Writes raw bytes at the tensor's first element (ordered before the next submit).
    fn write_bytes(&self, t: &Tensor, bytes: &[u8]) {
        if !bytes.is_empty() {
            self.queue.write_buffer(&t.buffer, t.offset, bytes);
        }
    }

    pub fn upload_f32(&self, name: &str, shape: &[usize], data: &[f32]) -> Result<Tensor> {
        self.upload_raw(name, shape, DType::F32, bytemuck::cast_slice(data))
    }

    pub fn upload_u32(&self, name: &str, shape: &[usize], data: &[u32]) -> Result<Tensor> {
        self.upload_raw(name, shape, DType::U32, bytemuck::cast_slice(data))
    }

    /// Overwrites a tensor's contents from the host (ordered before the next submit).
    pub fn write_f32(&self, t: &Tensor, data: &[f32]) -> Result<()> {
        if t.dtype != DType::F32 || data.len() != t.numel() {
            bail!(
                "tensor `{}` {:?} {:?}: cannot write {} f32 values",
                t.name,
                t.shape,
                t.dtype,
                data.len()
            );
        }
        self.write_bytes(t, bytemuck::cast_slice(data));
        Ok(())
    }

    /// Overwrites a U32 tensor's contents from the host (ordered before the next submit).
    pub fn write_u32(&self, t: &Tensor, data: &[u32]) -> Result<()> {
        if t.dtype != DType::U32 || data.len() != t.numel() {
            bail!(
                "tensor `{}` {:?} {:?}: cannot write {} u32 values",
                t.name,
                t.shape,
                t.dtype,
                data.len()
            );
        }
        self.write_bytes(t, bytemuck::cast_slice(data));
        Ok(())
    }

    /// Copies a tensor back to the host, waiting at most `poll_timeout`.
    pub fn read_bytes(&self, t: &Tensor) -> Result<Vec<u8>> {
        let size = (t.numel() * t.dtype.size()) as u64;
        if size == 0 {
            return Ok(Vec::new());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("readback"),
            });
        enc.copy_buffer_to_buffer(&t.buffer, t.offset, &staging, 0, size);
        let idx = self.queue.submit([enc.finish()]);
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        let what = format!("reading back tensor `{}`", t.name);
        self.wait(Some(idx), &what)?;
        rx.recv_timeout(self.poll_timeout)
            .map_err(|_| anyhow!("{what}: map callback never ran"))?
            .map_err(|e| anyhow!("{what}: {e}"))?;
        let out = slice
            .get_mapped_range()
            .map_err(|e| anyhow!("{what}: {e}"))?
            .to_vec();
        staging.unmap();
        Ok(out)
    }

    pub fn read_f32(&self, t: &Tensor) -> Result<Vec<f32>> {
        if t.dtype != DType::F32 {
            bail!("tensor `{}` is {:?}, not F32", t.name, t.dtype);
        }
        Ok(bytemuck::pod_collect_to_vec(&self.read_bytes(t)?))
    }

    pub fn read_u32(&self, t: &Tensor) -> Result<Vec<u32>> {
        if t.dtype != DType::U32 {
            bail!("tensor `{}` is {:?}, not U32", t.name, t.dtype);
        }
        Ok(bytemuck::pod_collect_to_vec(&self.read_bytes(t)?))
    }
}

impl Tensor {
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }

    /// Fails with both shapes named unless this tensor has `shape`.
    pub fn expect_shape(&self, shape: &[usize]) -> Result<()> {
        if self.shape != shape {
            bail!(
                "tensor `{}` has shape {:?}, expected {:?}",
                self.name,
                self.shape,
                shape
            );
        }
        Ok(())
    }

    /// The `shape`d elements from element `start` of this tensor, sharing its buffer.
    pub fn view(&self, name: &str, start: usize, shape: &[usize]) -> Result<Tensor> {
        if start + numel(shape) > self.numel() {
            bail!(
                "view `{name}` {shape:?} at element {start} runs past tensor `{}` {:?}",
                self.name,
                self.shape
            );
        }
        Ok(Tensor {
            buffer: self.buffer.clone(),
            offset: self.offset + (start * self.dtype.size()) as u64,
            shape: shape.to_vec(),
            dtype: self.dtype,
            name: name.to_string(),
        })
    }

    /// Same buffer, new shape with the same element count.
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        if numel(shape) != self.numel() {
            bail!(
                "tensor `{}` {:?} cannot be viewed as {:?}",
                self.name,
                self.shape,
                shape
            );
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            ..self.clone()
        })
    }
}
