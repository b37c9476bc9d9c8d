//! Running reference fixtures (kernels-test/fixtures/README.md) on the adapter in use and
//! measuring each output and gradient against the fixture's float64 values: what `adaplan
//! check` prints and the kernel tests assert.

pub mod ddpm;
pub mod invdyn;
pub mod ops;
mod ops_mlp;
pub mod sample;
pub mod unet;

use crate::gpu::GpuContext;
use crate::util::safetensors::StFile;
use anyhow::{Result, bail};
use std::path::Path;

/// README's acceptance bars for a float32 port: forward values within 1e-4 of the tensor's max
/// |f64|, gradients within 1e-3 of max(tensor max, 1e-3 x the model's largest gradient). That is
/// 100x PyTorch's own float32 error, room for WGSL's exp/tanh and another summation order; the
/// Vulkan spec's loosest exp / log / sqrt stay well inside it (docs/gpu-precision.md).
pub const FORWARD_TOL: f64 = 1e-4;
pub const GRAD_TOL: f64 = 1e-3;
pub const GRAD_FLOOR: f64 = 1e-3;
/// The README treats the 20-step sampling chain about 10x looser than a single forward: each
/// step feeds its rounding into the next U-Net call.
pub const CHAIN_TOL: f64 = 1e-3;
/// The schedule is built in f64 on the host: only the order of f64 operations may differ.
pub const SCHEDULE_TOL: f64 = 1e-10;

/// One compared tensor.
#[derive(Clone, Debug)]
pub struct Row {
    pub name: String,
    pub max_abs: f64,
    pub max_ref: f64,
    /// max_abs / max(max_ref, floor)
    pub rel: f64,
    pub tol: f64,
}

impl Row {
    pub fn ok(&self) -> bool {
        self.rel <= self.tol
    }
}

pub(crate) fn row(name: &str, got: &[f32], want: &[f64], floor: f64, tol: f64) -> Result<Row> {
    let got: Vec<f64> = got.iter().map(|&v| v as f64).collect();
    row64(name, &got, want, floor, tol)
}

/// [`row`] for values computed in f64 (host-side quantities such as the schedule).
pub(crate) fn row64(name: &str, got: &[f64], want: &[f64], floor: f64, tol: f64) -> Result<Row> {
    if got.len() != want.len() {
        bail!(
            "`{name}`: {} values computed, {} in the fixture",
            got.len(),
            want.len()
        );
    }
    let mut max_abs = 0.0f64;
    let mut max_ref = 0.0f64;
    for (g, w) in got.iter().zip(want) {
        let d = (g - w).abs();
        // NaN must fail, not vanish in max()
        max_abs = if d.is_nan() {
            f64::INFINITY
        } else {
            max_abs.max(d)
        };
        max_ref = max_ref.max(w.abs());
    }
    let denom = max_ref.max(floor);
    let rel = if denom > 0.0 {
        max_abs / denom
    } else {
        max_abs
    };
    Ok(Row {
        name: name.to_string(),
        max_abs,
        max_ref,
        rel,
        tol,
    })
}

/// Everything measured for one fixture.
pub struct Report {
    pub rows: Vec<Row>,
    /// Whether the parameter gradients were compared with true float64 values.
    pub f64_param_grads: bool,
}

/// What [`verify_file`] made of one file.
pub enum Verdict {
    Checked(Report),
    /// A `*.f64grad` companion, read with the U-Net fixture beside it.
    Companion,
    /// A kind (or op) this module has no check for, as `kind` or ``kind `op` ``.
    Unknown(String),
}

/// Runs the fixture at `path` on `ctx`, told apart by its `kind` (and `op`) metadata.
pub fn verify_file(ctx: &GpuContext, path: &Path) -> Result<Verdict> {
    let f = StFile::open(path)?;
    let kind = f.meta("kind").unwrap_or("unknown").to_string();
    let op = f.meta("op").unwrap_or_default().to_string();
    let report = match kind.as_str() {
        "temporal_unet" => unet::verify_fixture(ctx, path)?,
        "temporal_unet_f64grad" => return Ok(Verdict::Companion),
        "op" if ops::OPS.contains(&op.as_str()) => ops::verify_op_fixture(ctx, &f)?,
        "action_ensemble" => invdyn::verify_fixture(ctx, &f)?,
        "ddpm_schedule" => ddpm::verify_schedule(&f)?,
        "ddpm_step" => ddpm::verify_step(ctx, &f)?,
        "ddpm_sample" => sample::verify_fixture(ctx, &f)?,
        _ if op.is_empty() => return Ok(Verdict::Unknown(kind)),
        _ => return Ok(Verdict::Unknown(format!("{kind} `{op}`"))),
    };
    Ok(Verdict::Checked(report))
}

/// A number from the fixture's metadata, with an error naming the file and the key.
pub(crate) fn meta_num<T: std::str::FromStr>(f: &StFile, key: &str) -> Result<T>
where
    T::Err: std::fmt::Display,
{
    let raw = f.meta(key)?;
    raw.trim().parse().map_err(|e| {
        anyhow::anyhow!(
            "{}: metadata `{key}` = `{raw}` is not a number: {e}",
            f.path.display()
        )
    })
}

/// Named errors for a fixture tensor that is not what the check expects.
pub(crate) fn expect_len(f: &StFile, key: &str, got: usize, want: usize) -> Result<()> {
    if got != want {
        bail!(
            "{}: `{key}` has {got} values, expected {want}",
            f.path.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_fail_on_nan_and_use_the_floor() {
        let r = row("a", &[1.0, f32::NAN], &[1.0, 2.0], 0.0, 1e-4).unwrap();
        assert!(!r.ok() && r.rel.is_infinite());
        // all-zero reference: the floor turns the absolute error into a relative one
        let r = row("b", &[1e-6, 0.0], &[0.0, 0.0], 1e-2, 1e-3).unwrap();
        assert!(r.ok() && (r.rel - 1e-4).abs() < 1e-12, "{r:?}");
        let r = row("c", &[1.1], &[1.0], 0.0, 1e-3).unwrap();
        assert!(!r.ok());
        assert!(row("d", &[1.0], &[1.0, 2.0], 0.0, 1.0).is_err());
    }

    #[test]
    fn metadata_numbers_fail_by_file_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("fx.safetensors");
        let meta = [("w", "1.2"), ("K", "twenty")]
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .into();
        crate::util::safetensors::write(
            &p,
            &[crate::util::safetensors::Out::F32("x", vec![1], &[0.0])],
            meta,
        )
        .unwrap();
        let f = StFile::open(&p).unwrap();
        assert_eq!(meta_num::<f32>(&f, "w").unwrap(), 1.2);
        for key in ["K", "noise_scale"] {
            let e = meta_num::<usize>(&f, key).unwrap_err().to_string();
            assert!(e.contains("fx.safetensors") && e.contains(key), "{e}");
        }
    }
}
