// The U-Net block in one dispatch: Conv1d (stride 1, same length) -> GroupNorm -> Mish
// (-> + embedding over the length) (-> + residual) (-> copy into a wider tensor). Assembled
// after include/mish_parts.wgsl and conv1d.wgsl (src/gpu/shaders.rs): their Params (binding 0),
// bindings 1-8 and helpers.
//
// A workgroup owns one batch row and `gpw` whole groups of output channels; each invocation
// BR of those channels x 4 neighbouring positions (one such task per invocation: the host
// picks gpw so the tasks fit WG). Three phases:
//   1. the conv, summed by conv1d.wgsl's forward_sums (or its window twin) as forward_blocked
//      sums it and stored by the same store_blocked / put() (z = 0 + sum + bias), into dst
//      (the backward reads it);
//   2. per group, one invocation: the mean and biased variance of z read back from dst, in
//      group_norm.wgsl's serial order (shifted by the group's first value), saved to nstats;
//   3. the workgroup's outputs, WG apart: normalised, Mish and the epilogue, in
//      forward_serial_act's expressions.
// So the outputs equal conv1d's forward followed by group_norm's forward_serial_act bit for
// bit (kernels-test/conv_norm.rs), which is what lets the host pick either (conv_norm.rs).
// `forward_norm` reads x and w from storage; `forward_norm_uniform` through the 64 KiB
// uniform windows su / wu (conv1d.wgsl's uniform entries explain why), one dispatch per chunk
// of batch rows [b0, b0 + b) and whole groups of channels [c0, c1); `forward_norm_serial`
// (at the end) the same windows with one invocation per group and no barriers.

@group(0) @binding(9) var<storage, read> gamma: array<f32>;
@group(0) @binding(10) var<storage, read> beta: array<f32>;
@group(0) @binding(11) var<storage, read_write> ny: array<f32>;
@group(0) @binding(12) var<storage, read_write> nstats: array<f32>;
@group(0) @binding(13) var<storage, read_write> act: array<f32>;
@group(0) @binding(14) var<storage, read> emb: array<f32>;
@group(0) @binding(15) var<storage, read> res: array<f32>;
@group(0) @binding(16) var<storage, read_write> copy: array<f32>;

// groups per workgroup at most (the host keeps gpw <= WG too: one invocation per group's sums)
const MAX_GPW: u32 = 64u;
var<workgroup> group_stats: array<vec2<f32>, MAX_GPW>;

// One invocation's share: BR channels from ch0, positions l0 .. l0 + 3 of batch row `row` of
// the chunk, in a workgroup whose groups are g_first .. g_first + ngroups (channels up to
// ch_end). `live` is false for invocations past the tasks (they still reach the barriers).
struct Task {
    row: u32,
    ch0: u32,
    l0: u32,
    g_first: u32,
    ngroups: u32,
    ch_end: u32,
    live: bool,
}

fn task(wid: vec3<u32>, lid: u32) -> Task {
    let cpg = p.cy / p.g;
    var t: Task;
    t.row = wid.y;
    t.g_first = p.c0 / cpg + wid.x * p.gpw;
    t.ngroups = min(p.gpw, p.c1 / cpg - t.g_first);
    t.ch_end = (t.g_first + t.ngroups) * cpg;
    let nl = (p.ly + 3u) / 4u;
    let tasks = (t.ngroups * cpg + BR - 1u) / BR * nl;
    t.live = lid < tasks;
    let k = min(lid, tasks - 1u);
    t.ch0 = t.g_first * cpg + (k / nl) * BR;
    t.l0 = (k % nl) * 4u;
    return t;
}

// The (b, l) columns of positions l0 .. l0 + 3 of chunk row `row`, those past the row's end
// clamped to its last: computed again and stored again by the same invocation with the same
// value (the blocks' stores never accumulate), so no branch is needed.
fn row_columns(row: u32, l0: u32) -> vec4<u32> {
    return row * p.ly + min(vec4(l0) + vec4(0u, 1u, 2u, 3u), vec4(p.ly - 1u));
}

fn task_columns(t: Task) -> vec4<u32> {
    return row_columns(t.row, t.l0);
}

