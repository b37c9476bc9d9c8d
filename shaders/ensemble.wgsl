// Ensemble statistics per row n from M members' class probabilities probs[m, n, c]:
// the mean p[n, c], its entropy H[p] (natural log), the mean member entropy (aleatoric), their
// difference (mutual information, epistemic) and the argmax of the mean (first on ties).
// Members are summed in index order, so results repeat bit for bit.

struct Params {
    members: u32,
    rows: u32,
    classes: u32,
    _pad0: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> probs: array<f32>;
@group(0) @binding(2) var<storage, read_write> p_mean: array<f32>;
@group(0) @binding(3) var<storage, read_write> entropy: array<f32>;
@group(0) @binding(4) var<storage, read_write> aleatoric: array<f32>;
@group(0) @binding(5) var<storage, read_write> epistemic: array<f32>;
@group(0) @binding(6) var<storage, read_write> action: array<u32>;
// What the replanning gate reads, one vec4 per row (one readback instead of four):
// (action, entropy, aleatoric, epistemic).
@group(0) @binding(7) var<storage, read_write> gate: array<vec4<f32>>;

// -q ln q, with the limit 0 at q = 0.
fn plogp(q: f32) -> f32 {
    return select(0.0, -q * log(q), q > 0.0);
}

@compute @workgroup_size(WG)
fn stats(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = gid.x + gid.y * nwg.x * WG;
    if n >= p.rows {
        return;
    }
    let inv_m = 1.0 / f32(p.members);
    let stride = p.rows * p.classes;
    var member_h = 0.0;
    for (var m = 0u; m < p.members; m++) {
        var h = 0.0;
        for (var c = 0u; c < p.classes; c++) {
            h += plogp(probs[m * stride + n * p.classes + c]);
        }
        member_h += h;
    }
    var h_mean = 0.0;
    var best = 0u;
    var best_p = -1.0;
    for (var c = 0u; c < p.classes; c++) {
        var s = 0.0;
        for (var m = 0u; m < p.members; m++) {
            s += probs[m * stride + n * p.classes + c];
        }
        let q = s * inv_m;
        p_mean[n * p.classes + c] = q;
        h_mean += plogp(q);
        if q > best_p {
            best_p = q;
            best = c;
        }
    }
    let alea = member_h * inv_m;
    // Mutual information is non-negative; rounding can push it a hair below 0.
    let epi = max(h_mean - alea, 0.0);
    entropy[n] = h_mean;
    aleatoric[n] = alea;
    epistemic[n] = epi;
    action[n] = best;
    gate[n] = vec4<f32>(f32(best), h_mean, alea, epi);
}
