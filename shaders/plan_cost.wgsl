// plan_cost.wgsl: the planner's learned cost, one trajectory per invocation: the map term read
// bilinearly from the packed maps (plan_maps.wgsl) at FP_LONG x FP_LAT points over the
// heading-rotated ego box (step k against map k), the route, lane-change and comfort terms, and
// a feasibility check. Footprint counts are override constants so that the point loops unroll.
// CPU reference: `plan::cost::evaluate`; keep the arithmetic in the same order.

override FP_LONG: u32 = 3u;
override FP_LAT: u32 = 2u;

struct CostParams {
    n: u32,
    t_maps: u32,
    rows: u32,
    cols: u32,
    route_n: u32,
    pad_u0: u32,
    pad_u1: u32,
    pad_u2: u32,
    x_max: f32,
    y_max: f32,
    cell: f32,
    fp_len: f32,
    fp_wid: f32,
    fp_off: f32,
    route_s0: f32,
    route_ds: f32,
    goal_x: f32,
    goal_y: f32,
    lane_width: f32,
    d0: f32,
    w_veh: f32,
    w_ped: f32,
    w_nd: f32,
    w_route: f32,
    w_lane: f32,
    w_lon: f32,
    w_lat: f32,
    w_jerk: f32,
    w_curv: f32,
    thr_lon: f32,
    thr_lat: f32,
    thr_jerk: f32,
    thr_curv: f32,
    a0: f32,
    kappa_max: f32,
    a_min: f32,
    a_max: f32,
    v_max: f32,
    p_block: f32,
    ego_x: f32,
    ego_y: f32,
    pad0: f32,
    pad1: f32,
    pad2: f32,
}

const COST_STRIDE: u32 = 12u;
const KEY_INVALID: u32 = 0xffffffffu;

@group(0) @binding(0) var<uniform> cp: CostParams;
@group(0) @binding(1) var<storage, read_write> pc_packed: array<vec4<u32>>;
@group(0) @binding(2) var<storage, read_write> pc_traj: array<f32>;
// ctx: route points (x, y, heading, curvature) first, then the sampler's tables.
@group(0) @binding(3) var<storage, read_write> pc_route: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> pc_costs: array<f32>;
@group(0) @binding(5) var<storage, read_write> pc_keys: array<u32>;

fn non_finite(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7f800000u) == 0x7f800000u;
}

// (p_vehicle, p_pedestrian, 1 - p_drivable) of a packed pair: (left cell, right cell).
fn unpack_pair(q: vec4<u32>, t: f32) -> vec3<f32> {
    let l = vec3<f32>(unpack2x16unorm(q.x), unpack2x16unorm(q.y).x);
    let r = vec3<f32>(unpack2x16unorm(q.z), unpack2x16unorm(q.w).x);
    return mix(l, r, t);
}

// Bilinear read of packed map t at ego point (px, py), clamped to the edge cells outside the
// grid (no evidence there: neither a reward nor a penalty for leaving it). Clamping the cell
// coordinate to [0, n - 1] is the same as clamping each tap to the edge.
fn map_at(t: u32, px: f32, py: f32) -> vec3<f32> {
    let cc = clamp((cp.y_max - py) / cp.cell - 0.5, 0.0, f32(cp.cols - 1u));
    let rr = clamp((cp.x_max - px) / cp.cell - 0.5, 0.0, f32(cp.rows - 1u));
    let fc = floor(cc);
    let fr = floor(rr);
    let c0 = u32(fc);
    let r0 = u32(fr);
    let r1 = min(r0 + 1u, cp.rows - 1u);
    let base = t * cp.rows * cp.cols + c0;
    let top = unpack_pair(pc_packed[base + r0 * cp.cols], cc - fc);
    let bot = unpack_pair(pc_packed[base + r1 * cp.cols], cc - fc);
    return mix(top, bot, rr - fr);
}

// Arc length (.x) and signed lateral offset (.y) of (px, py) from the route: two Newton steps
// of the projection onto the 1 m polyline from the guess s.
fn route_project(px: f32, py: f32, s_in: f32) -> vec2<f32> {
    var s = s_in;
    var d = 0.0;
    let last = f32(cp.route_n - 2u);
    for (var it = 0u; it < 2u; it++) {
        let rs = (s - cp.route_s0) / cp.route_ds;
        let idx = u32(clamp(floor(rs), 0.0, last));
        let f = rs - f32(idx);
        let a = pc_route[idx];
        let b = pc_route[idx + 1u];
        let tx = (b.x - a.x) / cp.route_ds;
        let ty = (b.y - a.y) / cp.route_ds;
        let ex = px - (a.x + tx * f * cp.route_ds);
        let ey = py - (a.y + ty * f * cp.route_ds);
        s = s + ex * tx + ey * ty;
        d = tx * ey - ty * ex;
    }
    return vec2<f32>(s, d);
}

