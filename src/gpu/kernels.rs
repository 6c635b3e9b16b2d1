//! The kernel registry, declared once: `family_table!` lists every `.wgsl` family (the helper
//! files it includes, then its own file) and `kernel_table!` every entry point (family, WGSL
//! entry name, params struct, workgroup size, storage bindings in order). Enums, `ALL`, names,
//! sources, binding counts and 1-D dispatch sizes are derived from the two tables;
//! `params::check_bindings` holds each entry (bindings and workgroup size) against what naga
//! reports. Adding a kernel = one `kernel_table!` row + its shader + its op module.

macro_rules! family_source {
    ($($src:literal),+) => {
        concat!($(include_str!(concat!("../../shaders/", $src)), "\n"),+)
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
            /// Every family, in table order.
            pub const ALL: &'static [Family] = &[$(Family::$f),*];

            /// The family's name: its own file in `shaders/` without `.wgsl`.
            pub fn name(self) -> &'static str {
                match self {
                    $(Family::$f => $name,)*
                }
            }

            /// The WGSL source: the helper files the family includes, then its own file.
            pub fn source(self) -> &'static str {
                match self {
                    $(Family::$f => family_source!($($src),+),)*
                }
            }
        }
    };
}

family_table! {
    /// Lift + splat over the precomputed pillar index, and the fixed-point scatter fallback.
    Splat => "splat", ["splat_common.wgsl", "splat.wgsl"];
    /// The f32 scatter-add lift + splat. Needs SHADER_FLOAT32_ATOMIC.
    SplatAtomic => "splat_atomic", ["splat_common.wgsl", "splat_atomic.wgsl"];
    /// The planner's trajectory sampler.
    PlanSample => "plan_sample", ["plan_sample.wgsl"];
    /// Packs the eleven maps for the cost kernel and counts their non-finite values (for maps
    /// that did not come from `softmax_maps`).
    PlanMaps => "plan_maps", ["map_pack.wgsl", "plan_maps.wgsl"];
    /// The planner's per-trajectory cost, 32-bit storage loads (every adapter).
    PlanCost => "plan_cost", ["map_pack.wgsl", "plan_cost.wgsl", "plan_cost_u32.wgsl"];
    /// The same cost with 64-bit storage loads. Needs SHADER_INT64.
    PlanCostI64 => "plan_cost_i64", ["map_pack.wgsl", "plan_cost.wgsl", "plan_cost_u64.wgsl"];
    /// Top-k selection over the cost keys.
    PlanSelect => "plan_select", ["plan_select.wgsl"];
    /// FMA and copy peaks; the copy also keeps the teacher's previous frame.
    Roofline => "roofline", ["roofline.wgsl"];
    /// Dense and depthwise 2-D convolution with fused bias, activation and residual; the
    /// sliding-window 3x3 and the upsampling-fused 3x3 kernels.
    Conv2d => "conv2d", ["act.wgsl", "conv_common.wgsl", "conv2d.wgsl", "conv2d_slide.wgsl", "conv2d_up.wgsl"];
    /// 1x1 convolution as a GEMM over pixels.
    Gemm => "gemm", ["act.wgsl", "conv_common.wgsl", "gemm.wgsl"];
    /// Squeeze-excitation and global mean pooling.
    Se => "se", ["act.wgsl", "se.wgsl"];
    /// BatchNorm by the normalised tensor's own statistics (a frame's).
    Norm => "norm", ["act.wgsl", "norm.wgsl"];
    /// Bilinear 2x upsampling and 2x2 mean downsampling.
    Resample => "resample", ["lerp.wgsl", "resample.wgsl"];
    /// Softmax over one strided axis (depth bins, class pairs); the maps' class pairs fused
    /// with the planner's map packing.
    Softmax => "softmax", ["map_pack.wgsl", "softmax.wgsl"];
    /// Camera image crop, resize and normalisation into NHWC f32.
    Preprocess => "preprocess", ["lerp.wgsl", "preprocess.wgsl"];
    /// SE(2) warp of BEV maps.
    Warp => "warp", ["lerp.wgsl", "warp.wgsl"];
    /// The teacher's coarse-to-fine Lucas-Kanade optical flow.
    Flow => "flow", ["lerp.wgsl", "flow.wgsl"];
}

