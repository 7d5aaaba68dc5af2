// The tile product shared by conv2d.wgsl and gemm.wgsl (prepended to both):
// a 256-thread workgroup computes a 64×64 output tile, each thread 4×4
// outputs (rows ty + 16i, columns tx + 16j, so neighbouring threads touch
// neighbouring outputs). The kernel stages 16-deep slices of its two
// operands in tile_a ([k][m]) and tile_b ([k][n]); T is f32, or f16 when
// the backend runs the products in half precision (the kernel cache defines
// it): sums over a slice are in T, the running totals in f32.

var<workgroup> tile_a: array<array<T, 64>, 16>;
var<workgroup> tile_b: array<array<T, 64>, 16>;

// Adds the staged slice's products to this thread's 4×4 totals.
fn accumulate_slice(lid: vec3<u32>, acc: ptr<function, array<f32, 16>>) {
    var part: array<T, 16>;
    for (var i = 0u; i < 16u; i++) {
        part[i] = T(0.0);
    }
    for (var kk = 0u; kk < 16u; kk++) {
        var a: array<T, 4>;
        var b: array<T, 4>;
        for (var i = 0u; i < 4u; i++) {
            a[i] = tile_a[kk][lid.y + 16u * i];
            b[i] = tile_b[kk][lid.x + 16u * i];
        }
        for (var i = 0u; i < 4u; i++) {
            for (var j = 0u; j < 4u; j++) {
                part[i * 4u + j] = fma(a[i], b[j], part[i * 4u + j]);
            }
        }
    }
    for (var i = 0u; i < 16u; i++) {
        (*acc)[i] += f32(part[i]);
    }
}
