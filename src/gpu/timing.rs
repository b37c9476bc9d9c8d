//! Per-kernel GPU time: timestamp queries around each dispatch's pass where the adapter offers
//! them, wall-clock per dispatch otherwise. Off by default, since timing forces a wait.

use super::context::GpuContext;
use anyhow::{Result, anyhow};
use std::collections::BTreeMap;

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct KernelStat {
    pub count: u64,
    pub total_ns: f64,
    /// Arithmetic the dispatches declared (`Batch::count`); 0 for kernels that declare none.
    pub flops: f64,
}

impl KernelStat {
    /// GFLOP/s over the declared arithmetic, when there is some.
    pub fn gflops(&self) -> Option<f64> {
        (self.flops > 0.0 && self.total_ns > 0.0).then(|| self.flops / self.total_ns)
    }

    pub fn mean_ns(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.total_ns / self.count as f64
        }
    }
}

pub struct Profiler {
    pub(crate) enabled: bool,
    stats: BTreeMap<String, KernelStat>,
    /// The same times summed by family (an op's entry whatever variant ran it).
    families: BTreeMap<&'static str, KernelStat>,
}

pub(crate) struct TimedSet {
    pub set: wgpu::QuerySet,
}

impl TimedSet {
    /// Resolves the pass timestamps into a mappable buffer within `enc`.
    pub fn resolve(
        &self,
        device: &wgpu::Device,
        enc: &mut wgpu::CommandEncoder,
        n: usize,
    ) -> wgpu::Buffer {
        let bytes = (2 * n * 8) as u64;
        let resolve = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamps"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let staging = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamps-read"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        enc.resolve_query_set(&self.set, 0..(2 * n) as u32, &resolve, 0);
        enc.copy_buffer_to_buffer(&resolve, 0, &staging, 0, bytes);
        staging
    }
}

pub(crate) fn read_ticks(ctx: &GpuContext, staging: &wgpu::Buffer, what: &str) -> Result<Vec<u64>> {
    let slice = staging.slice(..);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    ctx.wait(None, what)?;
    rx.recv_timeout(ctx.poll_timeout)
        .map_err(|_| anyhow!("{what}: timestamp map callback never ran"))?
        .map_err(|e| anyhow!("{what}: {e}"))?;
    let view = slice
        .get_mapped_range()
        .map_err(|e| anyhow!("{what}: {e}"))?;
    let ticks = bytemuck::pod_collect_to_vec(&view);
    drop(view);
    staging.unmap();
    Ok(ticks)
}

impl Profiler {
    pub(crate) fn new() -> Self {
        Self {
            enabled: false,
            stats: BTreeMap::new(),
            families: BTreeMap::new(),
        }
    }

    pub(crate) fn query_set(&self, device: &wgpu::Device, n: usize) -> TimedSet {
        TimedSet {
            set: device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("kernel-times"),
                ty: wgpu::QueryType::Timestamp,
                count: (2 * n).max(2) as u32,
            }),
        }
    }

    pub(crate) fn add(&mut self, kernel: &str, ns: f64, family: Option<(&'static str, f64)>) {
        let flops = family.map_or(0.0, |f| f.1);
        let add = |s: &mut KernelStat| {
            s.count += 1;
            s.total_ns += ns;
            s.flops += flops;
        };
        add(self.stats.entry(kernel.to_string()).or_default());
        if let Some((name, _)) = family {
            add(self.families.entry(name).or_default());
        }
    }
}

impl GpuContext {
    /// Turns per-kernel timing on or off (on makes every batch wait for the GPU).
    pub fn set_profiling(&self, on: bool) {
        self.profiler.lock().unwrap().enabled = on;
    }

    /// Runs `f` with every kernel timed from fresh statistics; returns its result and the total
    /// kernel time in seconds (the per-kernel table stays in `kernel_table`).
    pub fn profiled<T>(&self, f: impl FnOnce() -> anyhow::Result<T>) -> anyhow::Result<(T, f64)> {
        self.reset_kernel_stats();
        self.set_profiling(true);
        let r = f();
        self.set_profiling(false);
        let total: f64 = self.kernel_stats().iter().map(|(_, s)| s.total_ns).sum();
        Ok((r?, total / 1e9))
    }

    /// Per-kernel totals since the last reset, sorted by kernel name.
    pub fn kernel_stats(&self) -> Vec<(String, KernelStat)> {
        let p = self.profiler.lock().unwrap();
        p.stats.iter().map(|(k, v)| (k.clone(), *v)).collect()
    }

    /// Times by family (see `Batch::count`), in name order.
    pub fn family_stats(&self) -> Vec<(&'static str, KernelStat)> {
        let p = self.profiler.lock().unwrap();
        p.families.iter().map(|(k, v)| (*k, *v)).collect()
    }

    pub fn reset_kernel_stats(&self) {
        let mut p = self.profiler.lock().unwrap();
        p.stats.clear();
        p.families.clear();
    }

    /// The per-kernel table (count, total, mean), most expensive first.
    pub fn kernel_table(&self) -> String {
        let mut rows = self.kernel_stats();
        rows.sort_by(|a, b| b.1.total_ns.total_cmp(&a.1.total_ns));
        let source = if self.has_timestamps() {
            "GPU timestamps"
        } else {
            "wall-clock"
        };
        let mut s =
            "| kernel | count | total ms | mean us | GFLOP/s |\n|---|---:|---:|---:|---:|\n"
                .to_string();
        for (k, v) in rows {
            let rate = v.gflops().map_or(String::new(), |g| format!("{g:.2}"));
            s += &format!(
                "| {k} | {} | {:.3} | {:.1} | {rate} |\n",
                v.count,
                v.total_ns / 1e6,
                v.mean_ns() / 1e3
            );
        }
        s += &format!("\n(times from {source})\n");
        s
    }
}
