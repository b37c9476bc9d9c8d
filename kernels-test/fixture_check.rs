//! Comparing GPU results with the float64 fixture values, and running one op on a fresh batch.
#![allow(dead_code)]

use crate::common::ctx;
use adaplan::gpu::{Batch, Tensor};
use adaplan::util::safetensors::StFile;

/// max |got - want| over the tensor, and max |want|.
pub fn max_err(got: &[f32], want: &[f64]) -> (f64, f64) {
    assert_eq!(got.len(), want.len(), "length");
    let mut err = 0.0f64;
    let mut scale = 0.0f64;
    for (g, w) in got.iter().zip(want) {
        assert!(g.is_finite(), "non-finite value {g}");
        err = err.max((*g as f64 - w).abs());
        scale = scale.max(w.abs());
    }
    (err, scale)
}

/// Fails unless max |got - want| <= rel * max(max |want|, floor) + atol.
pub fn assert_f64(what: &str, got: &[f32], want: &[f64], rel: f64, atol: f64) {
    let (err, scale) = max_err(got, want);
    assert!(
        err <= rel * scale + atol,
        "{what}: max abs error {err:e} over max |ref| {scale:e} (allowed {rel:e} rel + {atol:e} abs)"
    );
}

/// Compares a GPU tensor with `<key>` as float64 from the fixture.
pub fn check(f: &StFile, key: &str, got: &Tensor, rel: f64, atol: f64) {
    let want = f.f64(key).unwrap();
    assert_eq!(got.shape, want.shape, "{key}: shape");
    let got = ctx().read_f32(got).unwrap();
    assert_f64(key, &got, &want.data, rel, atol);
}

/// A fixture tensor uploaded as f32 with its own shape and name.
pub fn load(f: &StFile, key: &str) -> Tensor {
    let l = f.f32(key).unwrap();
    ctx().upload_f32(key, &l.shape, &l.data).unwrap()
}

/// A tensor filled with NaN, so any element a kernel fails to write shows up.
pub fn poisoned(name: &str, shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    ctx().upload_f32(name, shape, &vec![f32::NAN; n]).unwrap()
}

/// Records with `f` into one batch and runs it.
pub fn run(label: &str, f: impl FnOnce(&mut Batch)) {
    let mut b = ctx().batch(label);
    f(&mut b);
    b.run().unwrap();
}

/// The fixture's case names (the `cases` metadata keys).
pub fn cases(f: &StFile) -> Vec<String> {
    let v = f.meta_json("cases").unwrap();
    v.as_object().unwrap().keys().cloned().collect()
}

pub fn read(t: &Tensor) -> Vec<f32> {
    ctx().read_f32(t).unwrap()
}