/// A kernel's workgroup size as its shader declares it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wg {
    /// `@workgroup_size(x, y, z)` with literals.
    Fixed([u32; 3]),
    /// `@workgroup_size(NAME)`: an override constant that the kernel's op sets per pipeline.
    Override(&'static str),
}

/// Declares the `Kernel` enum: per entry point its family, WGSL entry name, params struct (the
/// binding-0 uniform), workgroup size and the WGSL names of its read-write storage bindings
/// 1..=n in order.
macro_rules! kernel_table {
    ($($k:ident => $fam:ident, $entry:literal, $params:literal, $wg:expr, [$($b:literal),* $(,)?];)*) => {
        /// One compute entry point. Binding 0 is always the uniform params struct, bindings
        /// 1..=`storage_bindings()` are read-write storage buffers (`bindings()` names them).
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum Kernel {
            // The variants are the table's rows, named after their WGSL entry points; the
            // rows mirror the shaders and cannot carry docs (`entry()` and `family()` say
            // what each one is).
            $(#[allow(missing_docs)] $k,)*
        }

        impl Kernel {
            /// Every kernel, in table order.
            pub const ALL: &'static [Kernel] = &[$(Kernel::$k),*];

            /// The family (`.wgsl` file) holding the entry point.
            pub fn family(self) -> Family {
                match self {
                    $(Kernel::$k => Family::$fam,)*
                }
            }

            /// The WGSL entry point's name.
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

            /// Number n of storage bindings (bindings 1..=n; binding 0 is the params uniform).
            pub fn storage_bindings(self) -> usize {
                self.bindings().len()
            }

            /// The workgroup size (checked against the shader by `params::check_bindings`).
            pub fn workgroup(self) -> Wg {
                match self {
                    $(Kernel::$k => $wg,)*
                }
            }
        }
    };
}

/// Texels per row of a weights texture ([`Kernel::texture_slots`]): element (vec4) `i` is
/// texel `(i % TEX_WIDTH, i / TEX_WIDTH)`; the shaders use the same constant.
pub const TEX_WIDTH: usize = 1024;

/// The texel format of those textures: one vec4 of f32 per texel, as the buffers hold them.
pub const TEX_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba32Float;

impl Kernel {
    /// Indices into [`Kernel::bindings`] that are bound as read-only storage textures
    /// (`texture_storage_2d<rgba32float, read>`, [`TEX_WIDTH`] texels per row) instead of
    /// storage buffers: the conv and GEMM weights. Why: llvmpipe serves a storage-buffer load
    /// one lane at a time (a bounds-checked loop over the SIMD lanes per component), a texel
    /// fetch as one vector gather; on some hosts that is 3.3x cheaper per lane, on others
    /// (AVX-512) the two cost the same. A storage texture's `textureLoad` also skips the
    /// sampled path's call into llvmpipe's texel-fetch function with its per-lane mip-level
    /// and size arithmetic: cheaper per access than a `texture_2d<f32>` fetch, and the GEMM
    /// and the dense 3x3 convs run 1.1-1.3x faster (`examples/load_paths.rs`,
    /// benches/RESULTS.md). The graph keeps the tensor's buffer too and mirrors every write
    /// into the texture. The GEMM's slot 5 is a staged texture ([`Kernel::staged_slots`]).
    pub fn texture_slots(self) -> &'static [usize] {
        match self.family() {
            Family::Conv2d => &[1],
            Family::Gemm => &[1, 5],
            _ => &[],
        }
    }

    /// The texture slots whose texture is a copy of a tensor that kernels write (activations):
    /// the graph copies the tensor's bytes from its buffer into one shared staging texture on
    /// the GPU just before the node runs, every frame. Why: the GEMM's input rows are half its
    /// loads, and where texel fetches are the cheaper path (above) the GEMMs ran 1.7-2x
    /// faster; elsewhere the copy costs nothing measurable (benches/RESULTS.md). A node that does not read the slot binds a tensor that has a
    /// weights texture already (its own weights): nothing is copied for it.
    pub fn staged_slots(self) -> &'static [usize] {
        match self.family() {
            Family::Gemm => &[5],
            _ => &[],
        }
    }

    /// Workgroups covering `extent` invocations (x, y, z) of a kernel with a fixed workgroup
    /// size; a kernel sized by an override constant is dispatched by its op.
    pub fn dispatch(self, extent: [usize; 3]) -> crate::Result<[u32; 3]> {
        match self.workgroup() {
            Wg::Fixed(wg) => Ok(std::array::from_fn(|i| {
                crate::gpu::groups(extent[i], wg[i] as usize)
            })),
            wg => Err(crate::Error::param(
                "dispatch",
                format!("{self:?} has workgroup size {wg:?}, set by its op"),
            )),
        }
    }

    /// Dispatch size for `n` invocations of a 1-D kernel with a fixed workgroup size, folded
    /// into y past 65535 workgroups (`crate::gpu::flat_dispatch`). Other kernels are
    /// dispatched by their op, which knows their shape; asking here is an error.
    pub fn flat_dispatch(self, n: usize) -> crate::Result<[u32; 3]> {
        match self.workgroup() {
            Wg::Fixed([x, 1, 1]) => Ok(crate::gpu::flat_dispatch(n, x as usize)),
            wg => Err(crate::Error::param(
                "dispatch",
                format!("{self:?} has workgroup size {wg:?}, not a fixed 1-D one"),
            )),
        }
    }
}

