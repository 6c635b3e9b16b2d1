//! Device selection and the shared GPU context: instance, adapter, device, queue, module and
//! pipeline caches keyed by (kernel, override constants).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};
use crate::gpu::kernels::{Family, Kernel};

/// How to pick the adapter.
#[derive(Clone, Debug, Default)]
pub struct GpuOptions {
    /// Case-insensitive substring of the adapter name; `IVMP_ADAPTER` when `None`.
    pub adapter: Option<String>,
}

/// Where the lavapipe thread count came from (shown by `ivmp info`).
#[derive(Clone, Debug, serde::Serialize)]
pub struct LpThreads {
    /// `LP_NUM_THREADS` as the process sees it (`None`: unset).
    pub value: Option<String>,
    /// Whether ivmp set it (to the core count) because it was unset.
    pub set_by_ivmp: bool,
}

impl LpThreads {
    /// What the process environment says now. The library never sets the variable: lavapipe
    /// renders on one thread unless `LP_NUM_THREADS` is set before the first Vulkan instance
    /// (measured here: FMA throughput 25 -> 48 GFLOP/s with 2 threads on 2 cores), so an
    /// embedder sets it at start-up (the `ivmp` CLI does, when it is unset).
    pub fn from_env() -> LpThreads {
        LpThreads {
            value: std::env::var("LP_NUM_THREADS").ok(),
            set_by_ivmp: false,
        }
    }
}

/// `IVMP_LOG_PIPELINES=1`: print each compiled pipeline's label and creation time to stderr.
fn log_pipelines() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var_os("IVMP_LOG_PIPELINES").is_some_and(|v| v != "0"))
}

#[derive(Clone, PartialEq, Eq, Hash)]
struct PipelineKey {
    kernel: Kernel,
    constants: Vec<(&'static str, u64)>,
}

/// Summary of the adapter, as printed by `ivmp info`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdapterSummary {
    /// Adapter name as the driver reports it.
    pub name: String,
    /// wgpu backend, e.g. `Vulkan`, `Metal`, `Dx12`.
    pub backend: String,
    /// wgpu device type: `DiscreteGpu`, `IntegratedGpu`, `VirtualGpu`, `Cpu` or `Other`.
    pub device_type: String,
    /// Driver name.
    pub driver: String,
    /// Driver version string.
    pub driver_info: String,
    /// A CPU adapter (lavapipe, WARP, SwiftShader): kernels use register tiles.
    pub is_software: bool,
    /// The lavapipe thread count and its origin.
    pub lp_num_threads: LpThreads,
    /// Optional features enabled on the device (TIMESTAMP_QUERY, SHADER_FLOAT32_ATOMIC).
    pub features_in_use: Vec<String>,
    /// Largest storage binding (bytes): the cap on one tensor and on one arena buffer.
    pub max_storage_buffer_binding_size: u64,
    /// Largest buffer (bytes).
    pub max_buffer_size: u64,
    /// Workgroup memory per workgroup (bytes).
    pub max_compute_workgroup_storage_size: u32,
    /// Invocations per workgroup.
    pub max_compute_invocations_per_workgroup: u32,
    /// Workgroups per dispatch dimension.
    pub max_compute_workgroups_per_dimension: u32,
    /// Alignment (bytes) of storage binding offsets, which every alias offset must meet.
    pub min_storage_buffer_offset_alignment: u32,
    /// Storage buffers one shader stage may bind.
    pub max_storage_buffers_per_shader_stage: u32,
}

/// The GPU context every graph is built on. Cheap to share by reference; `Sync`.
pub struct Gpu {
    /// The adapter the device was opened on.
    pub adapter: wgpu::Adapter,
    /// The device every buffer and pipeline is created on.
    pub device: wgpu::Device,
    /// Its queue: writes and submits.
    pub queue: wgpu::Queue,
    /// Name, backend, device type and driver of the adapter.
    pub info: wgpu::AdapterInfo,
    /// The limits the device was opened with (the adapter's own for bindings, buffers and
    /// workgroups).
    pub limits: wgpu::Limits,
    /// The optional features enabled ([`wgpu::Features::TIMESTAMP_QUERY`],
    /// [`wgpu::Features::SHADER_FLOAT32_ATOMIC`]), whichever the adapter has.
    pub features: wgpu::Features,
    lp: LpThreads,
    /// False when the device came from the caller ([`Gpu::from_wgpu`]): `Engine::recover`
    /// then rebuilds on it instead of opening a new one.
    owns_device: bool,
    pub(crate) errors: crate::gpu::ErrorSink,
    modules: Mutex<HashMap<Family, Arc<wgpu::ShaderModule>>>,
    layouts: Mutex<HashMap<Kernel, Arc<(wgpu::BindGroupLayout, wgpu::PipelineLayout)>>>,
    pipelines: Mutex<HashMap<PipelineKey, Arc<wgpu::ComputePipeline>>>,
}

