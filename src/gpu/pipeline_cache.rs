//! Pipelines compiled once per (shader, entry point, override constants), and a `Batch` that
//! records many dispatches into one command buffer.
//!
//! Convention for every kernel: bind group 0; binding 0 is a uniform block of parameters (when
//! the entry point has one), bindings 1.. are storage buffers. Layouts are derived from the
//! shader, so a wrapper binds exactly what its entry point uses.

use super::context::GpuContext;
use super::shaders;
use super::tensor::Tensor;
use anyhow::{Result, anyhow, bail};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// A compiled compute pipeline and the name it is reported under.
pub struct Kernel {
    pub name: String,
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
    /// Storage bindings of group 0 that the shader may write (read from the WGSL with naga).
    writable: Vec<u32>,
}

/// The storage bindings in group 0 declared `read_write`.
fn writable_bindings(source: &str) -> Vec<u32> {
    let Ok(module) = naga::front::wgsl::parse_str(source) else {
        return Vec::new();
    };
    module
        .global_variables
        .iter()
        .filter_map(|(_, g)| match (g.space, &g.binding) {
            (naga::AddressSpace::Storage { access }, Some(b))
                if b.group == 0 && access.contains(naga::StorageAccess::STORE) =>
            {
                Some(b.binding)
            }
            _ => None,
        })
        .collect()
}

#[derive(Clone, PartialEq, Eq, Hash)]
struct KernelKey {
    shader: &'static str,
    entry: &'static str,
    /// Override constants as (name, f64 bits) so the key can be hashed.
    constants: Vec<(&'static str, u64)>,
}

#[derive(Default)]
pub(crate) struct PipelineCache {
    modules: Mutex<HashMap<&'static str, Arc<wgpu::ShaderModule>>>,
    kernels: Mutex<HashMap<KernelKey, Arc<Kernel>>>,
}

/// Runs `f` inside a validation error scope; `what` names the work, built only on an error
/// (it runs for every dispatch, where formatting names would cost on the hot path).
fn scoped<T>(ctx: &GpuContext, what: impl FnOnce() -> String, f: impl FnOnce() -> T) -> Result<T> {
    let scope = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
    let out = f();
    if let Some(err) = pollster::block_on(scope.pop()) {
        bail!("{}: {err}", what());
    }
    Ok(out)
}

impl GpuContext {
    fn module(&self, shader: &'static str) -> Result<Arc<wgpu::ShaderModule>> {
        let mut modules = self.pipelines.modules.lock().unwrap();
        if let Some(m) = modules.get(shader) {
            return Ok(m.clone());
        }
        let source = shaders::source(shader)
            .ok_or_else(|| anyhow!("no shader named `{shader}` in shaders/"))?;
        let m = scoped(
            self,
            || format!("compiling shaders/{shader}.wgsl"),
            || {
                let desc = wgpu::ShaderModuleDescriptor {
                    label: Some(shader),
                    source: wgpu::ShaderSource::Wgsl(source.into()),
                };
                let mut checks = wgpu::ShaderRuntimeChecks::checked();
                checks.force_loop_bounding = self.loop_bounding;
                // SAFETY: the one check that may be off is loop bounding, a guard against
                // infinite loops; every loop in shaders/ runs to a bound read from its
                // parameters or a constant. Bounds and division checks stay on.
                unsafe { self.device.create_shader_module_trusted(desc, checks) }
            },
        )?;
        let m = Arc::new(m);
        modules.insert(shader, m.clone());
        Ok(m)
    }

    /// The pipeline for `shader`'s `entry` with the given override constants, built once.
    pub fn kernel(
        &self,
        shader: &'static str,
        entry: &'static str,
        constants: &[(&'static str, f64)],
    ) -> Result<Arc<Kernel>> {
        let key = KernelKey {
            shader,
            entry,
            constants: constants.iter().map(|(k, v)| (*k, v.to_bits())).collect(),
        };
        if let Some(k) = self.pipelines.kernels.lock().unwrap().get(&key) {
            return Ok(k.clone());
        }
        let module = self.module(shader)?;
        let name = if constants.is_empty() {
            format!("{shader}::{entry}")
        } else {
            let c: Vec<String> = constants.iter().map(|(k, v)| format!("{k}={v}")).collect();
            format!("{shader}::{entry}[{}]", c.join(","))
        };
        let pipeline = scoped(
            self,
            || format!("building kernel {name}"),
            || {
                self.device
                    .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                        label: Some(&name),
                        layout: None,
                        module: &module,
                        entry_point: Some(entry),
                        compilation_options: wgpu::PipelineCompilationOptions {
                            constants,
                            zero_initialize_workgroup_memory: true,
                        },
                        cache: None,
                    })
            },
        )?;
        let layout = pipeline.get_bind_group_layout(0);
        let writable = writable_bindings(shaders::source(shader).unwrap_or_default());
        let k = Arc::new(Kernel {
            name,
            pipeline,
            layout,
            writable,
        });
        self.pipelines
            .kernels
            .lock()
            .unwrap()
            .insert(key, k.clone());
        Ok(k)
    }