kernel_table! {
    SplatGather => Splat, "splat_gather", "SplatParams", Wg::Override("GATHER_WG"), ["g_feat", "g_offsets", "g_entries", "g_out"];
    SplatScatterFixed => Splat, "splat_scatter_fixed", "SplatParams", Wg::Fixed([64, 1, 1]), ["s_feat", "s_rig", "s_acc", "s_counts", "s_flag"];
    SplatResolveFixed => Splat, "splat_resolve_fixed", "SplatParams", Wg::Fixed([64, 1, 1]), ["r_acc", "r_out"];
    SplatClear => Splat, "splat_clear", "SplatParams", Wg::Fixed([64, 1, 1]), ["z_buf"];
    SplatScatterF32 => SplatAtomic, "splat_scatter_f32", "SplatParams", Wg::Fixed([64, 1, 1]), ["a_feat", "a_rig", "a_out"];
    SplatClearView => SplatAtomic, "splat_clear_view", "SplatParams", Wg::Fixed([64, 1, 1]), ["a_feat", "a_rig", "a_out"];
    PlanSample => PlanSample, "plan_sample", "SampleParams", Wg::Fixed([64, 1, 1]), ["ps_ctx", "ps_traj"];
    PlanMaps => PlanMaps, "plan_maps", "MapsParams", Wg::Fixed([64, 1, 1]), ["mp_raw", "mp_packed", "mp_bad"];
    PlanCost => PlanCost, "plan_cost", "CostParams", Wg::Fixed([64, 1, 1]), ["pc_packed", "pc_traj", "pc_route", "pc_costs", "pc_keys"];
    PlanCostI64 => PlanCostI64, "plan_cost", "CostParams", Wg::Fixed([64, 1, 1]), ["pc_packed", "pc_traj", "pc_route", "pc_costs", "pc_keys"];
    PlanSelect => PlanSelect, "plan_select", "SelectParams", Wg::Override("SEL_WG"), ["sl_keys", "sl_costs", "sl_traj", "sl_flags", "sl_out"];
    Fma => Roofline, "fma_peak", "RooflineParams", Wg::Fixed([64, 1, 1]), ["buf_a"];
    Copy => Roofline, "copy", "RooflineParams", Wg::Fixed([64, 1, 1]), ["buf_a", "buf_b"];
    Conv2d => Conv2d, "conv2d", "ConvParams", Wg::Override("WG"), ["x", "wt", "bias", "y", "res"];
    Conv2dSlide => Conv2d, "conv2d_slide", "ConvParams", Wg::Override("WG"), ["x", "wt", "bias", "y", "res"];
    Conv2dUp => Conv2d, "conv2d_up", "ConvParams", Wg::Override("WG"), ["x", "wt", "bias", "y", "res", "dn"];
    Conv2dDepthwise => Conv2d, "conv2d_dw", "ConvParams", Wg::Override("WG"), ["x", "wt", "bias", "y", "res"];
    GemmReg => Gemm, "gemm_reg", "ConvParams", Wg::Override("WG"), ["x", "wt", "bias", "y", "res", "xt", "gst"];
    GemmWg => Gemm, "gemm_wg", "ConvParams", Wg::Fixed([16, 16, 1]), ["x", "wt", "bias", "y", "res", "xt"];
    SeSqueeze => Se, "se_squeeze", "SeParams", Wg::Fixed([64, 1, 1]), ["se_x", "se_w1", "se_b1", "se_w2", "se_b2", "se_s"];
    SeScale => Se, "se_scale", "SeParams", Wg::Fixed([64, 1, 1]), ["se_x", "se_w1", "se_b1"];
    SePool => Se, "se_pool", "SeParams", Wg::Fixed([64, 1, 1]), ["se_x", "se_w1"];
    NormPartial => Norm, "norm_partial", "NormParams", Wg::Fixed([64, 1, 1]), ["nm_x", "nm_gb", "nm_stats"];
    NormFinal => Norm, "norm_final", "NormParams", Wg::Fixed([8, 1, 1]), ["nm_x", "nm_gb", "nm_stats"];
    NormApply => Norm, "norm_apply", "NormParams", Wg::Fixed([64, 1, 1]), ["nm_x", "nm_gb", "nm_stats", "nm_y", "nm_res"];
    Upsample2x => Resample, "upsample2x", "ResampleParams", Wg::Fixed([8, 8, 1]), ["rs_x", "rs_y"];
    Downsample2x => Resample, "downsample2x", "ResampleParams", Wg::Fixed([8, 8, 1]), ["rs_x", "rs_y"];
    Softmax => Softmax, "softmax", "SoftmaxParams", Wg::Fixed([64, 1, 1]), ["sm_x", "sm_y"];
    SoftmaxMaps => Softmax, "softmax_maps", "SoftmaxParams", Wg::Fixed([64, 1, 1]), ["sm_x", "sm_y", "sm_packed", "sm_bad"];
    Preprocess => Preprocess, "preprocess", "PreprocessParams", Wg::Fixed([64, 1, 1]), ["pp_img", "pp_y"];
    BevWarp => Warp, "bev_warp", "WarpParams", Wg::Fixed([64, 1, 1]), ["wp_x", "wp_y"];
    FlowGrey => Flow, "flow_grey", "FlowParams", Wg::Fixed([8, 8, 1]), ["fg_x", "fg_y"];
    FlowDown => Flow, "flow_down", "FlowParams", Wg::Fixed([8, 8, 1]), ["fd_x", "fd_y"];
    FlowUpsample => Flow, "flow_upsample", "FlowParams", Wg::Fixed([8, 8, 1]), ["fu_c", "fu_f"];
    FlowProducts => Flow, "flow_products", "FlowParams", Wg::Fixed([8, 8, 1]), ["fpr_i", "fpr_f", "fpr_p"];
    FlowBoxH => Flow, "flow_box_h", "FlowParams", Wg::Fixed([8, 8, 1]), ["fb_p", "fb_s"];
    FlowSolve => Flow, "flow_solve", "FlowParams", Wg::Fixed([8, 8, 1]), ["fs_s", "fs_f"];
}
