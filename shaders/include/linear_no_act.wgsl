// linear.wgsl without the Mish epilogue: a private stand-in, never written (the host sets the
// MISH flag only with the `*_act` modules), so a plain product binds no output it does not
// write (a shared filler bound read-write would order otherwise independent products on a GPU).
var<private> act: array<f32, 1>;
