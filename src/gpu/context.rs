//! Adapter choice and device creation.
//!
//! The instance is built from the environment so `WGPU_BACKEND` (vulkan, gl, ...) and
//! `WGPU_ADAPTER_NAME` (case-insensitive substring) are honoured. Without them we rank every
//! adapter and take the best: Vulkan / Metal / DX12 before GL, then hardware before software.
//! The backend comes first because GL reports an NVIDIA GPU as `Other` and runs our compute
//! through its own limits; a machine whose Vulkan driver is broken should fall to lavapipe and
//! say so (`software: yes`), not to GL under a GPU's name. GL is used only when no other
//! backend has an adapter. `adaplan info` lists every adapter found.

use super::pipeline_cache::PipelineCache;
use super::timing::Profiler;
use anyhow::{Context as _, Result, anyhow, bail};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Options that shape the device; they come from the `[gpu]` config section.
#[derive(Clone, Debug)]
pub struct GpuOptions {
    /// Longest wait for one submission before it is reported as a hang.
    pub poll_timeout: Duration,
    /// Choose kernel variants by measurement (`tune`); off runs each family's fixed default.
    pub autotune: bool,
    /// Where measured choices persist; None keeps them in memory.
    pub tune_cache: Option<std::path::PathBuf>,
    /// Time tuning one shape may spend before the candidates not yet tried are left out.
    pub tune_budget: Duration,
    /// Let wgpu add a counter to every shader loop that breaks out of an endless one. Off by
    /// default: our loops all end, and with the counters the first conv kernels ran slower on
    /// lavapipe (docs/kernels.md; `bench kernels` runs its baseline with them on).
    pub loop_bounding: bool,
    /// Choices made ahead for known adapters (an autotune cache file's JSON, as
    /// `tune::SHIPPED`), used where the user's cache has none for a shape. None: measure
    /// every shape the cache lacks.
    pub shipped_choices: Option<&'static str>,
}

impl Default for GpuOptions {
    /// Tuning off: tests and library users get the fixed defaults unless they ask.
    fn default() -> Self {
        Self {
            poll_timeout: Duration::from_secs(120),
            autotune: false,
            tune_cache: super::tune::default_cache_dir(),
            tune_budget: Duration::from_secs(5),
            loop_bounding: false,
            shipped_choices: None,
        }
    }
}

/// The device every kernel runs on, with its pipeline cache and profiler.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
    pub poll_timeout: Duration,
    pub(crate) pipelines: PipelineCache,
    pub(crate) profiler: Mutex<Profiler>,
    pub tuner: super::tune::Tuner,
    pub(crate) loop_bounding: bool,
    /// Errors wgpu reported outside an error scope (kept, then raised at the next submit).
    pub(crate) uncaptured: Arc<Mutex<Vec<String>>>,
    /// See `spare`.
    spare: Mutex<Option<super::Tensor>>,
}

/// Features the framework uses whenever the adapter offers them.
const WANTED_FEATURES: wgpu::Features = wgpu::Features::TIMESTAMP_QUERY;

/// Lower is better: Vulkan/Metal/DX12 before GL, then hardware, virtual, other, CPU.
fn rank(info: &wgpu::AdapterInfo) -> (u8, u8) {
    rank_of(info.backend, info.device_type)
}

fn rank_of(backend: wgpu::Backend, device_type: wgpu::DeviceType) -> (u8, u8) {
    let kind = match device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    };
    let backend = match backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        wgpu::Backend::Gl => 1,
        _ => 2,
    };
    (backend, kind)
}

/// Every adapter wgpu finds on any backend, in the order `GpuContext::new` would rank them
/// (for diagnostics: `adaplan info`, `scripts/gpu-check.sh`).
pub fn all_adapters() -> Vec<wgpu::AdapterInfo> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends: wgpu::Backends::all(),
        ..wgpu::InstanceDescriptor::new_without_display_handle_from_env()
    });
    let mut infos: Vec<wgpu::AdapterInfo> =
        pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()))
            .iter()
            .map(|a| a.get_info())
            .collect();
    infos.sort_by_key(rank);
    infos
}

