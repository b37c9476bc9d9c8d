//! shaders/activation.wgsl: ReLU forward and backward against plain loops.

use crate::common::{assert_close, ctx, data, poisoned};
use adaplan::nn::ops::activation;

#[test]
fn relu_and_its_gradient_match_cpu() {
    let c = ctx();
    for n in [1usize, 3, 255, 257, 1001] {
        let mut x = data(n, 20 + n as u64);
        x[0] = 0.0; // the kink: both PyTorch and this gate the gradient off at exactly 0
        let dy = data(n, 30 + n as u64);
        let tx = c.upload_f32("x", &[n], &x).unwrap();
        let tdy = c.upload_f32("dy", &[n], &dy).unwrap();
        let (y, dx) = (poisoned("y", &[n]), poisoned("dx", &[n]));
        let mut b = c.batch("relu");
        activation::relu(c, &mut b, &tx, &y).unwrap();
        activation::relu_backward(c, &mut b, &y, &tdy, &dx).unwrap();
        b.run().unwrap();
        let want: Vec<f32> = x.iter().map(|v| v.max(0.0)).collect();
        assert_close("relu", &c.read_f32(&y).unwrap(), &want, 0.0, 0.0);
        let want: Vec<f32> = x
            .iter()
            .zip(&dy)
            .map(|(v, d)| if *v > 0.0 { *d } else { 0.0 })
            .collect();
        assert_close("relu backward", &c.read_f32(&dx).unwrap(), &want, 0.0, 0.0);
    }
    let a = poisoned("short", &[3]);
    let e = activation::relu(c, &mut c.batch("bad"), &a, &poisoned("long", &[4]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("short") && e.contains("long"), "{e}");
}
