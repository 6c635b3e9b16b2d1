// map_pack.wgsl: the planner's packed maps, shared by their two producers (softmax_maps in
// softmax.wgsl, fused into the network's last softmax; plan_maps in plan_maps.wgsl, for maps
// from anywhere else) and their reader (plan_cost.wgsl). CPU reference: `ops::map_pack`.
//
// Entry e = (t * MAP_ROWS + r) * MAP_COLS + c is PACK_WORDS = 6 u32, everything one bilinear
// read at cell (r, c) of map t needs, so a read is one contiguous 24-byte load (on llvmpipe
// each 32-bit component of a storage access is a scalar loop over the lanes: the words a read
// loads are what it costs; 8 in the previous layout, 6 here, 3 as u64):
//   words 0..3: pack2x16unorm(p_vehicle, p_pedestrian) of cells (r, c), (r, c+1), (r+1, c),
//               (r+1, c+1);
//   words 4, 5: pack2x16unorm(1 - p_drivable) of (r, c) and (r, c+1); of (r+1, c), (r+1, c+1).
// A tap past the last row or column is 0: the cost kernel clamps the cell coordinate to
// [0, n - 1], so a read there gives such a tap weight exactly 0.
//
// Each word is written by the one cell it describes (a scatter: no atomics, no neighbour
// recomputation), except the right neighbour's 1 - p_drivable in word 4, which the producer
// has at hand (it handles a run of PACK_RUN cells along a row). A cell's tap goes to slot 0 of
// its own entry, slot 1 of the entry to its left, 2 of the one above, 3 of the one above-left;
// at the first column / row those indices wrap to the last column / row, exactly the words
// that hold taps past the edge, and the cell writes 0 there: every word is written once per
// frame with a defined value.

const PACK_WORDS: u32 = 6u;
// Grid size as override constants: division by a constant is a multiply and a shift, by a
// uniform value a per-lane loop on llvmpipe.
override MAP_ROWS: u32 = 128u;
override MAP_COLS: u32 = 128u;
// Cells per run along a row (divides MAP_COLS) and runs per invocation: one non-finite count
// per invocation keeps the count tensor small (plan_select sums it in one workgroup).
override PACK_RUN: u32 = 4u;
const RUNS_PER: u32 = 8u;

// NaN becomes 0 before packing (pack2x16unorm of NaN is implementation-defined); such maps
// make the planner return the safe stop anyway (their non-finite count is not 0).
fn pack_in(x: f32) -> f32 {
    return select(x, 0.0, (bitcast<u32>(x) & 0x7fffffffu) > 0x7f800000u);
}

// The positive weights the producer's map loss gave drivable, vehicle and pedestrian
// (`ops::map_pack::Calibration`): p / (p + w (1 - p)) undoes the odds scaling, so the planner
// scores probabilities; w = 1 reads p as it is (the select keeps that exact).
override POS_W_DRIVABLE: f32 = 1.0;
override POS_W_VEHICLE: f32 = 1.0;
override POS_W_PEDESTRIAN: f32 = 1.0;

fn calib(p: f32, w: f32) -> f32 {
    return select(p / (p + w * (1.0 - p)), p, w == 1.0);
}

// 1 - p_drivable as the planner reads it.
fn read_nd(p_drivable: f32) -> f32 {
    return 1.0 - calib(p_drivable, POS_W_DRIVABLE);
}

fn pack_vp(veh: f32, ped: f32) -> u32 {
    return pack2x16unorm(vec2<f32>(
        pack_in(calib(veh, POS_W_VEHICLE)), pack_in(calib(ped, POS_W_PEDESTRIAN))));
}

fn pack_nd(nd: f32, nd_right: f32) -> u32 {
    return pack2x16unorm(vec2<f32>(pack_in(nd), pack_in(nd_right)));
}

// Non-finite components of v (exponent all ones).
fn bad4(v: vec4<f32>) -> u32 {
    let e = vec4<u32>(0x7f800000u);
    let m = (bitcast<vec4<u32>>(v) & e) == e;
    return dot(select(vec4<u32>(0u), vec4<u32>(1u), m), vec4<u32>(1u));
}

// Where cell `cell` (= (t * MAP_ROWS + r) * MAP_COLS + c) writes: word indices of its slots
// 0..3 (its tap) and 4, 5 (its nd pair), and whether the left / upper targets wrapped.
struct PackDst {
    w0: u32,
    w1: u32,
    w2: u32,
    w3: u32,
    w4: u32,
    w5: u32,
    first_col: bool,
    first_row: bool,
}

fn pack_dst(cell: u32) -> PackDst {
    let c = cell % MAP_COLS;
    let tr = cell / MAP_COLS;
    let r = tr % MAP_ROWS;
    let t0 = tr - r;
    let cl = select(c - 1u, MAP_COLS - 1u, c == 0u);
    let ru = select(r - 1u, MAP_ROWS - 1u, r == 0u);
    let e_l = (t0 + r) * MAP_COLS + cl;
    let e_u = (t0 + ru) * MAP_COLS + c;
    let e_ul = (t0 + ru) * MAP_COLS + cl;
    return PackDst(
        PACK_WORDS * cell, PACK_WORDS * e_l + 1u, PACK_WORDS * e_u + 2u, PACK_WORDS * e_ul + 3u,
        PACK_WORDS * cell + 4u, PACK_WORDS * e_u + 5u, c == 0u, r == 0u);
}
