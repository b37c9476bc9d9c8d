// Mish y = x * tanh(softplus(x)) and its derivative, element-wise (`mish_parts`, in
// include/mish_parts.wgsl, gives tanh(softplus(x)) and sigmoid(x)).

struct Params {
    n: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

override WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read> gy: array<f32>;
@group(0) @binding(4) var<storage, read_write> gx: array<f32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

@compute @workgroup_size(WG)
fn forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i < p.n {
        y[i] = x[i] * mish_parts(x[i]).x;
    }
}

// gx = gy * (t + x (1 - t^2) sigmoid(x)), t = tanh(softplus(x))
@compute @workgroup_size(WG)
fn backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i < p.n {
        let v = x[i];
        let ts = mish_parts(v);
        gx[i] = gy[i] * (ts.x + v * (1.0 - ts.x * ts.x) * ts.y);
    }
}
