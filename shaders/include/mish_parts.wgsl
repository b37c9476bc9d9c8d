// Shared by mish.wgsl, group_norm.wgsl, conv_norm.wgsl and linear.wgsl (prepended to each by
// src/gpu/shaders.rs).
// (tanh(softplus(v)), sigmoid(v)); tanh(softplus(v)) as n(n+2) / (n(n+2) + 2) with n = e^v,
// which never forms tanh of a large argument; above v = 20 softplus(v) = v (PyTorch's
// threshold) and the tanh is 1 to f32 precision, which also avoids e^v overflowing past 88.
fn mish_parts(v: f32) -> vec2<f32> {
    if v > 20.0 {
        return vec2(1.0, 1.0);
    }
    let n = exp(v);
    let q = n * (n + 2.0);
    return vec2(q / (q + 2.0), n / (1.0 + n));
}