fn device_type_rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// Features used when the adapter offers them; every one has a fallback path.
const OPTIONAL_FEATURES: [wgpu::Features; 3] = [
    wgpu::Features::TIMESTAMP_QUERY,
    wgpu::Features::SHADER_FLOAT32_ATOMIC,
    wgpu::Features::SHADER_INT64,
];

/// The conv and GEMM weights are read-only rgba32float storage textures
/// ([`crate::gpu::Kernel::texture_slots`]): every Vulkan, Metal and DX12 device has them, but
/// an adapter without them gets an error that says so rather than a failed pipeline.
fn check_weight_textures(adapter: &wgpu::Adapter) -> Result<()> {
    let tf = adapter.get_texture_format_features(crate::gpu::kernels::TEX_FORMAT);
    if tf
        .allowed_usages
        .contains(wgpu::TextureUsages::STORAGE_BINDING)
        && tf
            .flags
            .contains(wgpu::TextureFormatFeatureFlags::STORAGE_READ_ONLY)
    {
        return Ok(());
    }
    Err(Error::Device {
        adapter: adapter.get_info().name,
        reason: format!(
            "{:?} storage textures with read-only access are not supported (the conv and \
             GEMM weights are bound as one)",
            crate::gpu::kernels::TEX_FORMAT
        ),
    })
}

impl Gpu {
    /// Picks an adapter (discrete > integrated > virtual > other > CPU, or by name) and opens it.
    pub fn new(opts: &GpuOptions) -> Result<Gpu> {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        if adapters.is_empty() {
            return Err(Error::NoAdapter {
                hint: " (wgpu enumerated none on Vulkan/Metal/DX12)".into(),
            });
        }
        let wanted = opts
            .adapter
            .clone()
            .or_else(|| std::env::var("IVMP_ADAPTER").ok())
            .filter(|s| !s.is_empty());
        let mut candidates: Vec<wgpu::Adapter> = adapters;
        if let Some(w) = &wanted {
            let names: Vec<String> = candidates.iter().map(|a| a.get_info().name).collect();
            let wl = w.to_lowercase();
            candidates.retain(|a| a.get_info().name.to_lowercase().contains(&wl));
            if candidates.is_empty() {
                return Err(Error::AdapterNotFound {
                    wanted: w.clone(),
                    available: names.join(", "),
                });
            }
        }
        candidates.sort_by_key(|a| device_type_rank(a.get_info().device_type));
        let adapter = candidates.remove(0);
        let info = adapter.get_info();
        let alimits = adapter.limits();
        let afeatures = adapter.features();

        // Defaults are WebGPU's (128 MiB binding, 16 KiB workgroup memory): ask for what the
        // adapter really has so large BEV tensors and GEMM tiles fit.
        let mut limits = wgpu::Limits::default();
        limits.max_storage_buffer_binding_size = alimits.max_storage_buffer_binding_size;
        limits.max_buffer_size = alimits.max_buffer_size;
        limits.max_compute_workgroup_storage_size = alimits.max_compute_workgroup_storage_size;
        limits.max_compute_invocations_per_workgroup =
            alimits.max_compute_invocations_per_workgroup;
        limits.max_compute_workgroup_size_x = alimits.max_compute_workgroup_size_x;
        limits.max_compute_workgroup_size_y = alimits.max_compute_workgroup_size_y;
        limits.max_compute_workgroup_size_z = alimits.max_compute_workgroup_size_z;
        limits.max_storage_buffers_per_shader_stage = alimits
            .max_storage_buffers_per_shader_stage
            .min(16)
            .max(limits.max_storage_buffers_per_shader_stage);
        limits.max_bind_groups = limits.max_bind_groups.min(alimits.max_bind_groups);

        let mut features = wgpu::Features::empty();
        for f in OPTIONAL_FEATURES {
            if afeatures.contains(f) {
                features |= f;
            }
        }
        check_weight_textures(&adapter)?;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("ivmp device"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Device {
            adapter: info.name.clone(),
            reason: e.to_string(),
        })?;
        Ok(Self::assemble(
            adapter, device, queue, limits, features, true,
        ))
    }

