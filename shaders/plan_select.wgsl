// plan_select.wgsl: deterministic top-(k+1) selection over the cost keys in one workgroup. One
// pass over the keys: each lane keeps its own best k_total (key, index) pairs sorted in a
// private list (ties to the lowest index: a lane meets its indices in increasing order); then
// round r takes the lexicographic minimum of the lanes' list heads (tree reduction in workgroup
// memory) and the lane holding it moves on, so the global ranking is the merge of the lanes'
// lists. Reading each key once matters on llvmpipe, where every storage load is a loop over
// the lanes (the earlier version rescanned all keys every round); a private array with a
// per-lane index is a gather there. Also counts valid and collision-free samples, sums the
// maps' non-finite counts, and gathers the winners' (and the safe stop's) costs and states
// into one small output for a single readback. CPU reference: `plan::select::select_cpu`.

struct SelectParams {
    n: u32,
    k_total: u32,
    n_flags: u32,
    pad0: u32,
    p_block: f32,
    pad1: f32,
    pad2: f32,
    pad3: f32,
}

// Workgroup size (override): 32 on software adapters (a workgroup runs on one thread there and
// every barrier switches between its SIMD groups: fewer groups, cheaper barriers), 256 on GPUs.
override SEL_WG: u32 = 256u;
const NONE: u32 = 0xffffffffu;
const COST_STRIDE: u32 = 12u;
// Output: [bad, n_valid, n_clear, n_selected], then k_total + 1 slots of SLOT floats:
// [index or -1, 12 cost values, 60 state values, 3 pad]; the last slot is sample 0 (safe stop).
const HEADER: u32 = 4u;
const SLOT: u32 = 76u;
const MAX_K: u32 = 16u;

@group(0) @binding(0) var<uniform> sel: SelectParams;
@group(0) @binding(1) var<storage, read_write> sl_keys: array<u32>;
@group(0) @binding(2) var<storage, read_write> sl_costs: array<f32>;
@group(0) @binding(3) var<storage, read_write> sl_traj: array<f32>;
@group(0) @binding(4) var<storage, read_write> sl_flags: array<f32>;
@group(0) @binding(5) var<storage, read_write> sl_out: array<f32>;

var<workgroup> wk: array<u32, 256>;
var<workgroup> wi: array<u32, 256>;
var<workgroup> picked: array<u32, 17>;
var<workgroup> n_valid: atomic<u32>;
var<workgroup> n_clear: atomic<u32>;
var<workgroup> n_bad: atomic<u32>;

fn before(ka: u32, ia: u32, kb: u32, ib: u32) -> bool {
    return ka < kb || (ka == kb && ia < ib);
}

@compute @workgroup_size(SEL_WG)
fn plan_select(@builtin(local_invocation_index) lid: u32) {
    if (lid == 0u) {
        atomicStore(&n_valid, 0u);
        atomicStore(&n_clear, 0u);
        atomicStore(&n_bad, 0u);
    }
    workgroupBarrier();
    var bad = 0u;
    for (var f = lid; f < sel.n_flags; f += SEL_WG) { bad = bad + u32(sl_flags[f]); }
    atomicAdd(&n_bad, bad);
    // This lane's best k_total samples by (key, index), sorted; NONE past its valid ones.
    var lk: array<u32, 16>;
    var li: array<u32, 16>;
    for (var s = 0u; s < MAX_K; s++) {
        lk[s] = NONE;
        li[s] = NONE;
    }
    let last = sel.k_total - 1u;
    var valid = 0u;
    var clear = 0u;
    for (var i = lid; i < sel.n; i += SEL_WG) {
        let key = sl_keys[i];
        if (key == NONE) { continue; }
        valid = valid + 1u;
        if (sl_costs[i * COST_STRIDE + 10u] < sel.p_block) { clear = clear + 1u; }
        // Insertion: i is above every index held, so an equal key goes after them (strict <).
        if (key < lk[last]) {
            var ck = key;
            var ci = i;
            for (var s = 0u; s < sel.k_total; s++) {
                if (ck < lk[s]) {
                    let tk = lk[s];
                    let ti = li[s];
                    lk[s] = ck;
                    li[s] = ci;
                    ck = tk;
                    ci = ti;
                }
            }
        }
    }
    atomicAdd(&n_valid, valid);
    atomicAdd(&n_clear, clear);
    var head = 0u;
    for (var r = 0u; r < sel.k_total; r++) {
        let h = min(head, MAX_K - 1u);
        let live = head < sel.k_total;
        wk[lid] = select(NONE, lk[h], live);
        wi[lid] = select(NONE, li[h], live);
        workgroupBarrier();
        for (var st = SEL_WG / 2u; st > 0u; st = st / 2u) {
            if (lid < st) {
                if (before(wk[lid + st], wi[lid + st], wk[lid], wi[lid])) {
                    wk[lid] = wk[lid + st];
                    wi[lid] = wi[lid + st];
                }
            }
            workgroupBarrier();
        }
        let bk = wk[0];
        let bi = wi[0];
        if (lid == 0u) { picked[r] = select(NONE, bi, bk != NONE); }
        // (key, index) pairs are unique: exactly the lane holding the winner moves on.
        if (live && bk != NONE && li[h] == bi) { head = head + 1u; }
        workgroupBarrier();
    }
    if (lid == 0u) { picked[sel.k_total] = 0u; }
    workgroupBarrier();
    if (lid == 0u) {
        var n_sel = 0u;
        for (var r = 0u; r < sel.k_total; r++) {
            if (picked[r] != NONE) { n_sel = n_sel + 1u; }
        }
        sl_out[0] = f32(atomicLoad(&n_bad));
        sl_out[1] = f32(atomicLoad(&n_valid));
        sl_out[2] = f32(atomicLoad(&n_clear));
        sl_out[3] = f32(n_sel);
    }
    let per = 73u;
    let total = (sel.k_total + 1u) * per;
    for (var j = lid; j < total; j += SEL_WG) {
        let s = j / per;
        let e = j - s * per;
        let idx = picked[s];
        var v = -1.0;
        if (idx != NONE) {
            if (e == 0u) {
                v = f32(idx);
            } else if (e < 13u) {
                v = sl_costs[idx * COST_STRIDE + e - 1u];
            } else {
                v = sl_traj[idx * 60u + e - 13u];
            }
        }
        sl_out[HEADER + s * SLOT + e] = v;
    }
}
