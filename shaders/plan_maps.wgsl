// plan_maps.wgsl: packs the eleven maps [11, H, W, 8] (pairs (p_class, p_not) for drivable,
// lane divider, vehicle, pedestrian) for the cost kernel and counts NaN/Inf values (all eight
// channels). Cell (r, c) becomes a vec4<u32> holding the 16-bit unorm (p_vehicle, p_pedestrian)
// and (1 - p_drivable, 0) of itself and of its right neighbour (clamped at the edge), so that
// one bilinear read is two 16-byte loads instead of four: gathers dominate on llvmpipe. Each
// invocation handles MAPS_PER cells strided by the invocation count (neighbouring lanes read
// neighbouring cells) and writes its own count: no barriers or atomics, which are costly on
// llvmpipe. CPU reference: `plan::cost::HostMaps::{sample, non_finite}`.

struct MapsParams {
    n_cells: u32,
    n_inv: u32,
    cols: u32,
    pad0: u32,
}

const MAPS_PER: u32 = 8u;
// Row length of the grid: a constant so that the column index is not a runtime modulo.
override MAP_COLS: u32 = 128u;

@group(0) @binding(0) var<uniform> mp: MapsParams;
@group(0) @binding(1) var<storage, read_write> mp_raw: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> mp_packed: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read_write> mp_bad: array<f32>;

fn bad4(v: vec4<f32>) -> u32 {
    let e = vec4<u32>(0x7f800000u);
    let m = (bitcast<vec4<u32>>(v) & e) == e;
    return dot(select(vec4<u32>(0u), vec4<u32>(1u), m), vec4<u32>(1u));
}

@compute @workgroup_size(64)
fn plan_maps(@builtin(global_invocation_id) gid: vec3<u32>) {
    let g = gid.x;
    if (g >= mp.n_inv) { return; }
    var bad = 0u;
    for (var j = 0u; j < MAPS_PER; j++) {
        let i = g + j * mp.n_inv;
        if (i < mp.n_cells) {
            let a = mp_raw[2u * i];
            let b = mp_raw[2u * i + 1u];
            bad = bad + bad4(a) + bad4(b);
            // Right neighbour: the same cell in the last column (clamp to edge).
            let q = i % MAP_COLS;
            let ir = select(i + 1u, i, q + 1u == MAP_COLS);
            let ar = mp_raw[2u * ir];
            let br = mp_raw[2u * ir + 1u];
            mp_packed[i] = vec4<u32>(
                pack2x16unorm(vec2<f32>(b.x, b.z)), pack2x16unorm(vec2<f32>(1.0 - a.x, 0.0)),
                pack2x16unorm(vec2<f32>(br.x, br.z)), pack2x16unorm(vec2<f32>(1.0 - ar.x, 0.0)));
        }
    }
    mp_bad[g] = f32(bad);
}
