// GroupNorm over [B, C, L] with G groups of C/G consecutive channels (a group is one contiguous
// run of C/G * L values), biased variance, affine gamma/beta [C].
//
// forward: two passes, mean then the mean of (x - mean)^2, because E[x^2] - E[x]^2 loses
// digits when |mean| >> std. Stats (mean, rstd) go to `stats` [B, G, 2] for the backward pass.
// backward_x: gx = rstd * (d - mean(d) - xhat * mean(d * xhat)), d = gy * gamma.
// backward_affine: one thread per channel: ggamma = sum gy * xhat, gbeta = sum gy.
//
// Two variants of forward / backward_x, chosen by the host from the group size n = C/G * L:
// - `forward`, `backward_x`: one workgroup per (b, g), a fixed-shape tree in workgroup memory.
//   For large groups (the paper's U-Net: n = 512..1024).
// - `forward_serial`, `backward_x_serial`: one invocation per (b, g), a plain loop. For small
//   groups (n = 32 in the quick U-Net), where the tree's barriers cost more than the sums:
//   on lavapipe each barrier switches every invocation of the workgroup.
// Both sum in a fixed order: deterministic for a given shape.
// `forward_act`, `forward_serial_act`: the same, and also act = mish(y) (+ emb[emb_row0 + b, c]
// when flags bit 2 is set) (+ res[b, c, l] when bit 3 is set): the U-Net block's GroupNorm ->
// Mish (-> + time embedding) (-> + the residual path) in one pass; act holds exactly what
// mish::forward, embed::add_over_len and elementwise::add would have written. emb_row0 lets a
// sampling call read one table of every step's embeddings. With bit 4, act also goes to
// copy[b, copy_off + c, l] of a [B, copy_c, L] tensor (the U-Net's skip concat).

