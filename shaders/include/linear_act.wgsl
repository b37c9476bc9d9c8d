// linear.wgsl's Mish epilogue output (the `*_act` modules): act = mish(C), laid out as C.
@group(0) @binding(9) var<storage, read_write> act: array<f32>;
