// Weighted MSE: loss = mean over all N entries of w[i % WN] * (pred - target)^2, with the weight
// [H, obs] broadcast over the batch (zero-weighted entries still count in N).
//   forward: one workgroup; each thread sums a strided slice, then a fixed tree: deterministic.
//   grad:    gpred = scale * 2 w (pred - target) / N, scale = dL/dloss.

struct Params {
    n: u32,
    wn: u32,
    scale: f32,
    _pad0: u32,
}

override WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> pred: array<f32>;
@group(0) @binding(2) var<storage, read> target_: array<f32>;
@group(0) @binding(3) var<storage, read> weights: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

var<workgroup> red: array<f32, WG>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

@compute @workgroup_size(WG)
fn mse_forward(@builtin(local_invocation_index) lid: u32) {
    var s = 0.0;
    for (var i = lid; i < p.n; i += WG) {
        let d = pred[i] - target_[i];
        s += weights[i % p.wn] * d * d;
    }
    red[lid] = s;
    workgroupBarrier();
    var half = WG / 2u;
    while half > 0u {
        if lid < half {
            red[lid] += red[lid + half];
        }
        workgroupBarrier();
        half /= 2u;
    }
    if lid == 0u {
        out[0] = red[0] / f32(p.n);
    }
}

@compute @workgroup_size(WG)
fn mse_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i < p.n {
        out[i] = p.scale * 2.0 * weights[i % p.wn] * (pred[i] - target_[i]) / f32(p.n);
    }
}
