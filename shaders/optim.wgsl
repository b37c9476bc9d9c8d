// Optimiser updates over one flat parameter tensor, one invocation per element.
// adam: PyTorch's Adam (no weight decay, no amsgrad), bias corrections folded into step_size
// and bc2_sqrt on the host; ema: a running average of the weights.

struct Params {
    n: u32,
    lr_step: f32,   // adam: lr / (1 - beta1^t); ema: unused
    bc2_sqrt: f32,  // adam: sqrt(1 - beta2^t)
    eps: f32,
    beta1: f32,     // ema: decay
    beta2: f32,
    // 1 - beta1 and 1 - beta2, rounded once from f64 on the host (ema: 1 - decay).
    c1: f32,
    c2: f32,
}

override WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> m: array<f32>;
@group(0) @binding(4) var<storage, read_write> v: array<f32>;
@group(0) @binding(5) var<storage, read> online: array<f32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

@compute @workgroup_size(WG)
fn adam(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i >= p.n {
        return;
    }
    let g = grad[i];
    let mi = p.beta1 * m[i] + p.c1 * g;
    let vi = p.beta2 * v[i] + p.c2 * (g * g);
    m[i] = mi;
    v[i] = vi;
    let denom = sqrt(vi) / p.bc2_sqrt + p.eps;
    param[i] = param[i] - p.lr_step * (mi / denom);
}

// param (the EMA copy) = decay * param + (1 - decay) * online
@compute @workgroup_size(WG)
fn ema(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i < p.n {
        param[i] = p.beta1 * param[i] + p.c1 * online[i];
    }
}
