// plan_cost_u32.wgsl: the storage loads of plan_cost.wgsl in 32-bit words (every adapter).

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
