//! shaders/mish.wgsl: PyTorch fixture (edge values through the softplus overflow region and
//! random values), an f64 CPU formula, and finite differences.

use crate::common::{ctx, data, fixture};
use crate::cpu_ref;
use crate::fixture_check::{assert_f64, check, load, poisoned, read, run};
use adaplan::gpu::Tensor;
use adaplan::nn::ops::mish;

fn gpu(x: &Tensor, gy: &Tensor) -> [Tensor; 2] {
    let y = poisoned("y", &x.shape);
    let gx = poisoned("gx", &x.shape);
    run("mish", |b| {
        mish::forward(ctx(), b, x, &y).unwrap();
        mish::backward(ctx(), b, x, gy, &gx).unwrap();
    });
    [y, gx]
}

#[test]
fn mish_matches_torch_fixture() {
    let f = fixture("ops_mish");
    for case in ["edge", "random"] {
        let key = |s: &str| format!("{case}.{s}");
        let [y, gx] = gpu(&load(&f, &key("x")), &load(&f, &key("gy")));
        // Any conforming GPU: exp is within 3 + 2|x| ulp and t = tanh(softplus) is at most
        // ~0.5x as sensitive to it (docs/gpu-precision.md).
        check(&f, &key("f64.y"), &y, 1e-6, 1e-7);
        check(&f, &key("f64.grad.x"), &gx, 1e-6, 1e-7);
    }
}

#[test]
fn mish_matches_f64_formula_and_finite_differences() {
    let n = 1031; // not a multiple of the workgroup
    let xd: Vec<f32> = data(n, 41).iter().map(|v| v * 30.0).collect();
    let gyd = data(n, 42);
    let c = ctx();
    let x = c.upload_f32("x", &[n], &xd).unwrap();
    let [y, gx] = gpu(&x, &c.upload_f32("gy", &[n], &gyd).unwrap());
    let (y, gx) = (read(&y), read(&gx));
    let want: Vec<(f64, f64)> = xd.iter().map(|&v| cpu_ref::mish(v as f64)).collect();
    let wy: Vec<f64> = want.iter().map(|w| w.0).collect();
    let wg: Vec<f64> = want
        .iter()
        .zip(&gyd)
        .map(|(w, g)| w.1 * *g as f64)
        .collect();
    assert_f64("y", &y, &wy, 1e-6, 1e-6);
    assert_f64("gx", &gx, &wg, 1e-6, 1e-6);
    // derivative against central differences of the GPU forward itself
    let h = 1e-2f32;
    let shift = |d: f32| -> Vec<f32> {
        let xs: Vec<f32> = xd.iter().map(|v| v + d).collect();
        let t = c.upload_f32("xs", &[n], &xs).unwrap();
        let out = poisoned("ys", &[n]);
        run("fd", |b| mish::forward(c, b, &t, &out).unwrap());
        read(&out)
    };
    let (up, down) = (shift(h), shift(-h));
    let fd: Vec<f64> = (0..n)
        .map(|i| (up[i] - down[i]) as f64 / (2.0 * h as f64) * gyd[i] as f64)
        .collect();
    assert_f64("gx vs finite differences", &gx, &fd, 2e-3, 2e-3);
}
