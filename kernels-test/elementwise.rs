//! shaders/elementwise.wgsl against plain loops, on awkward sizes.

use crate::common::{assert_close, ctx, data};
use adaplan::gpu::DType;
use adaplan::nn::ops::elementwise;

#[test]
fn add_scale_axpy_match_cpu() {
    let c = ctx();
    for n in [1usize, 7, 255, 257, 1000] {
        let a = data(n, 1);
        let b = data(n, 2);
        let ta = c.upload_f32("a", &[n], &a).unwrap();
        let tb = c.upload_f32("b", &[n], &b).unwrap();
        let sum = c.zeros("sum", &[n], DType::F32).unwrap();
        let scaled = c.zeros("scaled", &[n], DType::F32).unwrap();
        let acc = c.upload_f32("acc", &[n], &a).unwrap();
        let mut batch = c.batch("elementwise");
        elementwise::add(c, &mut batch, &ta, &tb, &sum).unwrap();
        elementwise::scale(c, &mut batch, &ta, -2.5, &scaled).unwrap();
        elementwise::axpy(c, &mut batch, &acc, 0.5, &tb).unwrap();
        batch.run().unwrap();
        let want: Vec<f32> = a.iter().zip(&b).map(|(x, y)| x + y).collect();
        assert_close("add", &c.read_f32(&sum).unwrap(), &want, 0.0, 0.0);
        let want: Vec<f32> = a.iter().map(|x| -2.5 * x).collect();
        assert_close("scale", &c.read_f32(&scaled).unwrap(), &want, 0.0, 0.0);
        let want: Vec<f32> = a.iter().zip(&b).map(|(x, y)| x + 0.5 * y).collect();
        assert_close("axpy", &c.read_f32(&acc).unwrap(), &want, 1e-7, 0.0);
    }
}

#[test]
fn size_mismatch_is_an_error_naming_both_tensors() {
    let c = ctx();
    let a = c.zeros("left", &[3], DType::F32).unwrap();
    let b = c.zeros("right", &[4], DType::F32).unwrap();
    let mut batch = c.batch("bad");
    let e = elementwise::add(c, &mut batch, &a, &b, &a)
        .unwrap_err()
        .to_string();
    assert!(e.contains("left") && e.contains("right"), "{e}");
}
