// Softmax and cross-entropy with integer labels over rows of `classes` logits, stable for
// extreme logits (log-sum-exp around the row maximum), and the weighted means that give the
// mean / masked-mean losses. Rows are `batch` blocks of `period` rows: weights are indexed by
// the row within its block, labels by the row modulo `label_period` (= period: M ensemble
// members share one label vector; = rows: each member has its own minibatch's labels).
// Reductions run in a fixed order (per-thread strided sums, then a fixed tree), no atomics.

struct Params {
    rows: u32,
    classes: u32,
    period: u32,
    label_period: u32,
}

const WG: u32 = 64u;
const RED: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> labels: array<u32>;
@group(0) @binding(3) var<storage, read> weights: array<f32>;
@group(0) @binding(4) var<storage, read> norm: array<f32>;
@group(0) @binding(5) var<storage, read> gin: array<f32>;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;

const NAN_BITS: u32 = 0x7fc00000u;

var<workgroup> partial: array<f32, RED>;

// The row of a 1-D grid that may be folded into 2-D (see GpuContext::grid_1d).
fn row(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

fn row_max(base: u32) -> f32 {
    var mx = x[base];
    for (var c = 1u; c < p.classes; c++) {
        mx = max(mx, x[base + c]);
    }
    return mx;
}

// log(sum(exp(x - max))) + max, each exp of a non-positive number.
fn row_lse(base: u32) -> f32 {
    let mx = row_max(base);
    var s = 0.0;
    for (var c = 0u; c < p.classes; c++) {
        s += exp(x[base + c] - mx);
    }
    return mx + log(s);
}

@compute @workgroup_size(WG)
fn softmax(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row(gid, nwg);
    if r >= p.rows {
        return;
    }
    let base = r * p.classes;
    let lse = row_lse(base);
    for (var c = 0u; c < p.classes; c++) {
        out[base + c] = exp(x[base + c] - lse);
    }
}

// x = softmax output, gin = dL/dprobs: out = p * (g - sum(p * g))
@compute @workgroup_size(WG)
fn softmax_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row(gid, nwg);
    if r >= p.rows {
        return;
    }
    let base = r * p.classes;
    var dot = 0.0;
    for (var c = 0u; c < p.classes; c++) {
        dot += x[base + c] * gin[base + c];
    }
    for (var c = 0u; c < p.classes; c++) {
        out[base + c] = x[base + c] * (gin[base + c] - dot);
    }
}

// out[r] = lse(x[r]) - x[r, label]; a label outside 0..classes gives NaN, never a silent value.
@compute @workgroup_size(WG)
fn ce_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row(gid, nwg);
    if r >= p.rows {
        return;
    }
    let base = r * p.classes;
    let label = labels[r % p.label_period];
    var picked = bitcast<f32>(NAN_BITS);
    if label < p.classes {
        picked = x[base + label];
    }
    out[r] = row_lse(base) - picked;
}

// The workgroup's sum of each thread's `total`, combined in a fixed tree order.
fn tree_sum(lid: u32, total: f32) -> f32 {
    partial[lid] = total;
    workgroupBarrier();
    for (var s = RED / 2u; s > 0u; s >>= 1u) {
        if lid < s {
            partial[lid] += partial[lid + s];
        }
        workgroupBarrier();
    }
    return partial[0];
}

// out[0] = 1 / sum(weights[0..period]), or 0 when the weights sum to 0 (an all-padding batch
// then has zero loss and zero gradient instead of NaN).
@compute @workgroup_size(RED)
fn mask_norm(@builtin(local_invocation_id) lid3: vec3<u32>) {
    let lid = lid3.x;
    var s = 0.0;
    for (var i = lid; i < p.period; i += RED) {
        s += weights[i];
    }
    let total = tree_sum(lid, s);
    if lid == 0u {
        out[0] = select(0.0, 1.0 / total, total != 0.0);
    }
}

// out[z] = norm[0] * sum_i weights[i] * x[z * period + i], one workgroup per z.
@compute @workgroup_size(RED)
fn weighted_mean(@builtin(local_invocation_id) lid3: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let lid = lid3.x;
    let z = wid.x;
    var s = 0.0;
    for (var i = lid; i < p.period; i += RED) {
        s += weights[i] * x[z * p.period + i];
    }
    let total = tree_sum(lid, s);
    if lid == 0u {
        out[z] = total * norm[0];
    }
}

// Gradient of sum_z gin[z] * norm * sum_i weights[i] * ce[z, i] wrt the logits:
// out[r, c] = gin[z] * norm * weights[i] * (softmax(x[r])[c] - [c == label]).
@compute @workgroup_size(WG)
fn ce_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row(gid, nwg);
    if r >= p.rows {
        return;
    }
    let i = r % p.period;
    var coef = gin[r / p.period] * norm[0] * weights[i];
    let base = r * p.classes;
    let label = labels[r % p.label_period];
    let lse = row_lse(base);
    if label >= p.classes {
        coef = bitcast<f32>(NAN_BITS);
    }
    for (var c = 0u; c < p.classes; c++) {
        let onehot = select(0.0, 1.0, c == label);
        out[base + c] = coef * (exp(x[base + c] - lse) - onehot);
    }
}
