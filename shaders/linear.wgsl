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
    // bit 0: add into C instead of overwriting it; bit 1: add bias[z * bias_batch + col].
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
    // Element offsets of the first entry of a, b and c.
    a_off: u32,
    b_off: u32,
    c_off: u32,
}

override WGX: u32 = 8u;
override WGY: u32 = 8u;
const TM: u32 = 4u;
const TN: u32 = 4u;
const ACCUMULATE: u32 = 1u;
const BIAS: u32 = 2u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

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
}

// One TM x TN block of C per invocation; x runs over columns, y over rows, z over the batch.
@compute @workgroup_size(WGX, WGY)
fn gemm(@builtin(global_invocation_id) gid: vec3<u32>) {
    let z = gid.z;
    let r0 = gid.y * TM;
    let c0 = gid.x * TN;
    if r0 >= p.rows || c0 >= p.cols {
        return;
    }
    // Rows and columns past the edge are clamped for loading and skipped when storing.
    let last_r = p.rows - 1u;
    let last_c = p.cols - 1u;
    let ar = p.a_off + z * p.a_batch + vec4<u32>(
        min(r0, last_r), min(r0 + 1u, last_r), min(r0 + 2u, last_r), min(r0 + 3u, last_r)
    ) * p.a_row;
    let bc = p.b_off + z * p.b_batch + vec4<u32>(
        min(c0, last_c), min(c0 + 1u, last_c), min(c0 + 2u, last_c), min(c0 + 3u, last_c)
    ) * p.b_col;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var k = 0u; k < p.depth; k++) {
        let ak = ar + k * p.a_k;
        let bk = bc + k * p.b_k;
        let bv = vec4<f32>(b[bk.x], b[bk.y], b[bk.z], b[bk.w]);
        acc0 = fma(vec4<f32>(a[ak.x]), bv, acc0);
        acc1 = fma(vec4<f32>(a[ak.y]), bv, acc1);
        acc2 = fma(vec4<f32>(a[ak.z]), bv, acc2);
        acc3 = fma(vec4<f32>(a[ak.w]), bv, acc3);
    }
    var acc = array<vec4<f32>, 4>(acc0, acc1, acc2, acc3);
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