    /// Workgroup counts for `threads` invocations in groups of `wg`, folded into a 2-D grid
    /// when one dimension would exceed the adapter's limit. Shaders index with
    /// `gid.x + gid.y * num_workgroups.x * WG`.
    pub fn grid_1d(&self, threads: usize, wg: u32) -> [u32; 3] {
        let groups = threads.div_ceil(wg as usize).max(1) as u64;
        let max = self.limits.max_compute_workgroups_per_dimension as u64;
        if groups <= max {
            [groups as u32, 1, 1]
        } else {
            let y = groups.div_ceil(max);
            [groups.div_ceil(y) as u32, y as u32, 1]
        }
    }

    pub fn batch(&self, label: &str) -> Batch<'_> {
        Batch {
            ctx: self,
            label: label.to_string(),
            cmds: Vec::new(),
            params: Vec::new(),
            param_at: HashMap::new(),
        }
    }
}

/// One storage binding: a whole tensor or an element range of it.
#[derive(Clone)]
pub struct Bind {
    buffer: Arc<wgpu::Buffer>,
    buffer_label: String,
    offset: u64,
    size: Option<u64>,
}

impl Bind {
    pub fn range(t: &Tensor, start: usize, len: usize) -> Result<Bind> {
        let bytes = t.dtype.size() as u64;
        let (offset, size) = (t.offset + start as u64 * bytes, len as u64 * bytes);
        if start + len > t.numel() {
            bail!(
                "range {start}..{} outside tensor `{}` {:?}",
                start + len,
                t.name,
                t.shape
            );
        }
        Ok(Bind {
            buffer: t.buffer.clone(),
            buffer_label: t.name.clone(),
            offset,
            size: Some(size.max(4)),
        })
    }
}

/// Bytes of a uniform window (the `*_uniform` conv entries' binding), which `GpuContext::zeros`
/// leaves spare at the end of every tensor's buffer so a window may start at any row.
pub const UNIFORM_WINDOW: u64 = 65536;
/// The floats one uniform window holds (the shaders' `array<vec4<f32>, 4096>`).
pub const UNIFORM_WINDOW_FLOATS: usize = (UNIFORM_WINDOW / 4) as usize;

impl Bind {
    /// A uniform binding of [`UNIFORM_WINDOW`] bytes from element `start` of this one; None
    /// unless the adapter binds uniform buffers that large, the offset meets its uniform
    /// alignment and the buffer holds the window.
    pub fn uniform_window(&self, start: usize, ctx: &super::GpuContext) -> Option<Bind> {
        if ctx.limits.max_uniform_buffer_binding_size < UNIFORM_WINDOW {
            return None;
        }
        let offset = self.offset + 4 * start as u64;
        let aligned = offset.is_multiple_of(ctx.limits.min_uniform_buffer_offset_alignment as u64);
        let usable = self.buffer.usage().contains(wgpu::BufferUsages::UNIFORM);
        (aligned && usable && offset + UNIFORM_WINDOW <= self.buffer.size()).then(|| Bind {
            buffer: self.buffer.clone(),
            buffer_label: self.buffer_label.clone(),
            offset,
            size: Some(UNIFORM_WINDOW),
        })
    }

    /// Bytes the binding spans (to the buffer's end when it has no size).
    pub fn byte_len(&self) -> u64 {
        self.size
            .unwrap_or_else(|| self.buffer.size().saturating_sub(self.offset))
    }

    fn overlaps(&self, other: &Bind) -> bool {
        let end = |b: &Bind| b.size.map_or(u64::MAX, |s| b.offset + s);
        self.offset < end(other) && other.offset < end(self)
    }
}

impl From<&Tensor> for Bind {
    /// The tensor's elements, not its buffer's spare room (`GpuContext::zeros`).
    fn from(t: &Tensor) -> Bind {
        Bind {
            buffer: t.buffer.clone(),
            buffer_label: t.name.clone(),
            offset: t.offset,
            size: Some((t.numel() * t.dtype.size()).max(4) as u64),
        }
    }
}