    /// A context on the caller's adapter, device and queue (a stack that already renders or
    /// computes on its GPU shares it). The device must have been opened with limits the
    /// kernels need (at least 7 storage buffers per stage; the large BEV tensors want the
    /// adapter's own binding size), else the error names the limit. ivmp installs its
    /// uncaptured-error and device-lost callbacks on the device (so a failed frame is an error
    /// from `step`, not wgpu's default panic); a host that needs its own should wrap them.
    pub fn from_wgpu(
        adapter: &wgpu::Adapter,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
    ) -> Result<Gpu> {
        let limits = device.limits();
        // The most storage buffers and storage textures one kernel binds, against the device's.
        let most = |f: fn(&crate::gpu::Kernel) -> usize| {
            crate::gpu::Kernel::ALL.iter().map(f).max().unwrap_or(0) as u32
        };
        for (limit, have, need) in [
            (
                "max_storage_buffers_per_shader_stage",
                limits.max_storage_buffers_per_shader_stage,
                most(|k| k.storage_bindings() - k.texture_slots().len()),
            ),
            (
                "max_storage_textures_per_shader_stage",
                limits.max_storage_textures_per_shader_stage,
                most(|k| k.texture_slots().len()),
            ),
        ] {
            if have < need {
                return Err(Error::Device {
                    adapter: adapter.get_info().name,
                    reason: format!("{limit} is {have}, the kernels need {need}"),
                });
            }
        }
        check_weight_textures(adapter)?;
        let mut features = wgpu::Features::empty();
        for f in OPTIONAL_FEATURES {
            if device.features().contains(f) {
                features |= f;
            }
        }
        Ok(Self::assemble(
            adapter.clone(),
            device.clone(),
            queue.clone(),
            limits,
            features,
            false,
        ))
    }