@compute @workgroup_size(WG)
fn forward_norm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let t = task(wid, lid);
    var acc = forward_sums(forward_taps(task_columns(t)), rows(t.ch0, p.cy, p.cx * KT));
    norm_block(t, lid, &acc);
}

// su = the chunk's x rows, wu = the weight rows of its channels c0..c1.
@compute @workgroup_size(WG)
fn forward_norm_uniform(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let t = task(wid, lid);
    let wrow = rows(t.ch0 - p.c0, p.c1 - p.c0, p.cx * KT);
    var acc = forward_sums_uniform(forward_taps(task_columns(t)), wrow);
    norm_block(t, lid, &acc);
}

// The conv's store, then phases 2 and 3, for an invocation holding its sums in acc. Only the
// store indexes acc (with constant indices once unrolled, as in the conv entries); phase 3
// reads z back, element by element like group_norm.wgsl, so acc never has to leave registers.
fn norm_block(t: Task, lid: u32, acc: ptr<function, array<vec4<f32>, MAX_BR>>) {
    // idle invocations store nothing (their clamped task repeats the last live one)
    store_blocked(acc, task_columns(t), p.b0 * p.ly, t.ch0, select(0u, t.ch_end, t.live), p.cy, p.ly);
    storageBarrier();
    let b = p.b0 + t.row;
    let cpg = p.cy / p.g;
    if lid < t.ngroups {
        group_stats[lid] = group_moments(b, t.g_first + lid);
    }
    workgroupBarrier();
    let ch_first = t.g_first * cpg;
    for (var e = lid; e < (t.ch_end - ch_first) * p.ly; e += WG) {
        let ch = ch_first + e / p.ly;
        norm_act_at(b, ch, e % p.ly, group_stats[ch / cpg - t.g_first]);
    }
}

// Phase 2 for group grp of batch row b: (mean, rstd) of its z in dst, summed as
// group_norm.wgsl's serial_stats sums them, also saved to nstats.
fn group_moments(b: u32, grp: u32) -> vec2<f32> {
    let n = (p.cy / p.g) * p.ly;
    let base = (b * p.cy + grp * (p.cy / p.g)) * p.ly;
    let shift = dst[base];
    var s = 0.0;
    for (var i = 0u; i < n; i++) {
        s += dst[base + i] - shift;
    }
    return moments_from_sum(b, grp, shift, s);
}

// The rest of phase 2 from the group's first value `shift` and the sum of z - shift: the
// squared deviations read back from dst, then (mean, rstd), saved to nstats.
fn moments_from_sum(b: u32, grp: u32, shift: f32, s: f32) -> vec2<f32> {
    let n = (p.cy / p.g) * p.ly;
    let base = (b * p.cy + grp * (p.cy / p.g)) * p.ly;
    let mean = shift + s / f32(n);
    var q = 0.0;
    for (var i = 0u; i < n; i++) {
        let d = dst[base + i] - mean;
        q += d * d;
    }
    let rstd = 1.0 / sqrt(q / f32(n) + p.eps);
    let at = 2u * (b * p.g + grp);
    nstats[at] = mean;
    nstats[at + 1u] = rstd;
    return vec2(mean, rstd);
}

// Phase 3 for output (b, ch, l) of a group with moments ms, in write_y_act's expressions.
fn norm_act_at(b: u32, ch: u32, l: u32, ms: vec2<f32>) {
    norm_act_one(b, ch, l, ms, vec3(gamma[ch], beta[ch], emb_of(b, ch)));
}

// norm_act_at for every position of channel ch, its gamma, beta and embedding read once: on
// lavapipe every storage access is a loop over the lanes, so these were 3 of an output's 8.
fn norm_act_channel(b: u32, ch: u32, ms: vec2<f32>) {
    let gbe = vec3(gamma[ch], beta[ch], emb_of(b, ch));
    for (var l = 0u; l < p.ly; l++) {
        norm_act_one(b, ch, l, ms, gbe);
    }
}

// The embedding added to channel ch of batch row b (flag 4), else 0 (not read).
fn emb_of(b: u32, ch: u32) -> f32 {
    var e = 0.0;
    if (p.nflags & 4u) != 0u {
        e = emb[(p.emb_row0 + b) * p.cy + ch];
    }
    return e;
}

