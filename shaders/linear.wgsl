// Batched strided matrix products for linear layers: C[z] (+)= A[z] B[z] (+ bias[z]) and the
// column sums that give bias gradients. The strides let one kernel serve y = x W^T + b, dx = dy W
// and dW = dy^T x without transposing anything; a batch stride of 0 shares an operand across
// the batch (one input fed to every ensemble member).
//
// Each invocation keeps a TM x TN block of C in registers and walks the shared dimension in
// order, so every output is a fixed-order sum (no atomics) and runs repeat bit for bit. The
// workgroup shape is an override: small on a CPU adapter, larger on a real GPU.

struct Params {
    rows: u32,
    cols: u32,
    depth: u32,
    // bit 0: add into C instead of overwriting it; bit 1: add bias[z * bias_batch + col];
    // bit 2: also write mish(C) into act (same layout), as mish.wgsl would from C.
    flags: u32,
    a_batch: u32,
    a_row: u32,
    a_k: u32,
    bias_batch: u32,
    b_batch: u32,
    b_k: u32,
    b_col: u32,
    c_batch: u32,
    c_row: u32,
    // Element offsets of the first entry of a, b and c (in UNIFORM mode a's and b's count from
    // their windows' first elements).
    a_off: u32,
    b_off: u32,
    c_off: u32,
    // UNIFORM mode: the first batch entry of this dispatch (the bias and c index by it).
    z0: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

override WGX: u32 = 8u;
override WGY: u32 = 8u;
const TM: u32 = 4u;
const TN: u32 = 4u;
const ACCUMULATE: u32 = 1u;
const BIAS: u32 = 2u;
const MISH: u32 = 4u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;
// The same buffers as a and b, read four elements at a time by gemm_kdot and gemm_bvec.
@group(0) @binding(5) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> b4: array<vec4<f32>>;
// The MISH epilogue's output `act` is declared ahead of this file too: a storage binding 9 in
// the `linear_act` and `linear_uniform_act` modules (shaders/include/linear_act.wgsl), a private
// stand-in in the others (linear_no_act.wgsl).

// Whether every entry reads A and B through the 64 KiB uniform windows au and bu instead of
// storage: on lavapipe a storage load runs lane by lane and a uniform one as a vector gather
// (docs/kernels.md, "Uniform windows"). An override, so the other path compiles away and each
// entry sums in the same order either way. au and bu are declared ahead of this file: uniform
// bindings 7 and 8 in the `linear_uniform` module (shaders/include/linear_windows.wgsl, the
// host cuts a product into dispatches whose operands fit them), private stand-ins of one vec4
// in `linear` (shaders/include/linear_no_windows.wgsl), which so binds nothing more than storage.
override UNIFORM: bool = false;

fn a_at(i: u32) -> f32 {
    if UNIFORM {
        return au[i >> 2u][i & 3u];
    }
    return a[i];
}

fn b_at(i: u32) -> f32 {
    if UNIFORM {
        return bu[i >> 2u][i & 3u];
    }
    return b[i];
}

fn a_vec(i: u32) -> vec4<f32> {
    if UNIFORM {
        return au[i];
    }
    return a4[i];
}

fn b_vec(i: u32) -> vec4<f32> {
    if UNIFORM {
        return bu[i];
    }
    return b4[i];
}

fn store(z: u32, r: u32, col: u32, v: f32) {
    var out = v;
    if (p.flags & BIAS) != 0u {
        out += bias[z * p.bias_batch + col];
    }
    let i = p.c_off + z * p.c_batch + r * p.c_row + col;
    if (p.flags & ACCUMULATE) != 0u {
        out += c[i];
    }
    c[i] = out;
    if (p.flags & MISH) != 0u {
        act[i] = out * mish_parts(out).x;
    }
}

// Indices start + 0..3 clamped to count - 1: rows and columns past the edge are loaded again
// from the last valid one (no branches in the inner loop) and skipped when storing.
fn clamped(start: u32, count: u32) -> vec4<u32> {
    return min(vec4<u32>(start) + vec4<u32>(0u, 1u, 2u, 3u), vec4<u32>(count - 1u));
}

// acc[i] += av[i] * bv: one step of the shared dimension as a rank-1 update of the block.
fn rank1(acc: ptr<function, array<vec4<f32>, 4>>, av: vec4<f32>, bv: vec4<f32>) {
    (*acc)[0] = fma(vec4<f32>(av.x), bv, (*acc)[0]);
    (*acc)[1] = fma(vec4<f32>(av.y), bv, (*acc)[1]);
    (*acc)[2] = fma(vec4<f32>(av.z), bv, (*acc)[2]);
    (*acc)[3] = fma(vec4<f32>(av.w), bv, (*acc)[3]);
}

// Writes the part of the block at (r0, c0) that lies inside C.
fn store_block(z: u32, r0: u32, c0: u32, block: array<vec4<f32>, 4>) {
    var acc = block;
    for (var i = 0u; i < TM; i++) {
        let r = r0 + i;
        if r >= p.rows {
            break;
        }
        for (var j = 0u; j < TN; j++) {
            let col = c0 + j;
            if col >= p.cols {
                break;
            }
            store(z, r, col, acc[i][j]);
        }
    }
}

// Every entry point keeps one TM x TN block of C per invocation: x runs over column blocks,
// y over row blocks, z over the batch.
fn outside(gid: vec3<u32>) -> bool {
    return gid.y * TM >= p.rows || gid.x * TN >= p.cols;
}

// Element index of k = 0 in each of the block's (clamped) rows of A and columns of B.
fn a_rows(gid: vec3<u32>) -> vec4<u32> {
    return p.a_off + gid.z * p.a_batch + clamped(gid.y * TM, p.rows) * p.a_row;
}

fn b_cols(gid: vec3<u32>) -> vec4<u32> {
    return p.b_off + gid.z * p.b_batch + clamped(gid.x * TN, p.cols) * p.b_col;
}

// Scalar loads through any strides.
@compute @workgroup_size(WGX, WGY)
fn gemm(@builtin(global_invocation_id) gid: vec3<u32>) {
    if outside(gid) {
        return;
    }
    let ar = a_rows(gid);
    let bc = b_cols(gid);
    var acc = array<vec4<f32>, 4>();
    for (var k = 0u; k < p.depth; k++) {
        let ak = ar + k * p.a_k;
        let bk = bc + k * p.b_k;
        let av = vec4<f32>(a_at(ak.x), a_at(ak.y), a_at(ak.z), a_at(ak.w));
        rank1(&acc, av, vec4<f32>(b_at(bk.x), b_at(bk.y), b_at(bk.z), b_at(bk.w)));
    }
    store_block(gid.z + p.z0, gid.y * TM, gid.x * TN, acc);
}

// Both operands contiguous along the shared dimension (y = x W^T): a_k and b_k are 1, and
// depth, offsets and the other strides are multiples of 4 (the host checks), so each step of
// four loads four vec4s of A rows and four of B columns and takes 16 dot products.
@compute @workgroup_size(WGX, WGY)
fn gemm_kdot(@builtin(global_invocation_id) gid: vec3<u32>) {
    if outside(gid) {
        return;
    }
    let ar = a_rows(gid) / 4u;
    let bc = b_cols(gid) / 4u;
    var acc = array<vec4<f32>, 4>();
    for (var k = 0u; k < p.depth / 4u; k++) {
        let b0 = b_vec(bc.x + k);
        let b1 = b_vec(bc.y + k);
        let b2 = b_vec(bc.z + k);
        let b3 = b_vec(bc.w + k);
        for (var i = 0u; i < TM; i++) {
            let av = a_vec(ar[i] + k);
            acc[i] += vec4<f32>(dot(av, b0), dot(av, b1), dot(av, b2), dot(av, b3));
        }
    }
    store_block(gid.z + p.z0, gid.y * TM, gid.x * TN, acc);
}

// B contiguous along its columns (dx = dy W, dW = dy^T x): b_col is 1 and cols, B's offset
// and other strides are multiples of 4 (the host checks), so each step loads one vec4 of B.
@compute @workgroup_size(WGX, WGY)
fn gemm_bvec(@builtin(global_invocation_id) gid: vec3<u32>) {
    if outside(gid) {
        return;
    }
    let ar = a_rows(gid);
    // cols is a multiple of 4, so the block's four columns are one aligned vec4.
    let bc = b_cols(gid).x / 4u;
    let bk = p.b_k / 4u;
    var acc = array<vec4<f32>, 4>();
    for (var k = 0u; k < p.depth; k++) {
        let ak = ar + k * p.a_k;
        rank1(&acc, vec4<f32>(a_at(ak.x), a_at(ak.y), a_at(ak.z), a_at(ak.w)), b_vec(bc + k * bk));
    }
    store_block(gid.z + p.z0, gid.y * TM, gid.x * TN, acc);
}

// Also A contiguous along its rows (dW = dy^T x): a_row is 1 and rows, A's offset and other
// strides are multiples of 4, so each step is two vec4 loads and a rank-1 update.
@compute @workgroup_size(WGX, WGY)
fn gemm_outer(@builtin(global_invocation_id) gid: vec3<u32>) {
    if outside(gid) {
        return;
    }
    let ar = a_rows(gid).x / 4u;
    let bc = b_cols(gid).x / 4u;
    let ak = p.a_k / 4u;
    let bk = p.b_k / 4u;
    var acc = array<vec4<f32>, 4>();
    for (var k = 0u; k < p.depth; k++) {
        rank1(&acc, a_vec(ar + k * ak), b_vec(bc + k * bk));
    }
    store_block(gid.z + p.z0, gid.y * TM, gid.x * TN, acc);
}

// A contiguous along the shared dimension and B along its columns (dx = dy W): a_k and b_col
// are 1, depth, cols and the other strides multiples of 4. Four steps at a time: a vec4 of each
// A row and four vec4 rows of B.
@compute @workgroup_size(WGX, WGY)
fn gemm_kvec(@builtin(global_invocation_id) gid: vec3<u32>) {
    if outside(gid) {
        return;
    }
    let ar = a_rows(gid) / 4u;
    let bc = b_cols(gid).x / 4u;
    let bk = p.b_k / 4u;
    var acc = array<vec4<f32>, 4>();
    for (var k = 0u; k < p.depth / 4u; k++) {
        let b0 = b_vec(bc + (4u * k) * bk);
        let b1 = b_vec(bc + (4u * k + 1u) * bk);
        let b2 = b_vec(bc + (4u * k + 2u) * bk);
        let b3 = b_vec(bc + (4u * k + 3u) * bk);
        for (var i = 0u; i < TM; i++) {
            let av = a_vec(ar[i] + k);
            acc[i] = fma(vec4<f32>(av.x), b0, acc[i]);
            acc[i] = fma(vec4<f32>(av.y), b1, acc[i]);
            acc[i] = fma(vec4<f32>(av.z), b2, acc[i]);
            acc[i] = fma(vec4<f32>(av.w), b3, acc[i]);
        }
    }
    store_block(gid.z + p.z0, gid.y * TM, gid.x * TN, acc);
}

// c[z, col] (+)= sum over r of a[z * a_batch + r * a_row + col], rows in order: bias gradients.
@compute @workgroup_size(64)
fn colsum(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = gid.x;
    let z = gid.y;
    if col >= p.cols {
        return;
    }
    var s = 0.0;
    for (var r = 0u; r < p.rows; r++) {
        s += a[p.a_off + z * p.a_batch + r * p.a_row + col];
    }
    let i = p.c_off + z * p.c_batch + col;
    if (p.flags & ACCUMULATE) != 0u {
        s += c[i];
    }
    c[i] = s;
}
