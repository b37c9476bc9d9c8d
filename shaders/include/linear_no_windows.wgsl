// linear.wgsl's windows, never read with UNIFORM off (the `linear` module): no bindings, so
// the storage path runs on adapters whose uniform bindings are under 64 KiB.
var<private> au: array<vec4<f32>, 1>;
var<private> bu: array<vec4<f32>, 1>;