/// What to tell a user whose machine offers no adapter at all.
pub const NO_ADAPTER_HELP: &str = "no GPU adapter found (neither hardware nor software). \
     On Debian/Ubuntu install the software Vulkan driver: `apt-get install mesa-vulkan-drivers libvulkan1` \
     (lavapipe); the GL fallback needs `libegl1 libegl-mesa0 libgl1-mesa-dri`.";

pub fn describe(info: &wgpu::AdapterInfo) -> String {
    format!(
        "{} ({:?}, {:?}, driver {} {})",
        info.name, info.backend, info.device_type, info.driver, info.driver_info
    )
}

async fn choose_adapter(instance: &wgpu::Instance) -> Result<wgpu::Adapter> {
    let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all());
    let mut adapters = instance.enumerate_adapters(backends).await;
    if adapters.is_empty() {
        bail!("{NO_ADAPTER_HELP}");
    }
    if let Ok(wanted) = std::env::var("WGPU_ADAPTER_NAME") {
        let wanted_lc = wanted.to_lowercase();
        let names: Vec<String> = adapters.iter().map(|a| describe(&a.get_info())).collect();
        return adapters
            .into_iter()
            .find(|a| a.get_info().name.to_lowercase().contains(&wanted_lc))
            .ok_or_else(|| {
                anyhow!(
                    "WGPU_ADAPTER_NAME={wanted:?} matches no adapter; available: {}",
                    names.join("; ")
                )
            });
    }
    // Stable sort keeps the driver's order among equals, so the choice is repeatable.
    adapters.sort_by_key(|a| rank(&a.get_info()));
    Ok(adapters.remove(0))
}

impl GpuContext {
    /// Picks the adapter (see the module comment) and opens a device on it.
    pub fn new(opts: &GpuOptions) -> Result<Self> {
        pollster::block_on(Self::new_async(opts))
    }

