//! The adapter's own FMA rate, by where an operand comes from (`shaders/fma_probe.wgsl`): no
//! load, one vec4 a step from a uniform window, or from storage. The kernels read their operands
//! one of these two ways, so these are the ceilings `bench kernels` and `bench all` hold each
//! family to (a storage-fed GEMM is no ceiling: on lavapipe every family outruns it).

use crate::gpu::{Bind, DType, GpuContext};
use anyhow::{Context, Result};
use serde::Serialize;

/// GFLOP/s of FMAs (2 FLOPs each) with each operand source.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct FmaRates {
    pub no_load: f64,
    /// The operand at an address shared by the workgroup, from a uniform window ...
    pub uniform: f64,
    /// ... or from storage.
    pub storage: f64,
    /// From storage at each lane's own address (neighbouring lanes, neighbouring vec4s).
    pub storage_lanes: f64,
}

/// Invocations: 256 x 1024, in workgroups of 64 along x.
const GRID: [u32; 3] = [4, 1024, 1];
const INVOCATIONS: f64 = 256.0 * 1024.0;
/// FLOPs an invocation does per iteration: 16 vec4 FMAs.
const FLOPS_PER_ITER: f64 = 16.0 * 4.0 * 2.0;
/// Iterations are doubled from the first count until one run takes this long (timer noise).
const MIN_RUN_S: f64 = 0.05;
const MAX_ITERS: u32 = 1 << 16;

/// The probe's buffers: the source (bound as storage and as a uniform window) and the output.
pub struct Probe<'c> {
    ctx: &'c GpuContext,
    storage: Bind,
    window: Bind,
    dst: crate::gpu::Tensor,
}

/// The probe's entries, by operand source.
pub const ENTRIES: [&str; 4] = ["no_load", "uniform_load", "storage_load", "storage_lanes"];

impl<'c> Probe<'c> {
    /// `src`: 4096 vec4s (16384 floats).
    pub fn new(ctx: &'c GpuContext, src: &[f32]) -> Result<Probe<'c>> {
        let src = ctx.upload_f32("fma probe source", &[src.len()], src)?;
        src.expect_shape(&[4096 * 4])?;
        let storage: Bind = (&src).into();
        let window = storage
            .uniform_window(0, ctx)
            .context("fma probe: the adapter cannot bind a 64 KiB uniform window")?;
        let dst = ctx.zeros("fma probe output", &[256 * 1024 * 4], DType::F32)?;
        Ok(Probe {
            ctx,
            storage,
            window,
            dst,
        })
    }

    /// Runs `entry` once at `iters` iterations; returns its kernel time in seconds.
    pub fn run(&self, entry: &'static str, iters: u32) -> Result<f64> {
        let ctx = self.ctx;
        let mut binds = vec![(2, self.storage.clone()), (3, (&self.dst).into())];
        if entry == "uniform_load" {
            binds.push((1, self.window.clone()));
        }
        let k = ctx.kernel("fma_probe", entry, &[("ITERS", iters as f64)])?;
        let ((), s) = ctx.profiled(|| {
            let mut bt = ctx.batch("fma probe");
            bt.dispatch(&k, None, &binds, GRID)?;
            bt.run()
        })?;
        Ok(s)
    }

    /// The last run's output: one vec4 per invocation, row `gid.y` of 256.
    pub fn output(&self) -> Result<Vec<f32>> {
        self.ctx.read_f32(&self.dst)
    }

    /// GFLOP/s of `entry`: the best of 3 runs after a warm-up, at an iteration count that makes
    /// a run take at least `MIN_RUN_S`.
    fn rate(&self, entry: &'static str) -> Result<f64> {
        let mut iters = 32u32;
        loop {
            self.run(entry, iters)?; // warm-up
            let best = (0..3).try_fold(f64::INFINITY, |b, _| {
                self.run(entry, iters).map(|s| b.min(s))
            })?;
            if best >= MIN_RUN_S || iters >= MAX_ITERS {
                return Ok(INVOCATIONS * iters as f64 * FLOPS_PER_ITER / best / 1e9);
            }
            iters *= 2;
        }
    }
}

/// Measures the three rates.
pub fn measure(ctx: &GpuContext) -> Result<FmaRates> {
    let src: Vec<f32> = (0..4096 * 4).map(|i| 1.0 + (i % 7) as f32 * 1e-3).collect();
    let p = Probe::new(ctx, &src)?;
    Ok(FmaRates {
        no_load: p.rate(ENTRIES[0])?,
        uniform: p.rate(ENTRIES[1])?,
        storage: p.rate(ENTRIES[2])?,
        storage_lanes: p.rate(ENTRIES[3])?,
    })
}

impl FmaRates {
    /// The report's lines on the rates.
    pub fn markdown(&self) -> String {
        format!(
            "The adapter's FMA rate (`shaders/fma_probe.wgsl`, best of 3): {:.1} GFLOP/s with no \
             loads; with one vec4 operand a step shared by the workgroup, **{:.1} from a uniform \
             window** and {:.1} from storage; {:.1} from storage at each lane's own address. \
             Family rates below are shares of the uniform-fed rate.\n",
            self.no_load, self.uniform, self.storage, self.storage_lanes
        )
    }
}
