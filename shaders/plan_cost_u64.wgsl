// plan_cost_u64.wgsl: the storage accesses of plan_cost.wgsl in 64-bit words, on adapters with
// SHADER_INT64. llvmpipe loops over the lanes once per component of a storage access, so a
// u64 component moves two words for the price of one: a packed entry is 3 loops instead of 6,
// a trajectory 30 instead of 60, a cost row 6 instead of 12. The same bits as
// plan_cost_u32.wgsl (little-endian halves).

@group(0) @binding(1) var<storage, read_write> pc_packed: array<u64>;
@group(0) @binding(2) var<storage, read_write> pc_traj: array<vec2<u64>>;

fn lo_hi(q: u64) -> vec2<u32> {
    return vec2<u32>(u32(q), u32(q >> 32u));
}

// Vec4 j of the trajectories [N, 10, 6] (15 per trajectory).
fn traj4(j: u32) -> vec4<f32> {
    let q = pc_traj[j];
    return bitcast<vec4<f32>>(vec4<u32>(lo_hi(q.x), lo_hi(q.y)));
}

// The six words of packed entry e.
fn map_words(e: u32) -> MapWords {
    let b = 3u * e;
    return MapWords(vec4<u32>(lo_hi(pc_packed[b]), lo_hi(pc_packed[b + 1u])),
        lo_hi(pc_packed[b + 2u]));
}

@group(0) @binding(4) var<storage, read_write> pc_costs: array<vec2<u64>>;

fn u64_of(a: f32, b: f32) -> u64 {
    return u64(bitcast<u32>(a)) | (u64(bitcast<u32>(b)) << 32u);
}

// Row i of the costs [N, 12].
fn store_costs(i: u32, a: vec4<f32>, b: vec4<f32>, c: vec4<f32>) {
    pc_costs[3u * i] = vec2<u64>(u64_of(a.x, a.y), u64_of(a.z, a.w));
    pc_costs[3u * i + 1u] = vec2<u64>(u64_of(b.x, b.y), u64_of(b.z, b.w));
    pc_costs[3u * i + 2u] = vec2<u64>(u64_of(c.x, c.y), u64_of(c.z, c.w));
}