@compute @workgroup_size(64)
fn plan_cost(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= cp.n) { return; }
    let base = i * 60u;
    var acc = vec3<f32>(0.0);
    var pmax = 0.0;
    var f_lon = 0.0;
    var f_lat = 0.0;
    var f_jerk = 0.0;
    var f_curv = 0.0;
    var feasible = true;
    var a_prev = cp.a0;
    var s_guess = 0.0;
    var lane_prev = round(cp.d0 / cp.lane_width);
    var lanes = 0.0;
    let inv_pts = 1.0 / f32(FP_LONG * FP_LAT);
    var px_prev = cp.ego_x;
    var py_prev = cp.ego_y;
    for (var k = 0u; k < 10u; k++) {
        let b = base + 6u * k;
        let x = pc_traj[b];
        let y = pc_traj[b + 1u];
        let h = pc_traj[b + 2u];
        let kap = pc_traj[b + 3u];
        let v = pc_traj[b + 4u];
        let a = pc_traj[b + 5u];
        let ch = cos(h);
        let sh = sin(h);
        var m = vec3<f32>(0.0);
        for (var il = 0u; il < FP_LONG; il++) {
            let lx = cp.fp_off + ((f32(il) + 0.5) / f32(FP_LONG) - 0.5) * cp.fp_len;
            for (var iw = 0u; iw < FP_LAT; iw++) {
                let ly = ((f32(iw) + 0.5) / f32(FP_LAT) - 0.5) * cp.fp_wid;
                let v3 = map_at(k + 1u, x + ch * lx - sh * ly, y + sh * lx + ch * ly);
                m = m + v3;
                pmax = max(pmax, max(v3.x, v3.y));
            }
        }
        acc = acc + m * inv_pts;
        f_lon = f_lon + max(abs(a) - cp.thr_lon, 0.0);
        f_lat = f_lat + max(abs(v * v * kap) - cp.thr_lat, 0.0);
        f_jerk = f_jerk + max(abs(a - a_prev) * 2.0 - cp.thr_jerk, 0.0);
        f_curv = f_curv + max(abs(kap) - cp.thr_curv, 0.0);
        a_prev = a;
        // Guess: the last projection advanced by the chord to this state.
        let pr = route_project(x, y, s_guess + length(vec2<f32>(x - px_prev, y - py_prev)));
        px_prev = x;
        py_prev = y;
        s_guess = pr.x;
        let lane = round(pr.y / cp.lane_width);
        lanes = lanes + abs(lane - lane_prev);
        lane_prev = lane;
        let ok = abs(kap) <= cp.kappa_max * 1.02 + 1e-3 && a >= cp.a_min - 0.05
            && a <= cp.a_max + 0.05 && v >= 0.0 && v <= cp.v_max + 0.05
            && !non_finite(x) && !non_finite(y) && !non_finite(h);
        feasible = feasible && ok;
    }
    let bl = base + 54u;
    let ex = pc_traj[bl] - cp.goal_x;
    let ey = pc_traj[bl + 1u] - cp.goal_y;
    let t_veh = cp.w_veh * acc.x;
    let t_ped = cp.w_ped * acc.y;
    let t_nd = cp.w_nd * acc.z;
    let t_route = cp.w_route * sqrt(ex * ex + ey * ey);
    let t_lane = cp.w_lane * lanes;
    let t_lon = cp.w_lon * f_lon;
    let t_lat = cp.w_lat * f_lat;
    let t_jerk = cp.w_jerk * f_jerk;
    let t_curv = cp.w_curv * f_curv;
    let total = t_veh + t_ped + t_nd + t_route + t_lane + t_lon + t_lat + t_jerk + t_curv;
    let o = i * COST_STRIDE;
    pc_costs[o] = total;
    pc_costs[o + 1u] = t_veh;
    pc_costs[o + 2u] = t_ped;
    pc_costs[o + 3u] = t_nd;
    pc_costs[o + 4u] = t_route;
    pc_costs[o + 5u] = t_lane;
    pc_costs[o + 6u] = t_lon;
    pc_costs[o + 7u] = t_lat;
    pc_costs[o + 8u] = t_jerk;
    pc_costs[o + 9u] = t_curv;
    pc_costs[o + 10u] = pmax;
    pc_costs[o + 11u] = select(0.0, 1.0, feasible);
    // Order-preserving u32 of the total (negative floats flip all bits), so that the argmin is
    // an integer (key, index) minimum; infeasible or non-finite samples never win.
    let bits = bitcast<u32>(total);
    var key = select(bits | 0x80000000u, ~bits, (bits & 0x80000000u) != 0u);
    if (!feasible || non_finite(total)) { key = KEY_INVALID; }
    pc_keys[i] = key;
}