#[derive(Clone)]
struct Cmd {
    kernel: Arc<Kernel>,
    params: Option<(u64, u64)>,
    binds: Vec<(u32, Bind)>,
    groups: [u32; 3],
    /// Family and arithmetic for the profiler (`Batch::count`).
    family: Option<(&'static str, f64)>,
}

/// What makes two dispatches' bind groups the same: the kernel, the parameter block and every
/// (binding, buffer, offset, size).
type BindKey = (
    usize,
    Option<(u64, u64)>,
    Vec<(u32, usize, u64, Option<u64>)>,
);

impl Cmd {
    fn bind_key(&self) -> BindKey {
        let binds = self
            .binds
            .iter()
            .map(|(i, b)| (*i, Arc::as_ptr(&b.buffer) as usize, b.offset, b.size))
            .collect();
        (Arc::as_ptr(&self.kernel) as usize, self.params, binds)
    }
}

/// A batch's bind groups, one per distinct `BindKey`, and which one each dispatch uses.
struct Groups {
    made: Vec<wgpu::BindGroup>,
    of: Vec<usize>,
}

impl Groups {
    fn of(&self, dispatch: usize) -> &wgpu::BindGroup {
        &self.made[self.of[dispatch]]
    }
}

/// Distinct kernel names an error message lists before "...".
const KERNELS_NAMED: usize = 5;

/// Dispatches timed per query set: wgpu caps a set at `QUERY_SET_MAX_QUERIES` (4096), two
/// timestamps per dispatch.
pub const TIMED_DISPATCHES_PER_SET: usize = (wgpu::QUERY_SET_MAX_QUERIES / 2) as usize;

/// The bind group of one recorded dispatch: its slice of the batch's parameter buffer at
/// binding 0, then its storage bindings.
fn bind_group(ctx: &GpuContext, c: &Cmd, params_buf: Option<&wgpu::Buffer>) -> wgpu::BindGroup {
    let mut entries = Vec::with_capacity(c.binds.len() + 1);
    if let (Some((off, size)), Some(buf)) = (c.params, params_buf) {
        entries.push(wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: buf,
                offset: off,
                size: std::num::NonZeroU64::new(size),
            }),
        });
    }
    for (i, b) in &c.binds {
        entries.push(wgpu::BindGroupEntry {
            binding: *i,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &b.buffer,
                offset: b.offset,
                size: b.size.and_then(std::num::NonZeroU64::new),
            }),
        });
    }
    ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some(&c.kernel.name),
        layout: &c.kernel.layout,
        entries: &entries,
    })
}

/// Dispatches recorded in order and sent as one submission; nothing is read back until the
/// caller asks for a tensor.
pub struct Batch<'a> {
    ctx: &'a GpuContext,
    label: String,
    cmds: Vec<Cmd>,
    params: Vec<u8>,
    /// Where each distinct parameter block sits in `params`: the same op on the same shapes
    /// (every step of a sampling call) shares one block, and so its bind group.
    param_at: HashMap<Vec<u8>, (u64, u64)>,
}

