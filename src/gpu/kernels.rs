//! The kernel registry, declared once: [`family_table!`] lists every `.wgsl` family (file and
//! shared prefix) and [`kernel_table!`] every entry point (family, WGSL entry name, params
//! struct, storage bindings in order). Enums, `ALL`, names, sources and binding counts are
//! derived from the two tables; `params::check_bindings` holds each entry against what naga
//! reports. Adding a kernel = one `kernel_table!` row + its shader + its op module.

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

/// Declares the `Family` enum with its name and embedded source.
macro_rules! family_table {
    ($($(#[$m:meta])* $f:ident => $name:literal, [$($src:literal),+];)*) => {
        /// One `.wgsl` file in `shaders/`.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum Family {
            $($(#[$m])* $f,)*
        }

        impl Family {
            pub const ALL: &'static [Family] = &[$(Family::$f),*];

            pub fn name(self) -> &'static str {
                match self {
                    $(Family::$f => $name,)*
                }
            }

            /// The WGSL source: `common.wgsl`, the family's shared prefix if any, its file.
            pub fn source(self) -> &'static str {
                match self {
                    $(Family::$f => family_source!($($src),+),)*
                }
            }
        }
    };
}

family_table! {
    Splat => "splat", ["splat.wgsl"];
    /// Needs SHADER_FLOAT32_ATOMIC.
    SplatAtomic => "splat_atomic", ["splat_atomic.wgsl"];
    PlanSample => "plan_sample", ["plan_sample.wgsl"];
    PlanMaps => "plan_maps", ["plan_maps.wgsl"];
    PlanCost => "plan_cost", ["plan_cost.wgsl"];
    PlanSelect => "plan_select", ["plan_select.wgsl"];
    Roofline => "roofline", ["roofline.wgsl"];
    Conv2d => "conv2d", ["conv_common.wgsl", "conv2d.wgsl"];
    Gemm => "gemm", ["conv_common.wgsl", "gemm.wgsl"];
    Se => "se", ["se.wgsl"];
    Resample => "resample", ["resample.wgsl"];
    Softmax => "softmax", ["softmax.wgsl"];
    Preprocess => "preprocess", ["preprocess.wgsl"];
    Warp => "warp", ["warp.wgsl"];
    Flow => "flow", ["flow.wgsl"];
}

/// Declares the `Kernel` enum: per entry point its family, WGSL entry name, params struct (the
/// binding-0 uniform) and the WGSL names of its read-write storage bindings 1..=n in order.
macro_rules! kernel_table {
    ($($k:ident => $fam:ident, $entry:literal, $params:literal, [$($b:literal),* $(,)?];)*) => {
        /// One compute entry point. Binding 0 is always the uniform params struct, bindings
        /// 1..=`storage_bindings()` are read-write storage buffers (`bindings()` names them).
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum Kernel {
            $($k,)*
        }

        impl Kernel {
            pub const ALL: &'static [Kernel] = &[$(Kernel::$k),*];

            pub fn family(self) -> Family {
                match self {
                    $(Kernel::$k => Family::$fam,)*
                }
            }

            pub fn entry(self) -> &'static str {
                match self {
                    $(Kernel::$k => $entry,)*
                }
            }

            /// Name of the WGSL params struct bound at binding 0 (checked against the Rust struct).
            pub fn params_struct(self) -> &'static str {
                match self {
                    $(Kernel::$k => $params,)*
                }
            }

            /// WGSL names of the storage bindings 1..=n, in binding order.
            pub fn bindings(self) -> &'static [&'static str] {
                match self {
                    $(Kernel::$k => &[$($b),*],)*
                }
            }

            pub fn storage_bindings(self) -> usize {
                self.bindings().len()
            }
        }
    };
}

kernel_table! {
    SplatGather => Splat, "splat_gather", "SplatParams", ["g_feat", "g_offsets", "g_entries", "g_out"];
    SplatScatterFixed => Splat, "splat_scatter_fixed", "SplatParams", ["s_feat", "s_rig", "s_acc", "s_counts", "s_flag"];
    SplatResolveFixed => Splat, "splat_resolve_fixed", "SplatParams", ["r_acc", "r_out"];
    SplatClear => Splat, "splat_clear", "SplatParams", ["z_buf"];
    SplatScatterF32 => SplatAtomic, "splat_scatter_f32", "SplatParams", ["a_feat", "a_rig", "a_out"];
    SplatClearView => SplatAtomic, "splat_clear_view", "SplatParams", ["a_feat", "a_rig", "a_out"];
    PlanSample => PlanSample, "plan_sample", "SampleParams", ["ps_ctx", "ps_traj"];
    PlanMaps => PlanMaps, "plan_maps", "MapsParams", ["mp_raw", "mp_packed", "mp_bad"];
    PlanCost => PlanCost, "plan_cost", "CostParams", ["pc_packed", "pc_traj", "pc_route", "pc_costs", "pc_keys"];
    PlanSelect => PlanSelect, "plan_select", "SelectParams", ["sl_keys", "sl_costs", "sl_traj", "sl_flags", "sl_out"];
    Fma => Roofline, "fma_peak", "RooflineParams", ["buf_a"];
    Copy => Roofline, "copy", "RooflineParams", ["buf_a", "buf_b"];
    Conv2d => Conv2d, "conv2d", "ConvParams", ["x", "wt", "bias", "y", "res"];
    Conv2dDepthwise => Conv2d, "conv2d_dw", "ConvParams", ["x", "wt", "bias", "y", "res"];
    GemmReg => Gemm, "gemm_reg", "ConvParams", ["x", "wt", "bias", "y", "res"];
    GemmWg => Gemm, "gemm_wg", "ConvParams", ["x", "wt", "bias", "y", "res"];
    SeSqueeze => Se, "se_squeeze", "SeParams", ["se_x", "se_w1", "se_b1", "se_w2", "se_b2", "se_s"];
    SeScale => Se, "se_scale", "SeParams", ["se_x", "se_w1", "se_b1"];
    SePool => Se, "se_pool", "SeParams", ["se_x", "se_w1"];
    Upsample2x => Resample, "upsample2x", "ResampleParams", ["rs_x", "rs_y"];
    Downsample2x => Resample, "downsample2x", "ResampleParams", ["rs_x", "rs_y"];
    Softmax => Softmax, "softmax", "SoftmaxParams", ["sm_x", "sm_y"];
    Preprocess => Preprocess, "preprocess", "PreprocessParams", ["pp_img", "pp_y"];
    BevWarp => Warp, "bev_warp", "WarpParams", ["wp_x", "wp_y"];
    FlowGrey => Flow, "flow_grey", "FlowParams", ["fg_x", "fg_y"];
    FlowDown => Flow, "flow_down", "FlowParams", ["fd_x", "fd_y"];
    FlowUpsample => Flow, "flow_upsample", "FlowParams", ["fu_c", "fu_f"];
    FlowProducts => Flow, "flow_products", "FlowParams", ["fpr_i", "fpr_f", "fpr_p"];
    FlowBoxH => Flow, "flow_box_h", "FlowParams", ["fb_p", "fb_s"];
    FlowSolve => Flow, "flow_solve", "FlowParams", ["fs_s", "fs_f"];
}
