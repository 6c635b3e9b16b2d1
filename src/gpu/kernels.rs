//! The kernel registry: every WGSL entry point, the family file it lives in (embedded with
//! `include_str!`, prefixed by `common.wgsl`, and the conv and GEMM families by
//! `conv_common.wgsl` too) and how many storage bindings it takes.

macro_rules! family_source {
    ($file:literal) => {
        concat!(
            include_str!("../../shaders/common.wgsl"),
            "\n",
            include_str!(concat!("../../shaders/", $file))
        )
    };
    // A family with a shared part of its own (conv2d and gemm: conv_common.wgsl).
    ($shared:literal, $file:literal) => {
        concat!(
            include_str!("../../shaders/common.wgsl"),
            "\n",
            include_str!(concat!("../../shaders/", $shared)),
            "\n",
            include_str!(concat!("../../shaders/", $file))
        )
    };
}

/// One `.wgsl` file in `shaders/`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    Roofline,
    Conv2d,
    Gemm,
    Se,
    Resample,
    Softmax,
    Preprocess,
    Warp,
    Splat,
    /// Needs SHADER_FLOAT32_ATOMIC.
    SplatAtomic,
    PlanSample,
    PlanMaps,
    PlanCost,
    PlanSelect,
    Flow,
}

impl Family {
    pub const ALL: [Family; 15] = [
        Family::Splat,
        Family::SplatAtomic,
        Family::PlanSample,
        Family::PlanMaps,
        Family::PlanCost,
        Family::PlanSelect,
        Family::Roofline,
        Family::Conv2d,
        Family::Gemm,
        Family::Se,
        Family::Resample,
        Family::Softmax,
        Family::Preprocess,
        Family::Warp,
        Family::Flow,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Family::Roofline => "roofline",
            Family::Conv2d => "conv2d",
            Family::Gemm => "gemm",
            Family::Se => "se",
            Family::Resample => "resample",
            Family::Softmax => "softmax",
            Family::Preprocess => "preprocess",
            Family::Warp => "warp",
            Family::Splat => "splat",
            Family::SplatAtomic => "splat_atomic",
            Family::PlanSample => "plan_sample",
            Family::PlanMaps => "plan_maps",
            Family::PlanCost => "plan_cost",
            Family::PlanSelect => "plan_select",
            Family::Flow => "flow",
        }
    }

    /// The WGSL source: `common.wgsl` followed by the family's file.
    pub fn source(self) -> &'static str {
        match self {
            Family::Roofline => family_source!("roofline.wgsl"),
            Family::Conv2d => family_source!("conv_common.wgsl", "conv2d.wgsl"),
            Family::Gemm => family_source!("conv_common.wgsl", "gemm.wgsl"),
            Family::Se => family_source!("se.wgsl"),
            Family::Resample => family_source!("resample.wgsl"),
            Family::Softmax => family_source!("softmax.wgsl"),
            Family::Preprocess => family_source!("preprocess.wgsl"),
            Family::Warp => family_source!("warp.wgsl"),
            Family::Splat => family_source!("splat.wgsl"),
            Family::SplatAtomic => family_source!("splat_atomic.wgsl"),
            Family::PlanSample => family_source!("plan_sample.wgsl"),
            Family::PlanMaps => family_source!("plan_maps.wgsl"),
            Family::PlanCost => family_source!("plan_cost.wgsl"),
            Family::PlanSelect => family_source!("plan_select.wgsl"),
            Family::Flow => family_source!("flow.wgsl"),
        }
    }
}

