//! Shared by every kernel test: one device for the whole binary and comparison helpers.
#![allow(dead_code)] // helpers for every op family; not every one uses each

use adaplan::gpu::{GpuContext, GpuOptions};
use std::sync::OnceLock;

/// The adapter the environment selects (lavapipe on CI), opened once.
pub fn ctx() -> &'static GpuContext {
    static CTX: OnceLock<GpuContext> = OnceLock::new();
    CTX.get_or_init(|| {
        let opts = GpuOptions {
            poll_timeout: std::time::Duration::from_secs(60),
            ..Default::default()
        };
        GpuContext::new(&opts).expect("a GPU or software adapter (install mesa-vulkan-drivers)")
    })
}

/// Deterministic test data in [-1, 1) from a tiny LCG, so tests need no RNG crate.
pub fn data(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Fails with the first offending index unless |got - want| <= atol + rtol * |want|.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], atol: f32, rtol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let err = (g - w).abs();
        assert!(
            err <= atol + rtol * w.abs(),
            "{what}: index {i}: got {g}, want {w} (err {err})"
        );
    }
}

/// The checkout the tests read fixtures and shaders from: `ADAPLAN_ROOT` where set (a prebuilt
/// test binary run on another machine, `scripts/gpu-check.sh --prebuilt`), else the one it was
/// built in.
pub fn root() -> std::path::PathBuf {
    std::env::var_os("ADAPLAN_ROOT")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}

/// The `adaplan` binary: `ADAPLAN_BIN` where set (the prebuilt one beside this test binary),
/// else the one cargo built with the tests.
pub fn adaplan_bin() -> std::path::PathBuf {
    std::env::var_os("ADAPLAN_BIN")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| env!("CARGO_BIN_EXE_adaplan").into())
}

/// kernels-test/fixtures/NAME.safetensors (PyTorch references copied from shared/fixtures/torch).
pub fn fixture_path(name: &str) -> std::path::PathBuf {
    root()
        .join("kernels-test/fixtures")
        .join(format!("{name}.safetensors"))
}

pub fn fixture(name: &str) -> adaplan::util::safetensors::StFile {
    adaplan::util::safetensors::StFile::open(&fixture_path(name)).unwrap()
}

/// Fails unless max |got - want| <= rel * max(max |want|, floor), the fixtures' acceptance
/// rule (want is a float64 reference).
pub fn assert_rel(what: &str, got: &[f32], want: &[f64], rel: f64, floor: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(floor, |m, w| m.max(w.abs()));
    let (mut worst, mut at) = (0.0f64, 0usize);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let err = (*g as f64 - w).abs();
        // NaN (an unwritten or broken element) always becomes the worst.
        if err.is_nan() || err > worst {
            (worst, at) = (err, i);
        }
    }
    assert!(
        !worst.is_nan() && worst <= rel * scale,
        "{what}: index {at}: got {}, want {} (err {worst:.3e} > {rel:.1e} x {scale:.3e})",
        got[at],
        want[at]
    );
}

/// A tensor pre-filled with NaN, so an element the kernel forgets to write fails the test.
pub fn poisoned(name: &str, shape: &[usize]) -> adaplan::gpu::Tensor {
    let n = shape.iter().product();
    ctx().upload_f32(name, shape, &vec![f32::NAN; n]).unwrap()
}

/// An integer label tensor of a fixture as the u32 class indices the kernels take.
pub fn fixture_labels(f: &adaplan::util::safetensors::StFile, name: &str) -> Vec<u32> {
    let v = f.i64(name).unwrap().data;
    v.iter().map(|l| u32::try_from(*l).unwrap()).collect()
}

/// Uploads f32 test data.
pub fn up(name: &str, shape: &[usize], v: &[f32]) -> adaplan::gpu::Tensor {
    ctx().upload_f32(name, shape, v).unwrap()
}

/// Reads an f32 tensor back.
pub fn read(t: &adaplan::gpu::Tensor) -> Vec<f32> {
    ctx().read_f32(t).unwrap()
}