impl Batch<'_> {
    pub fn len(&self) -> usize {
        self.cmds.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cmds.is_empty()
    }

    /// Records `kernel` over `groups` workgroups. `params` (a `#[repr(C)]` Pod struct's bytes)
    /// go to binding 0; `binds` are (binding index, buffer) pairs. Refused, as WebGPU refuses
    /// them within a dispatch: a buffer bound writable and also read-only (any ranges, since
    /// usage is tracked per buffer), and overlapping ranges of a buffer bound writable twice.
    pub fn dispatch(
        &mut self,
        kernel: &Arc<Kernel>,
        params: Option<&[u8]>,
        binds: &[(u32, Bind)],
        groups: [u32; 3],
    ) -> Result<()> {
        for (i, (bi, a)) in binds.iter().enumerate() {
            for (bj, b) in &binds[i + 1..] {
                if !Arc::ptr_eq(&a.buffer, &b.buffer) {
                    continue;
                }
                let (wa, wb) = (kernel.writable.contains(bi), kernel.writable.contains(bj));
                if wa != wb {
                    bail!(
                        "kernel {}: bindings {bi} and {bj} are views of one buffer (`{}` and \
                         `{}`), one written and one read; wgpu refuses that even for disjoint \
                         ranges: read from or write to another buffer",
                        kernel.name,
                        a.buffer_label,
                        b.buffer_label
                    );
                }
                if wa && a.overlaps(b) {
                    bail!(
                        "kernel {}: bindings {bi} and {bj} share buffer `{}` and one is written; \
                         use a separate output tensor",
                        kernel.name,
                        a.buffer_label
                    );
                }
            }
        }
        let params = params.map(|p| {
            if let Some(&at) = self.param_at.get(p) {
                return at;
            }
            let align = self.ctx.limits.min_uniform_buffer_offset_alignment as usize;
            let off = self.params.len().next_multiple_of(align);
            self.params.resize(off, 0);
            self.params.extend_from_slice(p);
            // Uniform blocks are sized in 16-byte units.
            let size = p.len().next_multiple_of(16);
            self.params.resize(off + size, 0);
            let at = (off as u64, size as u64);
            self.param_at.insert(p.to_vec(), at);
            at
        });
        self.cmds.push(Cmd {
            kernel: kernel.clone(),
            params,
            binds: binds.to_vec(),
            groups,
            family: None,
        });
        Ok(())
    }

    /// The recorded dispatches `n` times over, in order: a tuning run's work repeated in one
    /// submission. The copies share their parameter blocks and bind groups.
    pub fn repeated(mut self, n: usize) -> Self {
        let once = std::mem::take(&mut self.cmds);
        self.cmds = (0..n.max(1)).flat_map(|_| once.iter().cloned()).collect();
        self
    }

    /// Names the family of the last recorded dispatch (e.g. `conv1d::forward`, whatever
    /// variant runs it) and the floating-point operations it does, for the profile's per-family
    /// rates.
    pub fn count(&mut self, family: &'static str, flops: f64) {
        if let Some(c) = self.cmds.last_mut() {
            c.family = Some((family, flops));
        }
    }

    /// Bind groups the batch will make: one per distinct (kernel, parameters, buffers), so
    /// the K steps of a sampling call, which bind the same buffers each step, share theirs.
    pub fn bind_group_count(&self) -> usize {
        self.group_index().1.len()
    }

    /// For each dispatch, the index of its bind group among the distinct ones; and the first
    /// dispatch of each distinct one (whose bindings make it).
    fn group_index(&self) -> (Vec<usize>, Vec<usize>) {
        let mut seen: HashMap<BindKey, usize> = HashMap::new();
        let mut firsts = Vec::new();
        let of = self
            .cmds
            .iter()
            .enumerate()
            .map(|(i, c)| {
                *seen.entry(c.bind_key()).or_insert_with(|| {
                    firsts.push(i);
                    firsts.len() - 1
                })
            })
            .collect();
        (of, firsts)
    }

    fn bind_groups(&self) -> Result<Groups> {
        let ctx = self.ctx;
        let params_buf = (!self.params.is_empty()).then(|| {
            wgpu::util::DeviceExt::create_buffer_init(
                &ctx.device,
                &wgpu::util::BufferInitDescriptor {
                    label: Some("params"),
                    contents: &self.params,
                    usage: wgpu::BufferUsages::UNIFORM,
                },
            )
        });
        // One error scope for the whole batch: a scope per bind group costs more than the
        // binding itself on a fast path of thousands of dispatches.
        scoped(
            ctx,
            || {
                format!(
                    "binding buffers for {}",
                    self.kernels_in(0..self.cmds.len())
                )
            },
            || {
                let (of, firsts) = self.group_index();
                let made = firsts
                    .iter()
                    .map(|&i| bind_group(ctx, &self.cmds[i], params_buf.as_ref()))
                    .collect();
                Groups { made, of }
            },
        )
    }

    /// Records dispatches `range`; without `queries` all in one compute pass (wgpu orders the
    /// dispatches inside it by their buffer use), with them one pass per dispatch, whose
    /// timestamps are 2 (i - start) and 2 (i - start) + 1 of that set.
    fn encode(
        &self,
        enc: &mut wgpu::CommandEncoder,
        range: std::ops::Range<usize>,
        groups: &Groups,
        queries: Option<&wgpu::QuerySet>,
    ) {
        let Some(set) = queries else {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(&self.label),
                timestamp_writes: None,
            });
            for i in range {
                let c = &self.cmds[i];
                pass.set_pipeline(&c.kernel.pipeline);
                pass.set_bind_group(0, groups.of(i), &[]);
                pass.dispatch_workgroups(c.groups[0], c.groups[1], c.groups[2]);
            }
            return;
        };
        let first = range.start;
        for i in range {
            let c = &self.cmds[i];
            let q = 2 * (i - first) as u32;
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(&c.kernel.name),
                timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                    query_set: set,
                    beginning_of_pass_write_index: Some(q),
                    end_of_pass_write_index: Some(q + 1),
                }),
            });
            pass.set_pipeline(&c.kernel.pipeline);
            pass.set_bind_group(0, groups.of(i), &[]);
            pass.dispatch_workgroups(c.groups[0], c.groups[1], c.groups[2]);
        }
    }

    /// The kernels of dispatches `range` for an error message: the count and the first few
    /// distinct names (a K = 100 sampling call holds ~14,000 dispatches).
    fn kernels_in(&self, range: std::ops::Range<usize>) -> String {
        let mut names: Vec<&str> = Vec::new();
        for c in &self.cmds[range.clone()] {
            if !names.contains(&c.kernel.name.as_str()) {
                names.push(&c.kernel.name);
            }
        }
        let shown = names.len().min(KERNELS_NAMED);
        let more = if names.len() > shown { ", ..." } else { "" };
        format!(
            "{} dispatches of {} kernels: {}{more}",
            range.len(),
            names.len(),
            names[..shown].join(", ")
        )
    }

    fn encoder(&self) -> wgpu::CommandEncoder {
        self.ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some(&self.label),
            })
    }

    /// Encodes and submits dispatches `range`, checking for validation errors.
    fn send(
        &self,
        range: std::ops::Range<usize>,
        groups: &Groups,
        timed: Option<&super::timing::TimedSet>,
        what: &str,
    ) -> Result<(wgpu::SubmissionIndex, Option<wgpu::Buffer>)> {
        let ctx = self.ctx;
        let mut enc = self.encoder();
        self.encode(&mut enc, range.clone(), groups, timed.map(|t| &t.set));
        let resolve = timed.map(|t| t.resolve(&ctx.device, &mut enc, range.len()));
        let cmdbuf = scoped(
            ctx,
            || format!("{what} ({})", self.kernels_in(range)),
            || enc.finish(),
        )?;
        let idx = ctx.queue.submit([cmdbuf]);
        ctx.take_uncaptured(what)?;
        Ok((idx, resolve))
    }

    /// Sends every recorded dispatch; returns once they are queued (not finished), unless
    /// profiling is on, in which case it waits and records per-kernel times.
    pub fn submit(self) -> Result<wgpu::SubmissionIndex> {
        let ctx = self.ctx;
        let what = format!("running batch `{}`", self.label);
        let groups = self.bind_groups()?;
        let profiling = ctx.profiler.lock().unwrap().enabled;
        let n = self.cmds.len();
        if !profiling {
            return Ok(self.send(0..n, &groups, None, &what)?.0);
        }
        // Wall-clock fallback: one submission per dispatch, each waited for. With timestamps:
        // one submission per chunk of dispatches that fits a query set.
        let chunk = if ctx.has_timestamps() {
            TIMED_DISPATCHES_PER_SET
        } else {
            1
        };
        let mut last = None;
        for first in (0..n).step_by(chunk) {
            let range = first..(first + chunk).min(n);
            let timed = ctx.has_timestamps().then(|| {
                ctx.profiler
                    .lock()
                    .unwrap()
                    .query_set(&ctx.device, range.len())
            });
            let t0 = std::time::Instant::now();
            let (idx, staging) = self.send(range.clone(), &groups, timed.as_ref(), &what)?;
            ctx.wait(Some(idx.clone()), &what)?;
            let wall_ns = t0.elapsed().as_nanos() as f64;
            let mut times = vec![wall_ns];
            if let Some(staging) = staging {
                let ticks = super::timing::read_ticks(ctx, &staging, &what)?;
                let period = ctx.queue.get_timestamp_period() as f64;
                times = (0..range.len())
                    .map(|j| ticks[2 * j + 1].saturating_sub(ticks[2 * j]) as f64 * period)
                    .collect();
            }
            let mut prof = ctx.profiler.lock().unwrap();
            for (i, ns) in range.zip(times) {
                prof.add(&self.cmds[i].kernel.name, ns, self.cmds[i].family);
            }
            last = Some(idx);
        }
        last.ok_or_else(|| anyhow!("{what}: empty batch"))
    }

    /// Submits and waits until the GPU has finished.
    pub fn run(self) -> Result<()> {
        let ctx = self.ctx;
        let what = format!("running batch `{}`", self.label);
        let idx = self.submit()?;
        ctx.wait(Some(idx), &what)
    }
}