    fn assemble(
        adapter: wgpu::Adapter,
        device: wgpu::Device,
        queue: wgpu::Queue,
        limits: wgpu::Limits,
        features: wgpu::Features,
        owns_device: bool,
    ) -> Gpu {
        let errors = crate::gpu::ErrorSink::default();
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| sink.push(e.to_string())));
        let sink = errors.clone();
        device.set_device_lost_callback(move |reason, msg| {
            sink.push(format!("device lost ({reason:?}): {msg}"))
        });
        Gpu {
            errors,
            info: adapter.get_info(),
            adapter,
            device,
            queue,
            limits,
            features,
            lp: LpThreads::from_env(),
            owns_device,
            modules: Mutex::new(HashMap::new()),
            layouts: Mutex::new(HashMap::new()),
            pipelines: Mutex::new(HashMap::new()),
        }
    }

    /// Whether this context opened its device itself ([`Gpu::new`]) rather than being given
    /// one ([`Gpu::from_wgpu`]).
    pub fn owns_device(&self) -> bool {
        self.owns_device
    }

    /// True for CPU adapters (lavapipe, WARP, SwiftShader): they want register tiles, not
    /// workgroup-memory tiles (measured: docs/design.md).
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// Whether per-node GPU timestamps are available (TIMESTAMP_QUERY).
    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// Whether f32 atomic add is available (SHADER_FLOAT32_ATOMIC): the `splat_atomic` family.
    pub fn has_f32_atomics(&self) -> bool {
        self.features
            .contains(wgpu::Features::SHADER_FLOAT32_ATOMIC)
    }

    /// Whether 64-bit integers are available in shaders (SHADER_INT64): the planner's cost
    /// kernel then loads its inputs as u64 (`plan_cost_i64`), half the per-lane loops on
    /// llvmpipe.
    pub fn has_int64(&self) -> bool {
        self.features.contains(wgpu::Features::SHADER_INT64)
    }

    /// The adapter, driver, limits and features in use (`ivmp info`).
    pub fn summary(&self) -> AdapterSummary {
        let l = &self.limits;
        AdapterSummary {
            name: self.info.name.clone(),
            backend: format!("{:?}", self.info.backend),
            device_type: format!("{:?}", self.info.device_type),
            driver: self.info.driver.clone(),
            driver_info: self.info.driver_info.clone(),
            is_software: self.is_software(),
            lp_num_threads: self.lp.clone(),
            features_in_use: self
                .features
                .iter_names()
                .map(|(n, _)| n.to_string())
                .collect(),
            max_storage_buffer_binding_size: l.max_storage_buffer_binding_size,
            max_buffer_size: l.max_buffer_size,
            max_compute_workgroup_storage_size: l.max_compute_workgroup_storage_size,
            max_compute_invocations_per_workgroup: l.max_compute_invocations_per_workgroup,
            max_compute_workgroups_per_dimension: l.max_compute_workgroups_per_dimension,
            min_storage_buffer_offset_alignment: l.min_storage_buffer_offset_alignment,
            max_storage_buffers_per_shader_stage: l.max_storage_buffers_per_shader_stage,
        }
    }

    // The caches below recover a lock poisoned by a panic on another thread: every entry is
    // inserted whole, so the map is consistent either way.
    fn module(&self, family: Family) -> Result<Arc<wgpu::ShaderModule>> {
        let mut m = self.modules.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(s) = m.get(&family) {
            return Ok(s.clone());
        }
        let src = family.source();
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = self
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(family.name()),
                source: wgpu::ShaderSource::Wgsl(src.into()),
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::gpu(format!("shader {}.wgsl", family.name()), e));
        }
        let module = Arc::new(module);
        m.insert(family, module.clone());
        Ok(module)
    }

    /// Bind group layout of a kernel: binding 0 = uniform params, 1..=n read-write storage, or a
    /// read-only rgba32float storage texture at the kernel's [`Kernel::texture_slots`].
    /// All storage is read-write because aliased tensors share arena buffers and wgpu forbids a
    /// buffer bound read-only and read-write in one dispatch.
    pub fn layout(&self, kernel: Kernel) -> Arc<(wgpu::BindGroupLayout, wgpu::PipelineLayout)> {
        let mut m = self.layouts.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(l) = m.get(&kernel) {
            return l.clone();
        }
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        for i in 0..kernel.storage_bindings() {
            let ty = if kernel.texture_slots().contains(&i) {
                wgpu::BindingType::StorageTexture {
                    access: wgpu::StorageTextureAccess::ReadOnly,
                    format: crate::gpu::kernels::TEX_FORMAT,
                    view_dimension: wgpu::TextureViewDimension::D2,
                }
            } else {
                wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: false },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                }
            };
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: 1 + i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty,
                count: None,
            });
        }
        let bgl = self
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(kernel.entry()),
                entries: &entries,
            });
        let pl = self
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(kernel.entry()),
                bind_group_layouts: &[Some(&bgl)],
                immediate_size: 0,
            });
        let l = Arc::new((bgl, pl));
        m.insert(kernel, l.clone());
        l
    }

    /// The compute pipeline of `kernel` specialised by WGSL `override` constants; compiled once
    /// per (kernel, constants) and cached for the life of the context.
    pub fn pipeline(
        &self,
        kernel: Kernel,
        constants: &[(&'static str, f64)],
    ) -> Result<Arc<wgpu::ComputePipeline>> {
        let key = PipelineKey {
            kernel,
            constants: constants.iter().map(|(k, v)| (*k, v.to_bits())).collect(),
        };
        if let Some(p) = self
            .pipelines
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&key)
        {
            return Ok(p.clone());
        }
        let module = self.module(kernel.family())?;
        let layout = self.layout(kernel);
        let label = format!("{} {:?}", kernel.entry(), constants);
        let t0 = std::time::Instant::now();
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let p = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(&label),
                layout: Some(&layout.1),
                module: &module,
                entry_point: Some(kernel.entry()),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants,
                    zero_initialize_workgroup_memory: false,
                },
                cache: None,
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::gpu(format!("pipeline {label}"), e));
        }
        // Opt-in: on llvmpipe each specialisation is an LLVM compile of its own (seconds for
        // the unrolled register-tile kernels), which is most of an engine's build time.
        if log_pipelines() {
            eprintln!(
                "pipeline {:9.1} ms  {label}",
                t0.elapsed().as_secs_f64() * 1e3
            );
        }
        let p = Arc::new(p);
        self.pipelines
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(key, p.clone());
        Ok(p)
    }

    /// Number of distinct compiled pipelines (tests check that graphs share them).
    pub fn pipeline_count(&self) -> usize {
        self.pipelines
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .len()
    }
}