/// One compute entry point. Binding 0 is always the uniform params struct, bindings
/// 1..=`storage_bindings()` are read-write storage buffers in the order given here.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// out
    Fma,
    /// src, dst
    Copy,
    /// x, w, b, y, res
    Conv2d,
    /// x, w, b, y, res
    Conv2dDepthwise,
    /// x, w, b, y, res
    GemmReg,
    /// x, w, b, y, res
    GemmWg,
    /// x, w1, b1, w2, b2, s
    SeSqueeze,
    /// x, s, y
    SeScale,
    /// x, y
    SePool,
    /// x, y
    Upsample2x,
    /// x, y
    Downsample2x,
    /// x, y
    Softmax,
    /// img (packed RGBA8 u32), y
    Preprocess,
    /// x, y
    BevWarp,
    /// feat, offsets, entries, out
    SplatGather,
    /// feat, rig, acc, counts, flag
    SplatScatterFixed,
    /// acc, out
    SplatResolveFixed,
    /// buf
    SplatClear,
    /// feat, rig, out (f32 atomics)
    SplatScatterF32,
    /// feat, rig, out (zeroes the out view; f32 atomics family)
    SplatClearView,
    /// ctx, traj
    PlanSample,
    /// maps, packed, flags
    PlanMaps,
    /// packed, traj, ctx, costs, keys
    PlanCost,
    /// keys, costs, traj, flags, out
    PlanSelect,
    /// x (view), pyr
    FlowGrey,
    /// fine pyr level, coarse pyr level
    FlowDown,
    /// coarse flow (view), flow (view)
    FlowUpsample,
    /// pyr level, flow (view), products
    FlowProducts,
    /// products, row sums
    FlowBoxH,
    /// row sums, flow (view)
    FlowSolve,
}

impl Kernel {
    pub const ALL: [Kernel; 30] = [
        Kernel::SplatGather,
        Kernel::SplatScatterFixed,
        Kernel::SplatResolveFixed,
        Kernel::SplatClear,
        Kernel::SplatScatterF32,
        Kernel::SplatClearView,
        Kernel::PlanSample,
        Kernel::PlanMaps,
        Kernel::PlanCost,
        Kernel::PlanSelect,
        Kernel::Fma,
        Kernel::Copy,
        Kernel::Conv2d,
        Kernel::Conv2dDepthwise,
        Kernel::GemmReg,
        Kernel::GemmWg,
        Kernel::SeSqueeze,
        Kernel::SeScale,
        Kernel::SePool,
        Kernel::Upsample2x,
        Kernel::Downsample2x,
        Kernel::Softmax,
        Kernel::Preprocess,
        Kernel::BevWarp,
        Kernel::FlowGrey,
        Kernel::FlowDown,
        Kernel::FlowUpsample,
        Kernel::FlowProducts,
        Kernel::FlowBoxH,
        Kernel::FlowSolve,
    ];

    pub fn family(self) -> Family {
        match self {
            Kernel::Fma | Kernel::Copy => Family::Roofline,
            Kernel::Conv2d | Kernel::Conv2dDepthwise => Family::Conv2d,
            Kernel::GemmReg | Kernel::GemmWg => Family::Gemm,
            Kernel::SeSqueeze | Kernel::SeScale | Kernel::SePool => Family::Se,
            Kernel::Upsample2x | Kernel::Downsample2x => Family::Resample,
            Kernel::Softmax => Family::Softmax,
            Kernel::Preprocess => Family::Preprocess,
            Kernel::BevWarp => Family::Warp,
            Kernel::SplatGather
            | Kernel::SplatScatterFixed
            | Kernel::SplatResolveFixed
            | Kernel::SplatClear => Family::Splat,
            Kernel::SplatScatterF32 | Kernel::SplatClearView => Family::SplatAtomic,
            Kernel::PlanSample => Family::PlanSample,
            Kernel::PlanMaps => Family::PlanMaps,
            Kernel::PlanCost => Family::PlanCost,
            Kernel::PlanSelect => Family::PlanSelect,
            Kernel::FlowGrey
            | Kernel::FlowDown
            | Kernel::FlowUpsample
            | Kernel::FlowProducts
            | Kernel::FlowBoxH
            | Kernel::FlowSolve => Family::Flow,
        }
    }

