// plan_cost_u32.wgsl: the storage accesses of plan_cost.wgsl in 32-bit words (every adapter).

@group(0) @binding(1) var<storage, read_write> pc_packed: array<u32>;
@group(0) @binding(2) var<storage, read_write> pc_traj: array<vec4<f32>>;

// Vec4 j of the trajectories [N, 10, 6] (15 per trajectory).
fn traj4(j: u32) -> vec4<f32> {
    return pc_traj[j];
}

// The six words of packed entry e.
fn map_words(e: u32) -> MapWords {
    let b = PACK_WORDS * e;
    return MapWords(vec4<u32>(pc_packed[b], pc_packed[b + 1u], pc_packed[b + 2u],
        pc_packed[b + 3u]), vec2<u32>(pc_packed[b + 4u], pc_packed[b + 5u]));
}

@group(0) @binding(4) var<storage, read_write> pc_costs: array<vec4<f32>>;

// Row i of the costs [N, 12].
fn store_costs(i: u32, a: vec4<f32>, b: vec4<f32>, c: vec4<f32>) {
    pc_costs[3u * i] = a;
    pc_costs[3u * i + 1u] = b;
    pc_costs[3u * i + 2u] = c;
}