    async fn new_async(opts: &GpuOptions) -> Result<Self> {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = choose_adapter(&instance).await?;
        let info = adapter.get_info();
        let features = adapter.features() & WANTED_FEATURES;
        // Take the adapter's own limits: the large-buffer limits matter for the full U-Net and
        // software adapters report less than WebGPU's defaults in places.
        let limits = adapter.limits();
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("adaplan"),
                required_features: features,
                required_limits: limits.clone(),
                ..Default::default()
            })
            .await
            .with_context(|| format!("opening a device on {}", describe(&info)))?;
        let uncaptured = Arc::new(Mutex::new(Vec::new()));
        let sink = uncaptured.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock().unwrap().push(e.to_string());
        }));
        let profiler = Profiler::new();
        let tuner = super::tune::Tuner::new(
            opts.autotune,
            opts.tune_cache.clone(),
            opts.tune_budget,
            &info,
        )
        .with_shipped(opts.shipped_choices);
        Ok(Self {
            tuner,
            loop_bounding: opts.loop_bounding,
            device,
            queue,
            info,
            limits,
            features,
            poll_timeout: opts.poll_timeout,
            pipelines: PipelineCache::default(),
            profiler: Mutex::new(profiler),
            uncaptured,
            spare: Mutex::new(None),
        })
    }

    /// A small buffer that no kernel reads or writes: it fills a writable binding slot that a
    /// dispatch's flags leave unused, where every other buffer of the dispatch is bound already.
    pub fn spare(&self) -> Result<super::Tensor> {
        let mut s = self.spare.lock().unwrap_or_else(|e| e.into_inner());
        if s.is_none() {
            *s = Some(self.zeros("spare", &[4], super::DType::F32)?);
        }
        Ok(s.clone().expect("made above"))
    }

    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// Workgroup size of the kernels whose invocations each run one long serial sum (a bias or
    /// GroupNorm-affine gradient, one invocation a channel): 8 on a software adapter, 64
    /// elsewhere. lavapipe runs a workgroup on one thread, so 48-96 channels in workgroups of
    /// 64 keep one core busy and the other idle; in workgroups of 8 both cores share them.
    /// Each invocation's sum is the same, so the values are too.
    pub fn serial_wg(&self) -> u32 {
        if self.is_software() { 8 } else { 64 }
    }

    /// A GPU driven through Vulkan, Metal or DX12: neither a software adapter nor GL.
    pub fn is_hardware(&self) -> bool {
        !self.is_software() && rank(&self.info).0 == 0
    }

    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// Raises any error wgpu reported outside a scope, naming what was running.
    pub(crate) fn take_uncaptured(&self, what: &str) -> Result<()> {
        let mut errs = self.uncaptured.lock().unwrap();
        if errs.is_empty() {
            return Ok(());
        }
        let all = std::mem::take(&mut *errs).join("; ");
        bail!("GPU error while {what}: {all}")
    }

    /// Waits for a submission, at most `poll_timeout`; a hang or device loss names `what`.
    pub fn wait(&self, index: Option<wgpu::SubmissionIndex>, what: &str) -> Result<()> {
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: index,
                timeout: Some(self.poll_timeout),
            })
            .map_err(|e| {
                anyhow!(
                    "GPU did not finish {what} within {:?}: {e}",
                    self.poll_timeout
                )
            })?;
        self.take_uncaptured(what)
    }

    /// The report `adaplan info` prints.
    pub fn report(&self) -> String {
        let l = &self.limits;
        let i = &self.info;
        let mut s = String::new();
        s += &format!("adapter:      {}\n", i.name);
        s += &format!("backend:      {:?}\n", i.backend);
        s += &format!("device type:  {:?}\n", i.device_type);
        s += &format!("driver:       {} ({})\n", i.driver, i.driver_info);
        s += &format!(
            "software:     {}\n",
            if self.is_software() { "yes" } else { "no" }
        );
        s += "limits:\n";
        let rows: [(&str, u64); 9] = [
            ("max_buffer_size", l.max_buffer_size),
            (
                "max_storage_buffer_binding_size",
                l.max_storage_buffer_binding_size,
            ),
            (
                "max_storage_buffers_per_shader_stage",
                l.max_storage_buffers_per_shader_stage as u64,
            ),
            (
                "max_compute_workgroup_size_x",
                l.max_compute_workgroup_size_x as u64,
            ),
            (
                "max_compute_invocations_per_workgroup",
                l.max_compute_invocations_per_workgroup as u64,
            ),
            (
                "max_compute_workgroup_storage_size",
                l.max_compute_workgroup_storage_size as u64,
            ),
            (
                "max_compute_workgroups_per_dimension",
                l.max_compute_workgroups_per_dimension as u64,
            ),
            (
                "min_uniform_buffer_offset_alignment",
                l.min_uniform_buffer_offset_alignment as u64,
            ),
            ("max_bind_groups", l.max_bind_groups as u64),
        ];
        for (k, v) in rows {
            s += &format!("  {k:<40} {v}\n");
        }
        let feats: Vec<&str> = [(wgpu::Features::TIMESTAMP_QUERY, "TIMESTAMP_QUERY")]
            .iter()
            .filter(|(f, _)| self.features.contains(*f))
            .map(|(_, n)| *n)
            .collect();
        s += &format!(
            "features:     {}\n",
            if feats.is_empty() {
                "none".to_string()
            } else {
                feats.join(", ")
            }
        );
        s += &format!(
            "timing:       {}\n",
            if self.has_timestamps() {
                "GPU timestamp queries"
            } else {
                "wall-clock (no timestamp queries)"
            }
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gl_never_outranks_vulkan_not_even_lavapipe() {
        use wgpu::{Backend as B, DeviceType as D};
        let mut v = vec![
            (B::Gl, D::Other),
            (B::Vulkan, D::Cpu),
            (B::Gl, D::Cpu),
            (B::Vulkan, D::DiscreteGpu),
        ];
        v.sort_by_key(|&(b, d)| rank_of(b, d));
        assert_eq!(
            v,
            [
                (B::Vulkan, D::DiscreteGpu),
                (B::Vulkan, D::Cpu),
                (B::Gl, D::Other),
                (B::Gl, D::Cpu)
            ]
        );
    }
}