// Output (b, ch, l) with the channel's (gamma, beta, emb_of) in gbe.
fn norm_act_one(b: u32, ch: u32, l: u32, ms: vec2<f32>, gbe: vec3<f32>) {
    let at = (b * p.cy + ch) * p.ly + l;
    let v = (dst[at] - ms.x) * ms.y * gbe.x + gbe.y;
    ny[at] = v;
    var a = v * mish_parts(v).x;
    if (p.nflags & 4u) != 0u {
        a += gbe.z;
    }
    if (p.nflags & 8u) != 0u {
        a += res[at];
    }
    act[at] = a;
    if (p.nflags & 16u) != 0u {
        copy[(b * p.copy_c + p.copy_off + ch) * p.ly + l] = a;
    }
}

// `FusedSerial` (for CPU adapters): one invocation per (batch row, group) of the chunk does
// the whole block for its group: the conv in blocks of BR channels x 4 positions (forward_
// blocked's sums through the windows, stored by store_blocked), then the group's moments and
// outputs from its own stores. No barriers: on lavapipe a barrier suspends and resumes every
// invocation of the workgroup, which costs more than this block's sums at small sizes.
@compute @workgroup_size(WG)
fn forward_norm_serial(@builtin(global_invocation_id) gid: vec3<u32>) {
    serial_block(gid.x, false);
}

// `FusedRows` (for CPU adapters): `FusedSerial` with conv1d.wgsl's row sums, BR channels of the
// group at a time over the whole row (4 LQ positions), so each weight gathered feeds the row.
@compute @workgroup_size(WG)
fn forward_norm_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    serial_block(gid.x, true);
}

// Invocation n's (batch row, group) block, its conv summed by row (`by_row`) or by 4 positions.
fn serial_block(n: u32, by_row: bool) {
    let cpg = p.cy / p.g;
    let ng = (p.c1 - p.c0) / cpg;
    if n >= p.b * ng {
        return;
    }
    let row = n / ng;
    let grp = p.c0 / cpg + n % ng;
    let end = (grp + 1u) * cpg;
    let b = p.b0 + row;
    var ms: vec2<f32>;
    if by_row {
        ms = row_group(row, grp, end);
    } else {
        for (var c = grp * cpg; c < end; c += BR) {
            let wrow = rows(c - p.c0, p.c1 - p.c0, p.cx * KT);
            for (var l0 = 0u; l0 < p.ly; l0 += 4u) {
                let cols = row_columns(row, l0);
                var acc = forward_sums_uniform(forward_taps(cols), wrow);
                store_blocked(&acc, cols, p.b0 * p.ly, c, end, p.cy, p.ly);
            }
        }
        ms = group_moments(b, grp);
    }
    for (var ch = grp * cpg; ch < end; ch++) {
        norm_act_channel(b, ch, ms);
    }
}

// The row path's conv of group grp (channels up to `end`) of chunk row `row`, stored as
// store_row stores it (put's 0 + sum + bias, the bias read once per channel), and the group's
// moments: the sum of z - shift taken from the registers in group_moments' order (channel by
// channel, position by position), so only the squared deviations read dst back.
fn row_group(row: u32, grp: u32, end: u32) -> vec2<f32> {
    let cpg = p.cy / p.g;
    let first = grp * cpg;
    let b = p.b0 + row;
    var shift = 0.0;
    var s = 0.0;
    for (var c = first; c < end; c += BR) {
        var acc = row_sums(row, rows(c - p.c0, p.c1 - p.c0, p.cx * KT));
        for (var u = 0u; u < BR; u++) {
            let ch = c + u;
            if ch < end {
                let add = bias_of(ch);
                let at = (b * p.cy + ch) * p.ly;
                for (var q = 0u; q < LQ; q++) {
                    for (var v = 0u; v < 4u; v++) {
                        let z = 0.0 + acc[q][u][v] + add;
                        dst[at + 4u * q + v] = z;
                        shift = select(shift, z, ch == first && q == 0u && v == 0u);
                        s += z - shift;
                    }
                }
            }
        }
    }
    return moments_from_sum(b, grp, shift, s);
}