    pub fn entry(self) -> &'static str {
        match self {
            Kernel::Fma => "fma_peak",
            Kernel::Copy => "copy",
            Kernel::Conv2d => "conv2d",
            Kernel::Conv2dDepthwise => "conv2d_dw",
            Kernel::GemmReg => "gemm_reg",
            Kernel::GemmWg => "gemm_wg",
            Kernel::SeSqueeze => "se_squeeze",
            Kernel::SeScale => "se_scale",
            Kernel::SePool => "se_pool",
            Kernel::Upsample2x => "upsample2x",
            Kernel::Downsample2x => "downsample2x",
            Kernel::Softmax => "softmax",
            Kernel::Preprocess => "preprocess",
            Kernel::BevWarp => "bev_warp",
            Kernel::SplatGather => "splat_gather",
            Kernel::SplatScatterFixed => "splat_scatter_fixed",
            Kernel::SplatResolveFixed => "splat_resolve_fixed",
            Kernel::SplatClear => "splat_clear",
            Kernel::SplatScatterF32 => "splat_scatter_f32",
            Kernel::SplatClearView => "splat_clear_view",
            Kernel::PlanSample => "plan_sample",
            Kernel::PlanMaps => "plan_maps",
            Kernel::PlanCost => "plan_cost",
            Kernel::PlanSelect => "plan_select",
            Kernel::FlowGrey => "flow_grey",
            Kernel::FlowDown => "flow_down",
            Kernel::FlowUpsample => "flow_upsample",
            Kernel::FlowProducts => "flow_products",
            Kernel::FlowBoxH => "flow_box_h",
            Kernel::FlowSolve => "flow_solve",
        }
    }

    pub fn storage_bindings(self) -> usize {
        match self {
            Kernel::Fma | Kernel::SplatClear => 1,
            Kernel::Copy
            | Kernel::Upsample2x
            | Kernel::Downsample2x
            | Kernel::Softmax
            | Kernel::Preprocess
            | Kernel::BevWarp
            | Kernel::SplatResolveFixed
            | Kernel::SePool
            | Kernel::PlanSample
            | Kernel::FlowGrey
            | Kernel::FlowDown
            | Kernel::FlowUpsample
            | Kernel::FlowBoxH
            | Kernel::FlowSolve => 2,
            Kernel::SeScale
            | Kernel::SplatScatterF32
            | Kernel::SplatClearView
            | Kernel::PlanMaps
            | Kernel::FlowProducts => 3,
            Kernel::SplatGather => 4,
            Kernel::Conv2d
            | Kernel::Conv2dDepthwise
            | Kernel::GemmReg
            | Kernel::GemmWg
            | Kernel::SplatScatterFixed
            | Kernel::PlanCost
            | Kernel::PlanSelect => 5,
            Kernel::SeSqueeze => 6,
        }
    }

    /// Name of the WGSL params struct bound at binding 0 (checked against the Rust struct).
    pub fn params_struct(self) -> &'static str {
        match self {
            Kernel::Fma | Kernel::Copy => "RooflineParams",
            Kernel::Conv2d | Kernel::Conv2dDepthwise | Kernel::GemmReg | Kernel::GemmWg => {
                "ConvParams"
            }
            Kernel::SeSqueeze | Kernel::SeScale | Kernel::SePool => "SeParams",
            Kernel::Upsample2x | Kernel::Downsample2x => "ResampleParams",
            Kernel::Softmax => "SoftmaxParams",
            Kernel::Preprocess => "PreprocessParams",
            Kernel::BevWarp => "WarpParams",
            Kernel::SplatGather
            | Kernel::SplatScatterFixed
            | Kernel::SplatResolveFixed
            | Kernel::SplatClear
            | Kernel::SplatScatterF32
            | Kernel::SplatClearView => "SplatParams",
            Kernel::PlanSample => "SampleParams",
            Kernel::PlanMaps => "MapsParams",
            Kernel::PlanCost => "CostParams",
            Kernel::PlanSelect => "SelectParams",
            Kernel::FlowGrey
            | Kernel::FlowDown
            | Kernel::FlowUpsample
            | Kernel::FlowProducts
            | Kernel::FlowBoxH
            | Kernel::FlowSolve => "FlowParams",
        }
    }
}