struct Params {
    b: u32,
    c: u32,
    l: u32,
    g: u32,
    eps: f32,
    // bit 1: backward_affine adds into ggamma / gbeta; bit 2: the act entries add emb;
    // bit 3: they add res; bit 4: they also write act into copy
    flags: u32,
    emb_row0: u32,
    copy_c: u32,
    copy_off: u32,
    _pad1: u32,
    _pad2: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gamma: array<f32>;
@group(0) @binding(3) var<storage, read> beta: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read_write> stats: array<f32>;
@group(0) @binding(6) var<storage, read> gy: array<f32>;
@group(0) @binding(7) var<storage, read_write> gx: array<f32>;
@group(0) @binding(8) var<storage, read> stats_in: array<f32>;
@group(0) @binding(9) var<storage, read_write> ggamma: array<f32>;
@group(0) @binding(10) var<storage, read_write> gbeta: array<f32>;
@group(0) @binding(11) var<storage, read_write> act: array<f32>;
@group(0) @binding(12) var<storage, read> emb: array<f32>;
@group(0) @binding(13) var<storage, read> res: array<f32>;
@group(0) @binding(14) var<storage, read_write> copy: array<f32>;

var<workgroup> red: array<vec2<f32>, WG>;

// Sums v over the workgroup (tree, fixed order); every invocation gets the total.
fn workgroup_sum(lid: u32, v: vec2<f32>) -> vec2<f32> {
    red[lid] = v;
    workgroupBarrier();
    var half = WG / 2u;
    while half > 0u {
        if lid < half {
            red[lid] += red[lid + half];
        }
        workgroupBarrier();
        half /= 2u;
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

fn group_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// Values per group, C/G * L; group grp covers x[grp * n .. grp * n + n].
fn group_len() -> u32 {
    return (p.c / p.g) * p.l;
}

// The group's first channel.
fn first_channel(grp: u32) -> u32 {
    return (grp % p.g) * (p.c / p.g);
}

// The strided pieces shared by both variants: invocation `start` of `step` takes elements
// start, start + step, ... of the group's n values starting at `base`.
// Sum of x - shift; shift = the group's first value, so a large common offset does not
// cost digits in the sum (mean = shift + sum / n).
fn sum_x(base: u32, n: u32, shift: f32, start: u32, step: u32) -> f32 {
    var s = 0.0;
    for (var i = start; i < n; i += step) {
        s += x[base + i] - shift;
    }
    return s;
}

fn sum_sq_dev(base: u32, n: u32, mean: f32, start: u32, step: u32) -> f32 {
    var q = 0.0;
    for (var i = start; i < n; i += step) {
        let d = x[base + i] - mean;
        q += d * d;
    }
    return q;
}

// The serial entries (start 0, step 1) walk a group channel by channel and read each channel's
// gamma, beta and embedding once: on lavapipe every storage access is a loop over the lanes.
// The tree entries stride over the group and read them per element. The values are the same.

fn write_y(grp: u32, base: u32, n: u32, mean: f32, rstd: f32, start: u32, step: u32) {
    let c0 = first_channel(grp);
    if step == 1u {
        for (var c = 0u; c < p.c / p.g; c++) {
            let ga = gamma[c0 + c];
            let be = beta[c0 + c];
            for (var i = base + c * p.l; i < base + (c + 1u) * p.l; i++) {
                y[i] = (x[i] - mean) * rstd * ga + be;
            }
        }
        return;
    }
    for (var i = start; i < n; i += step) {
        let ch = c0 + i / p.l;
        y[base + i] = (x[base + i] - mean) * rstd * gamma[ch] + beta[ch];
    }
}

// emb[erow + ch] when the act entries add it (flags bit 2), else 0 (not read).
fn emb_of(erow: u32, ch: u32) -> f32 {
    var e = 0.0;
    if (p.flags & 4u) != 0u {
        e = emb[erow + ch];
    }
    return e;
}

// One element of write_y_act: x[at], position l of channel ch (of batch row `b`), with the
// channel's gamma, beta and emb_of already read.
fn y_act_at(b: u32, at: u32, ch: u32, l: u32, mr: vec2<f32>, ga: f32, be: f32, e: f32) {
    let v = (x[at] - mr.x) * mr.y * ga + be;
    y[at] = v;
    var a = v * mish_parts(v).x;
    if (p.flags & 4u) != 0u {
        a += e;
    }
    if (p.flags & 8u) != 0u {
        a += res[at];
    }
    act[at] = a;
    if (p.flags & 16u) != 0u {
        copy[(b * p.copy_c + p.copy_off + ch) * p.l + l] = a;
    }
}

// write_y, and act = mish(y) (+ emb[emb_row0 + b, ch]) (+ res).
fn write_y_act(grp: u32, base: u32, n: u32, mean: f32, rstd: f32, start: u32, step: u32) {
    let c0 = first_channel(grp);
    let b = grp / p.g;
    let erow = (p.emb_row0 + b) * p.c;
    let mr = vec2(mean, rstd);
    if step == 1u {
        for (var c = 0u; c < p.c / p.g; c++) {
            let ch = c0 + c;
            let ga = gamma[ch];
            let be = beta[ch];
            let e = emb_of(erow, ch);
            for (var l = 0u; l < p.l; l++) {
                y_act_at(b, base + c * p.l + l, ch, l, mr, ga, be, e);
            }
        }
        return;
    }
    for (var i = start; i < n; i += step) {
        let ch = c0 + i / p.l;
        y_act_at(b, base + i, ch, i % p.l, mr, gamma[ch], beta[ch], emb_of(erow, ch));
    }
}

// (sum d, sum d * xhat) over this invocation's elements.
fn sum_back(grp: u32, base: u32, n: u32, start: u32, step: u32) -> vec2<f32> {
    let mean = stats_in[2u * grp];
    let rstd = stats_in[2u * grp + 1u];
    let c0 = first_channel(grp);
    var s = vec2(0.0, 0.0);
    if step == 1u {
        for (var c = 0u; c < p.c / p.g; c++) {
            let ga = gamma[c0 + c];
            for (var i = base + c * p.l; i < base + (c + 1u) * p.l; i++) {
                let d = gy[i] * ga;
                s += vec2(d, d * (x[i] - mean) * rstd);
            }
        }
        return s;
    }
    for (var i = start; i < n; i += step) {
        let d = gy[base + i] * gamma[c0 + i / p.l];
        s += vec2(d, d * (x[base + i] - mean) * rstd);
    }
    return s;
}

// m = (mean d, mean d * xhat) of the whole group.
fn write_gx(grp: u32, base: u32, n: u32, m: vec2<f32>, start: u32, step: u32) {
    let mean = stats_in[2u * grp];
    let rstd = stats_in[2u * grp + 1u];
    let c0 = first_channel(grp);
    if step == 1u {
        for (var c = 0u; c < p.c / p.g; c++) {
            let ga = gamma[c0 + c];
            for (var i = base + c * p.l; i < base + (c + 1u) * p.l; i++) {
                gx[i] = rstd * (gy[i] * ga - m.x - (x[i] - mean) * rstd * m.y);
            }
        }
        return;
    }
    for (var i = start; i < n; i += step) {
        let d = gy[base + i] * gamma[c0 + i / p.l];
        let xhat = (x[base + i] - mean) * rstd;
        gx[base + i] = rstd * (d - m.x - xhat * m.y);
    }
}

// (mean, biased variance) of the group at `base`, summed over the workgroup.
fn tree_stats(lid: u32, base: u32, n: u32) -> vec2<f32> {
    let shift = x[base];
    let mean = shift + workgroup_sum(lid, vec2(sum_x(base, n, shift, lid, WG), 0.0)).x / f32(n);
    return vec2(mean, workgroup_sum(lid, vec2(sum_sq_dev(base, n, mean, lid, WG), 0.0)).x / f32(n));
}

// The same by one invocation.
fn serial_stats(base: u32, n: u32) -> vec2<f32> {
    let shift = x[base];
    let mean = shift + sum_x(base, n, shift, 0u, 1u) / f32(n);
    return vec2(mean, sum_sq_dev(base, n, mean, 0u, 1u) / f32(n));
}

fn save_stats(grp: u32, mean: f32, var_: f32) {
    stats[2u * grp] = mean;
    stats[2u * grp + 1u] = 1.0 / sqrt(var_ + p.eps);
}

@compute @workgroup_size(WG)
fn forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let grp = group_index(wid, nwg);
    // uniform control flow: every invocation of the workgroup takes the same branch
    if grp >= p.b * p.g {
        return;
    }
    let n = group_len();
    let mv = tree_stats(lid, grp * n, n);
    write_y(grp, grp * n, n, mv.x, 1.0 / sqrt(mv.y + p.eps), lid, WG);
    if lid == 0u {
        save_stats(grp, mv.x, mv.y);
    }
}

@compute @workgroup_size(WG)
fn forward_act(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let grp = group_index(wid, nwg);
    if grp >= p.b * p.g {
        return;
    }
    let n = group_len();
    let mv = tree_stats(lid, grp * n, n);
    write_y_act(grp, grp * n, n, mv.x, 1.0 / sqrt(mv.y + p.eps), lid, WG);
    if lid == 0u {
        save_stats(grp, mv.x, mv.y);
    }
}

@compute @workgroup_size(WG)
fn backward_x(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let grp = group_index(wid, nwg);
    if grp >= p.b * p.g {
        return;
    }
    let n = group_len();
    let base = grp * n;
    let m = workgroup_sum(lid, sum_back(grp, base, n, lid, WG)) / f32(n);
    write_gx(grp, base, n, m, lid, WG);
}

// Invocation index over a grid folded into 2-D by the host (grid_1d).
fn thread_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

@compute @workgroup_size(WG)
fn forward_serial(@builtin(global_invocation_id) gid: vec3<u32>,
                  @builtin(num_workgroups) nwg: vec3<u32>) {
    let grp = thread_index(gid, nwg);
    if grp >= p.b * p.g {
        return;
    }
    let n = group_len();
    let mv = serial_stats(grp * n, n);
    write_y(grp, grp * n, n, mv.x, 1.0 / sqrt(mv.y + p.eps), 0u, 1u);
    save_stats(grp, mv.x, mv.y);
}

@compute @workgroup_size(WG)
fn forward_serial_act(@builtin(global_invocation_id) gid: vec3<u32>,
                      @builtin(num_workgroups) nwg: vec3<u32>) {
    let grp = thread_index(gid, nwg);
    if grp >= p.b * p.g {
        return;
    }
    let n = group_len();
    let mv = serial_stats(grp * n, n);
    write_y_act(grp, grp * n, n, mv.x, 1.0 / sqrt(mv.y + p.eps), 0u, 1u);
    save_stats(grp, mv.x, mv.y);
}

@compute @workgroup_size(WG)
fn backward_x_serial(@builtin(global_invocation_id) gid: vec3<u32>,
                     @builtin(num_workgroups) nwg: vec3<u32>) {
    let grp = thread_index(gid, nwg);
    if grp >= p.b * p.g {
        return;
    }
    let n = group_len();
    let base = grp * n;
    write_gx(grp, base, n, sum_back(grp, base, n, 0u, 1u) / f32(n), 0u, 1u);
}

@compute @workgroup_size(WG)
fn backward_affine(@builtin(global_invocation_id) gid: vec3<u32>) {
    let ch = gid.x;
    if ch >= p.c {
        return;
    }
    let grp_c = ch / (p.c / p.g);
    var sg = 0.0;
    var sb = 0.0;
    for (var b = 0u; b < p.b; b++) {
        let grp = b * p.g + grp_c;
        let mean = stats_in[2u * grp];
        let rstd = stats_in[2u * grp + 1u];
        let row = (b * p.c + ch) * p.l;
        for (var l = 0u; l < p.l; l++) {
            let g = gy[row + l];
            sg += g * (x[row + l] - mean) * rstd;
            sb += g;
        }
    }
    if (p.flags & 2u) != 0u {
        sg += ggamma[ch];
        sb += gbeta[ch];
    }
    ggamma[ch] = sg;
    gbeta[ch] = sb;
}
