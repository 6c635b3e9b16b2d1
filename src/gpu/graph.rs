//! The frame graph: tensors (shape, dtype, kind), nodes (kernel, override constants, params,
//! bound tensors, workgroups), liveness-based placement of transient tensors in a few arena
//! buffers, and the per-frame replay (write inputs -> one encoder -> one submit -> one readback).

use std::collections::HashMap;
use std::num::NonZeroU64;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::gpu::kernels::Kernel;
use crate::gpu::params::GpuParams;

/// Handle of a tensor in one graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TensorId(pub usize);

/// Handle of a node in one graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct NodeId(pub usize);

/// Element type of a tensor; both are 4 bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    /// 32-bit float (activations, weights, most inputs).
    F32,
    /// 32-bit unsigned integer (indices, packed images).
    U32,
}

/// How a tensor's memory is managed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TensorKind {
    /// Written by the host; never aliased, so it keeps its value until the next write.
    Input,
    /// Produced and consumed inside the frame; aliased with other dead transients.
    Transient,
    /// Weights, ring buffers, indices: own memory, kept across frames.
    Persistent,
}

/// A declared tensor.
#[derive(Clone, Debug)]
pub struct TensorInfo {
    /// Unique name in the graph (it appears in errors and profiles).
    pub name: String,
    /// Shape in elements (NHWC for activations).
    pub shape: Vec<usize>,
    /// Element type.
    pub dtype: DType,
    /// Input, transient or persistent (an alias has its root's kind).
    pub kind: TensorKind,
    /// A sub-range of another tensor: (root tensor, element offset). Shares its memory and
    /// liveness; used for batch slices (one step of a sequence) and reshapes.
    pub alias: Option<(TensorId, usize)>,
}

impl TensorInfo {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    /// Whether it has no elements (never true for a declared tensor).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Size in bytes (4 per element).
    pub fn bytes(&self) -> u64 {
        (self.len() * 4) as u64
    }
}

/// One dispatch.
#[derive(Clone, Debug)]
pub struct NodeDesc {
    /// Node name (unique by convention; it appears in errors and profiles).
    pub name: String,
    /// The entry point it dispatches.
    pub kernel: Kernel,
    /// WGSL `override` constants specialising the pipeline (name, value).
    pub constants: Vec<(&'static str, f64)>,
    /// Bytes of its params struct (binding 0), placed in the shared uniform buffer at build.
    pub params: Vec<u8>,
    /// Storage bindings 1..=n, in the kernel's order.
    pub tensors: Vec<TensorId>,
    /// Workgroup counts (x, y, z), none zero.
    pub workgroups: [u32; 3],
}

impl NodeDesc {
    /// A node without override constants; `params` is copied.
    pub fn new<P: GpuParams>(
        name: impl Into<String>,
        kernel: Kernel,
        params: &P,
        tensors: Vec<TensorId>,
        workgroups: [u32; 3],
    ) -> Self {
        NodeDesc {
            name: name.into(),
            kernel,
            constants: Vec::new(),
            params: bytemuck::bytes_of(params).to_vec(),
            tensors,
            workgroups,
        }
    }
    /// Sets the node's override constants.
    pub fn with_constants(mut self, c: &[(&'static str, f64)]) -> Self {
        self.constants = c.to_vec();
        self
    }
}

/// Collects tensors and nodes; `build` turns them into a replayable [`Graph`].
#[derive(Default)]
pub struct GraphBuilder {
    tensors: Vec<TensorInfo>,
    init: HashMap<usize, Vec<u8>>,
    nodes: Vec<NodeDesc>,
    outputs: Vec<TensorId>,
    names: HashMap<String, TensorId>,
    /// Tune kernels for a CPU adapter (register tiles) instead of a GPU (workgroup tiles).
    pub software: bool,
    /// The adapter has SHADER_FLOAT32_ATOMIC (f32 scatter-add available).
    pub f32_atomics: bool,
    /// The adapter has SHADER_INT64 (64-bit loads in the planner's cost kernel).
    pub int64: bool,
    /// FLOPs (2 per multiply-add) of the heavy nodes added so far, for `ivmp info` / benches.
    pub flops: u64,
    /// The adapter's storage offset alignment in bytes (0: unknown, taken as 256), for ops
    /// that place an alias inside a tensor of their own.
    pub storage_align: u64,
    /// The adapter's largest 2-D texture side (0: unknown, taken as WebGPU's default 8192),
    /// for ops that bind a tensor as a texture of `TEX_WIDTH`-texel rows.
    pub max_texture_dim: u32,
}

/// Rows of `TEX_WIDTH` texels that `texels` vec4s fill (at least one).
fn texture_rows(texels: usize) -> usize {
    texels.div_ceil(crate::gpu::kernels::TEX_WIDTH).max(1)
}

fn add_tensor(
    b: &mut GraphBuilder,
    name: &str,
    shape: &[usize],
    dtype: DType,
    kind: TensorKind,
) -> Result<TensorId> {
    if b.names.contains_key(name) {
        return Err(Error::Tensor {
            tensor: name.into(),
            reason: "declared twice in one graph".into(),
        });
    }
    if shape.contains(&0) || shape.is_empty() {
        return Err(Error::Tensor {
            tensor: name.into(),
            reason: format!("shape {shape:?} has no elements"),
        });
    }
    let id = TensorId(b.tensors.len());
    b.tensors.push(TensorInfo {
        name: name.into(),
        shape: shape.to_vec(),
        dtype,
        kind,
        alias: None,
    });
    b.names.insert(name.into(), id);
    Ok(id)
}

impl GraphBuilder {
    /// An empty builder tuned for a GPU with workgroup-memory tiles and no f32 atomics; prefer
    /// [`GraphBuilder::for_gpu`].
    pub fn new() -> Self {
        Self::default()
    }

    /// A builder whose kernel tuning follows the adapter of `gpu`.
    pub fn for_gpu(gpu: &Gpu) -> Self {
        GraphBuilder {
            software: gpu.is_software(),
            f32_atomics: gpu.has_f32_atomics(),
            int64: gpu.has_int64(),
            storage_align: (gpu.limits.min_storage_buffer_offset_alignment as u64).max(16),
            max_texture_dim: gpu.limits.max_texture_dimension_2d,
            ..Self::default()
        }
    }

    /// A host-written tensor (F32 or U32): never shares bytes, so its contents persist until the
    /// next write.
    pub fn input(&mut self, name: &str, shape: &[usize], dtype: DType) -> Result<TensorId> {
        add_tensor(self, name, shape, dtype, TensorKind::Input)
    }

    /// An f32 tensor produced and consumed inside the frame; it shares arena bytes with tensors
    /// whose live intervals do not overlap. One that no node uses is a build error.
    pub fn transient(&mut self, name: &str, shape: &[usize]) -> Result<TensorId> {
        add_tensor(self, name, shape, DType::F32, TensorKind::Transient)
    }

    /// A persistent tensor initialised with `data` (weights) or zeros (`None`: ring buffers).
    pub fn persistent(
        &mut self,
        name: &str,
        shape: &[usize],
        data: Option<&[f32]>,
    ) -> Result<TensorId> {
        let id = add_tensor(self, name, shape, DType::F32, TensorKind::Persistent)?;
        if let Some(d) = data {
            let want = self.tensors[id.0].len();
            if d.len() != want {
                return Err(Error::Shape {
                    tensor: name.into(),
                    expected: shape.to_vec(),
                    found: vec![d.len()],
                });
            }
            self.init.insert(id.0, bytemuck::cast_slice(d).to_vec());
        }
        Ok(id)
    }

    /// A persistent u32 tensor (indices).
    pub fn persistent_u32(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[u32],
    ) -> Result<TensorId> {
        let id = add_tensor(self, name, shape, DType::U32, TensorKind::Persistent)?;
        if data.len() != self.tensors[id.0].len() {
            return Err(Error::Shape {
                tensor: name.into(),
                expected: shape.to_vec(),
                found: vec![data.len()],
            });
        }
        self.init.insert(id.0, bytemuck::cast_slice(data).to_vec());
        Ok(id)
    }

    /// A view of `len(shape)` elements of `parent` starting at element `offset` (a batch slice
    /// or a reshape). The byte offset must meet the adapter's storage offset alignment (256 B
    /// on most adapters), checked at build.
    pub fn alias(
        &mut self,
        name: &str,
        parent: TensorId,
        offset: usize,
        shape: &[usize],
    ) -> Result<TensorId> {
        let p = self.tensors[parent.0].clone();
        let (root, base) = p.alias.unwrap_or((parent, 0));
        let len: usize = shape.iter().product();
        if offset + len > p.len() {
            return Err(Error::Tensor {
                tensor: name.into(),
                reason: format!(
                    "alias of {offset}+{len} elements outside {:?} {:?}",
                    p.name, p.shape
                ),
            });
        }
        let id = add_tensor(self, name, shape, p.dtype, p.kind)?;
        self.tensors[id.0].alias = Some((root, base + offset));
        Ok(id)
    }

    /// Declares a tensor read back to the host after every frame.
    pub fn output(&mut self, t: TensorId) {
        if !self.outputs.contains(&t) {
            self.outputs.push(t);
        }
    }

    /// The declaration of tensor `t` (panics for an id of another graph).
    pub fn info(&self, t: TensorId) -> &TensorInfo {
        &self.tensors[t.0]
    }

    /// Texture rows of `TEX_WIDTH` texels that tensor `t` takes when bound at a texture slot.
    pub fn texture_rows(&self, t: TensorId) -> usize {
        texture_rows(self.tensors[t.0].len().div_ceil(4))
    }

    /// The tallest texture the adapter takes, in rows ([`GraphBuilder::max_texture_dim`]).
    pub fn max_texture_rows(&self) -> usize {
        match self.max_texture_dim {
            0 => 8192,
            d => d as usize,
        }
    }

    /// The tensor named `name`, if declared.
    pub fn tensor(&self, name: &str) -> Option<TensorId> {
        self.names.get(name).copied()
    }

    /// Checks that `t` has exactly `shape`, naming the node and tensor otherwise.
    pub fn expect_shape(&self, node: &str, t: TensorId, shape: &[usize]) -> Result<()> {
        let info = &self.tensors[t.0];
        if info.shape != shape {
            return Err(Error::node(
                node,
                format!(
                    "tensor {:?}: expected shape {:?}, found {:?}",
                    info.name, shape, info.shape
                ),
            ));
        }
        Ok(())
    }

    /// Adds a node after checking its binding count against the kernel, its tensor ids and its
    /// workgroup counts; errors name the node.
    pub fn node(&mut self, n: NodeDesc) -> Result<NodeId> {
        if n.tensors.len() != n.kernel.storage_bindings() {
            return Err(Error::node(
                &n.name,
                format!(
                    "kernel {} takes {} storage bindings, {} given",
                    n.kernel.entry(),
                    n.kernel.storage_bindings(),
                    n.tensors.len()
                ),
            ));
        }
        if let Some(t) = n.tensors.iter().find(|t| t.0 >= self.tensors.len()) {
            return Err(Error::node(&n.name, format!("unknown tensor id {}", t.0)));
        }
        if n.workgroups.contains(&0) {
            return Err(Error::node(&n.name, "dispatch with zero workgroups"));
        }
        let id = NodeId(self.nodes.len());
        self.nodes.push(n);
        Ok(id)
    }

    /// The nodes added so far, in dispatch order.
    pub fn nodes(&self) -> &[NodeDesc] {
        &self.nodes
    }

    /// Compiles pipelines, places tensors, creates buffers and bind groups.
    pub fn build(self, gpu: &Gpu, opts: BuildOptions) -> Result<Graph> {
        Graph::build(self, gpu, opts)
    }
}

/// Options of [`GraphBuilder::build`].
#[derive(Clone, Copy, Debug, Default)]
pub struct BuildOptions {
    /// Per-node timestamps (needs TIMESTAMP_QUERY; silently off otherwise).
    pub profile: bool,
}

/// Where a tensor lives: arena (or persistent pool) buffer index and byte range.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Placement {
    /// Arena (inputs, transients) or persistent pool.
    pub pool: Pool,
    /// Index of the buffer within its pool.
    pub buffer: usize,
    /// Byte offset in that buffer (a multiple of the storage offset alignment).
    pub offset: u64,
    /// Bytes of the tensor (4 per element, not rounded up).
    pub size: u64,
}

/// The two kinds of device buffers tensors are placed in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pool {
    /// Buffers shared by inputs and transients by liveness.
    Arena,
    /// Buffers holding weights, rings and indices, one range each.
    Persistent,
}

/// Live interval of a transient tensor: first and last node index touching it (inclusive).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Interval {
    /// First node index touching the tensor.
    pub first: usize,
    /// Last node index touching it; the node count for tensors live until the readback (inputs,
    /// outputs).
    pub last: usize,
}

impl Interval {
    /// Whether the two intervals share a node index.
    pub fn overlaps(&self, o: &Interval) -> bool {
        self.first <= o.last && o.first <= self.last
    }
}

fn align_up(v: u64, a: u64) -> u64 {
    v.div_ceil(a) * a
}

/// Greedy first-fit placement by decreasing size: a tensor may share bytes only with tensors
/// whose live intervals do not overlap its own. Returns (buffer index, offset) per tensor.
pub fn plan_placements(
    sizes: &[u64],
    intervals: &[Interval],
    align: u64,
    capacity: u64,
) -> std::result::Result<Vec<(usize, u64)>, usize> {
    let mut order: Vec<usize> = (0..sizes.len()).collect();
    order.sort_by_key(|&i| (std::cmp::Reverse(sizes[i]), i));
    // Every index is in `order`, so every slot is set; a buffer's members are placed already.
    let mut placed: Vec<(usize, u64)> = vec![(usize::MAX, 0); sizes.len()];
    let mut per_buffer: Vec<Vec<usize>> = Vec::new();
    for &i in &order {
        let size = align_up(sizes[i].max(4), align);
        if size > capacity {
            return Err(i);
        }
        let mut spot = None;
        for (b, members) in per_buffer.iter().enumerate() {
            let mut busy: Vec<(u64, u64)> = members
                .iter()
                .filter(|&&j| intervals[j].overlaps(&intervals[i]))
                .map(|&j| {
                    let (_, off) = placed[j];
                    (off, off + align_up(sizes[j].max(4), align))
                })
                .collect();
            busy.sort();
            let mut cursor = 0u64;
            for (s, e) in busy {
                if cursor + size <= s {
                    break;
                }
                cursor = cursor.max(e);
            }
            if cursor + size <= capacity {
                spot = Some((b, cursor));
                break;
            }
        }
        let spot = spot.unwrap_or_else(|| {
            per_buffer.push(Vec::new());
            (per_buffer.len() - 1, 0)
        });
        per_buffer[spot.0].push(i);
        placed[i] = spot;
    }
    Ok(placed)
}

/// Returns the first pair of tensors that are live at the same time and share bytes.
pub fn find_live_overlap(
    placements: &[Placement],
    intervals: &[Option<Interval>],
) -> Option<(usize, usize)> {
    for i in 0..placements.len() {
        for j in i + 1..placements.len() {
            let (a, b) = (&placements[i], &placements[j]);
            if a.pool != b.pool || a.buffer != b.buffer {
                continue;
            }
            let bytes_overlap = a.offset < b.offset + b.size && b.offset < a.offset + a.size;
            let live_overlap = match (intervals[i], intervals[j]) {
                (Some(x), Some(y)) => x.overlaps(&y),
                _ => true, // persistent tensors are always live
            };
            if bytes_overlap && live_overlap {
                return Some((i, j));
            }
        }
    }
    None
}

/// A persistent tensor's copy as a texture, for the kernels that bind it at a texture slot
/// ([`Kernel::texture_slots`]): rgba32float, `TEX_WIDTH` texels per row, zero-padded. The
/// host copy lets a partial write re-upload whole rows.
struct Mirror {
    texture: wgpu::Texture,
    view: wgpu::TextureView,
    host: std::sync::Mutex<Vec<u8>>,
}

impl Mirror {
    const ROW_BYTES: usize = crate::gpu::kernels::TEX_WIDTH * 16;

    /// Uploads rows `first..last` of `host` (the whole texture's bytes) into `texture`.
    fn upload_rows(
        texture: &wgpu::Texture,
        queue: &wgpu::Queue,
        host: &[u8],
        first: usize,
        last: usize,
    ) {
        queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture,
                mip_level: 0,
                origin: wgpu::Origin3d {
                    x: 0,
                    y: first as u32,
                    z: 0,
                },
                aspect: wgpu::TextureAspect::All,
            },
            &host[first * Self::ROW_BYTES..last * Self::ROW_BYTES],
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(Self::ROW_BYTES as u32),
                rows_per_image: Some((last - first) as u32),
            },
            wgpu::Extent3d {
                width: crate::gpu::kernels::TEX_WIDTH as u32,
                height: (last - first) as u32,
                depth_or_array_layers: 1,
            },
        );
    }
}

/// The copy of one node's staged input ([`Kernel::staged_slots`]) into the graph's staging
/// texture, encoded just before the node's dispatch: `texels` vec4s from `offset` in `buffer`
/// as rows of `TEX_WIDTH` texels (full rows, then the remainder in one partial row).
struct StageCopy {
    buffer: wgpu::Buffer,
    offset: u64,
    texels: u64,
    texture: wgpu::Texture,
}

impl StageCopy {
    fn encode(&self, encoder: &mut wgpu::CommandEncoder) {
        let w = crate::gpu::kernels::TEX_WIDTH as u64;
        let (full, rem) = (self.texels / w, self.texels % w);
        let copy = |encoder: &mut wgpu::CommandEncoder, row: u64, width: u64, height: u64| {
            encoder.copy_buffer_to_texture(
                wgpu::TexelCopyBufferInfo {
                    buffer: &self.buffer,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: self.offset + row * Mirror::ROW_BYTES as u64,
                        bytes_per_row: Some(Mirror::ROW_BYTES as u32),
                        rows_per_image: Some(height as u32),
                    },
                },
                wgpu::TexelCopyTextureInfo {
                    texture: &self.texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d {
                        x: 0,
                        y: row as u32,
                        z: 0,
                    },
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::Extent3d {
                    width: width as u32,
                    height: height as u32,
                    depth_or_array_layers: 1,
                },
            );
        };
        if full > 0 {
            copy(encoder, 0, w, full);
        }
        if rem > 0 {
            copy(encoder, full, rem, 1);
        }
    }
}

struct CompiledNode {
    name: String,
    kernel: Kernel,
    pipeline: Arc<wgpu::ComputePipeline>,
    bind_group: wgpu::BindGroup,
    workgroups: [u32; 3],
    params_offset: u64,
    params_len: usize,
    stage: Option<StageCopy>,
}

/// Time of one node in the last profiled frame.
#[derive(Clone, Debug, serde::Serialize)]
pub struct NodeTiming {
    /// Node name.
    pub name: String,
    /// The kernel (entry point) the node runs, e.g. `Conv2dDepthwise`.
    pub kernel: String,
    /// GPU time between the node's begin and end timestamps (ms).
    pub ms: f64,
}

/// Host wall time of the phases of the last [`Graph::run`], in milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct RunTimes {
    /// Encoding the passes and the output copies, and the submit.
    pub encode_ms: f64,
    /// From the submit until the device is idle (the GPU work, on a software adapter the
    /// compute itself).
    pub wait_ms: f64,
    /// Mapping the staging buffer and copying the outputs to their host vectors.
    pub readback_ms: f64,
}

struct Profiler {
    queries: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    nodes: usize,
    period_ns: f64,
}

/// A built frame graph. Replaying it allocates no buffers.
pub struct Graph {
    device: wgpu::Device,
    queue: wgpu::Queue,
    /// Longest wait for a frame in `run` (`None`: no deadline).
    deadline: Option<std::time::Duration>,
    tensors: Vec<TensorInfo>,
    placements: Vec<Placement>,
    intervals: Vec<Option<Interval>>,
    arenas: Vec<wgpu::Buffer>,
    persistent: Vec<wgpu::Buffer>,
    mirrors: HashMap<usize, Mirror>,
    params: wgpu::Buffer,
    nodes: Vec<CompiledNode>,
    outputs: Vec<(TensorId, u64)>,
    host: HashMap<TensorId, Vec<f32>>,
    staging: wgpu::Buffer,
    staging_size: u64,
    profiler: Option<Profiler>,
    timings: Vec<NodeTiming>,
    run_times: RunTimes,
    errors: crate::gpu::ErrorSink,
}

/// What a node's bind group points into: the params buffer and each node's slot in it, and
/// the tensors' placements in the arena and persistent buffers.
struct Bindings<'a> {
    params: &'a wgpu::Buffer,
    slots: &'a [u64],
    placements: &'a [Placement],
    arenas: &'a [wgpu::Buffer],
    persistent: &'a [wgpu::Buffer],
    mirrors: &'a HashMap<usize, Mirror>,
    staged: Option<&'a (wgpu::Texture, wgpu::TextureView)>,
}

impl Bindings<'_> {
    /// The buffer a placement lies in.
    fn buffer_of(&self, p: &Placement) -> &wgpu::Buffer {
        match p.pool {
            Pool::Arena => &self.arenas[p.buffer],
            Pool::Persistent => &self.persistent[p.buffer],
        }
    }
}

/// The outputs' readback layout: each output's byte offset in the staging buffer, its host
/// vector, and the staging bytes all outputs need.
struct Readback {
    outputs: Vec<(TensorId, u64)>,
    host: HashMap<TensorId, Vec<f32>>,
    staging_size: u64,
}

impl Graph {
    /// Turns a builder into a replayable graph: liveness, placement of every tensor, the
    /// buffers, params, pipelines and bind groups, readback and timestamp resources.
    fn build(b: GraphBuilder, gpu: &Gpu, opts: BuildOptions) -> Result<Graph> {
        let device = &gpu.device;
        let n_nodes = b.nodes.len();
        if n_nodes == 0 {
            return Err(Error::node("<graph>", "graph has no nodes"));
        }
        let align = (gpu.limits.min_storage_buffer_offset_alignment as u64).max(16);
        let capacity = gpu
            .limits
            .max_storage_buffer_binding_size
            .min(gpu.limits.max_buffer_size)
            / align
            * align;
        let max_wg = gpu.limits.max_compute_workgroups_per_dimension;

        let mut intervals = Self::liveness(&b)?;
        let (mut placements, arena_sizes) = Self::place_arena(&b, &intervals, align, capacity)?;
        let pers_sizes = Self::place_persistent(&b, &mut placements, align, capacity)?;
        Self::place_aliases(&b, &mut placements, &mut intervals, align)?;

        let arenas = Self::pool_buffers(device, "arena", &arena_sizes, align);
        let persistent = Self::pool_buffers(device, "persistent", &pers_sizes, align);
        Self::upload_init(gpu, &b.init, &placements, &persistent);
        let mirrors = Self::texture_mirrors(gpu, &b)?;
        let staged = Self::staging_texture(gpu, &b, &placements, &mirrors)?;
        let (params, slots) = Self::upload_params(gpu, &b.nodes);

        let bindings = Bindings {
            params: &params,
            slots: &slots,
            placements: &placements,
            arenas: &arenas,
            persistent: &persistent,
            mirrors: &mirrors,
            staged: staged.as_ref(),
        };
        let nodes = Self::compile_nodes(gpu, &b.nodes, &bindings, max_wg)?;

        let Readback {
            outputs,
            host,
            staging_size,
        } = Self::output_slots(&b, &placements);
        let profiler = Self::profiler(gpu, opts, n_nodes);
        let staging = Self::staging_buffer(device, staging_size, profiler.as_ref());

        Ok(Graph {
            device: gpu.device.clone(),
            queue: gpu.queue.clone(),
            deadline: None,
            tensors: b.tensors,
            placements,
            intervals,
            arenas,
            persistent,
            mirrors,
            params,
            nodes,
            outputs,
            host,
            staging,
            staging_size,
            profiler,
            timings: Vec::new(),
            run_times: RunTimes::default(),
            errors: gpu.errors.clone(),
        })
    }

    /// Live intervals of inputs (the whole frame) and of transients (the nodes touching them
    /// or their aliases; outputs until the readback); persistents have none. A transient no
    /// node uses is an error.
    fn liveness(b: &GraphBuilder) -> Result<Vec<Option<Interval>>> {
        let n_nodes = b.nodes.len();
        let mut intervals: Vec<Option<Interval>> = b
            .tensors
            .iter()
            .map(|t| match t.kind {
                // Inputs keep their bytes for the whole frame (and across frames), so a
                // host write stays valid for repeated runs.
                TensorKind::Input => Some(Interval {
                    first: 0,
                    last: n_nodes,
                }),
                TensorKind::Transient => None,
                TensorKind::Persistent => None,
            })
            .collect();
        let root = |t: TensorId| b.tensors[t.0].alias.map_or(t, |(r, _)| r);
        for (ni, n) in b.nodes.iter().enumerate() {
            for &t in &n.tensors {
                let t = root(t);
                if b.tensors[t.0].kind == TensorKind::Persistent {
                    continue;
                }
                let iv = intervals[t.0].get_or_insert(Interval {
                    first: ni,
                    last: ni,
                });
                iv.first = iv.first.min(ni);
                iv.last = iv.last.max(ni);
            }
        }
        for &t in &b.outputs {
            if let Some(iv) = intervals[root(t).0].as_mut() {
                iv.last = n_nodes; // read back after the last node
            }
        }
        for (i, t) in b.tensors.iter().enumerate() {
            if t.kind == TensorKind::Transient && t.alias.is_none() && intervals[i].is_none() {
                return Err(Error::Tensor {
                    tensor: t.name.clone(),
                    reason: "transient tensor is used by no node".into(),
                });
            }
        }
        Ok(intervals)
    }

    /// Arena placement of inputs and transients (aliases aside), sharing bytes by liveness:
    /// the placements (other tensors still unplaced) and the size of each arena buffer.
    fn place_arena(
        b: &GraphBuilder,
        intervals: &[Option<Interval>],
        align: u64,
        capacity: u64,
    ) -> Result<(Vec<Placement>, Vec<u64>)> {
        let arena_ids: Vec<usize> = (0..b.tensors.len())
            .filter(|&i| {
                b.tensors[i].kind != TensorKind::Persistent && b.tensors[i].alias.is_none()
            })
            .collect();
        let sizes: Vec<u64> = arena_ids.iter().map(|&i| b.tensors[i].bytes()).collect();
        let ivs: Vec<Interval> = arena_ids
            .iter()
            .map(|&i| {
                intervals[i].ok_or_else(|| Error::Tensor {
                    tensor: b.tensors[i].name.clone(),
                    reason: "no node reads or writes it".into(),
                })
            })
            .collect::<Result<_>>()?;
        let spots = plan_placements(&sizes, &ivs, align, capacity).map_err(|k| Error::Tensor {
            tensor: b.tensors[arena_ids[k]].name.clone(),
            reason: format!(
                "{} bytes exceed the adapter's max storage binding of {} bytes; split it",
                sizes[k], capacity
            ),
        })?;
        let mut placements = vec![
            Placement {
                pool: Pool::Persistent,
                buffer: 0,
                offset: 0,
                size: 0
            };
            b.tensors.len()
        ];
        let mut arena_sizes: Vec<u64> = Vec::new();
        for (k, &i) in arena_ids.iter().enumerate() {
            let (buf, off) = spots[k];
            let size = align_up(b.tensors[i].bytes(), 4);
            placements[i] = Placement {
                pool: Pool::Arena,
                buffer: buf,
                offset: off,
                size,
            };
            if arena_sizes.len() <= buf {
                arena_sizes.resize(buf + 1, 0);
            }
            arena_sizes[buf] = arena_sizes[buf].max(off + align_up(size, align));
        }
        Ok((placements, arena_sizes))
    }

    /// Sequential placement of persistent tensors (aliases aside) in pool buffers of at most
    /// `capacity` bytes; returns each pool buffer's size.
    fn place_persistent(
        b: &GraphBuilder,
        placements: &mut [Placement],
        align: u64,
        capacity: u64,
    ) -> Result<Vec<u64>> {
        let mut pers_sizes: Vec<u64> = vec![0];
        for (i, t) in b.tensors.iter().enumerate() {
            if t.kind != TensorKind::Persistent || t.alias.is_some() {
                continue;
            }
            let size = align_up(t.bytes(), align);
            if size > capacity {
                return Err(Error::Tensor {
                    tensor: t.name.clone(),
                    reason: format!("{size} bytes exceed the max storage binding of {capacity}"),
                });
            }
            if pers_sizes.last().copied().unwrap_or(0) + size > capacity {
                pers_sizes.push(0);
            }
            let buf = pers_sizes.len() - 1;
            placements[i] = Placement {
                pool: Pool::Persistent,
                buffer: buf,
                offset: pers_sizes[buf],
                size: t.bytes(),
            };
            pers_sizes[buf] += size;
        }
        Ok(pers_sizes)
    }

    /// Places each alias inside its root tensor's bytes (the offset must meet the storage
    /// offset alignment); an alias has no interval of its own.
    fn place_aliases(
        b: &GraphBuilder,
        placements: &mut [Placement],
        intervals: &mut [Option<Interval>],
        align: u64,
    ) -> Result<()> {
        for (i, t) in b.tensors.iter().enumerate() {
            let Some((r, off)) = t.alias else { continue };
            let rp = placements[r.0];
            let offset = rp.offset + 4 * off as u64;
            if !offset.is_multiple_of(align) {
                return Err(Error::Tensor {
                    tensor: t.name.clone(),
                    reason: format!(
                        "alias at byte {offset} of its buffer is not a multiple of the adapter's \
                         storage offset alignment {align}"
                    ),
                });
            }
            placements[i] = Placement {
                offset,
                size: t.bytes(),
                ..rp
            };
            intervals[i] = None;
        }
        Ok(())
    }

    /// Creates the storage buffers of one pool, labelled `"{pool} {index}"`.
    fn pool_buffers(
        device: &wgpu::Device,
        pool: &str,
        sizes: &[u64],
        align: u64,
    ) -> Vec<wgpu::Buffer> {
        let usage = wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_DST
            | wgpu::BufferUsages::COPY_SRC;
        sizes
            .iter()
            .enumerate()
            .map(|(i, &s)| {
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(&format!("{pool} {i}")),
                    size: s.max(align),
                    usage,
                    mapped_at_creation: false,
                })
            })
            .collect()
    }

    /// Writes the initial contents of persistent tensors (weights, indices) to their buffers.
    fn upload_init(
        gpu: &Gpu,
        init: &HashMap<usize, Vec<u8>>,
        placements: &[Placement],
        persistent: &[wgpu::Buffer],
    ) {
        for (&i, data) in init {
            let p = placements[i];
            gpu.queue
                .write_buffer(&persistent[p.buffer], p.offset, data.as_slice());
        }
    }

    /// Texture copies of the tensors that nodes bind at texture slots: each must be a
    /// persistent tensor of its own (not an alias), initialised from its data (or zeros).
    fn texture_mirrors(gpu: &Gpu, b: &GraphBuilder) -> Result<HashMap<usize, Mirror>> {
        let mut mirrors = HashMap::new();
        for n in &b.nodes {
            for &k in n.kernel.texture_slots() {
                let Some(&t) = n.tensors.get(k) else { continue };
                if mirrors.contains_key(&t.0) || n.kernel.staged_slots().contains(&k) {
                    continue;
                }
                let info = &b.tensors[t.0];
                if info.kind != TensorKind::Persistent || info.alias.is_some() {
                    return Err(Error::node(
                        &n.name,
                        format!(
                            "binding `{}` is a texture and needs a persistent tensor of its own; \
                             `{}` is {:?}{}",
                            n.kernel.bindings()[k],
                            info.name,
                            info.kind,
                            if info.alias.is_some() {
                                " (an alias)"
                            } else {
                                ""
                            }
                        ),
                    ));
                }
                let texels = info.len().div_ceil(4);
                let rows = texture_rows(texels);
                let max = gpu.limits.max_texture_dimension_2d as usize;
                if rows > max {
                    return Err(Error::Tensor {
                        tensor: info.name.clone(),
                        reason: format!(
                            "{texels} texels need {rows} texture rows, more than the adapter's {max}"
                        ),
                    });
                }
                let mut host = vec![0u8; rows * Mirror::ROW_BYTES];
                if let Some(d) = b.init.get(&t.0) {
                    host[..d.len()].copy_from_slice(d);
                }
                let (texture, view) = Self::tensor_texture(gpu, &info.name, rows);
                Mirror::upload_rows(&texture, &gpu.queue, &host, 0, rows);
                let m = Mirror {
                    texture,
                    view,
                    host: std::sync::Mutex::new(host),
                };
                mirrors.insert(t.0, m);
            }
        }
        Ok(mirrors)
    }

    /// Texels a staged slot's copy takes: the placement's whole vec4s.
    fn staged_texels(p: &Placement) -> u64 {
        align_up(p.size, 16) / 16
    }

    /// The one staging texture that every staged slot ([`Kernel::staged_slots`]) without a
    /// weights texture binds, as tall as the largest staged tensor needs; `None` if no node
    /// stages. Nodes run in order and each copies its input just before it runs, so one
    /// texture serves all of them.
    fn staging_texture(
        gpu: &Gpu,
        b: &GraphBuilder,
        placements: &[Placement],
        mirrors: &HashMap<usize, Mirror>,
    ) -> Result<Option<(wgpu::Texture, wgpu::TextureView)>> {
        let mut rows = 0usize;
        let max = gpu.limits.max_texture_dimension_2d as usize;
        for n in &b.nodes {
            for &k in n.kernel.staged_slots() {
                let Some(&t) = n.tensors.get(k) else { continue };
                if mirrors.contains_key(&t.0) {
                    continue;
                }
                let r = texture_rows(Self::staged_texels(&placements[t.0]) as usize);
                if r > max {
                    return Err(Error::node(
                        &n.name,
                        format!(
                            "its staged input `{}` needs {r} texture rows, more than the \
                             adapter's {max}",
                            b.tensors[t.0].name
                        ),
                    ));
                }
                rows = rows.max(r);
            }
        }
        if rows == 0 {
            return Ok(None);
        }
        Ok(Some(Self::tensor_texture(gpu, "staged inputs", rows)))
    }

    /// An rgba32float texture of `rows` rows of `TEX_WIDTH` texels that kernels sample and
    /// copies fill, and its view.
    fn tensor_texture(gpu: &Gpu, label: &str, rows: usize) -> (wgpu::Texture, wgpu::TextureView) {
        let texture = gpu.device.create_texture(&wgpu::TextureDescriptor {
            label: Some(label),
            size: wgpu::Extent3d {
                width: crate::gpu::kernels::TEX_WIDTH as u32,
                height: rows as u32,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: crate::gpu::kernels::TEX_FORMAT,
            usage: wgpu::TextureUsages::STORAGE_BINDING | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        let view = texture.create_view(&wgpu::TextureViewDescriptor {
            label: Some(label),
            ..Default::default()
        });
        (texture, view)
    }

    /// One uniform buffer holds every node's params at aligned slots: the buffer, written,
    /// and each node's slot offset.
    fn upload_params(gpu: &Gpu, nodes: &[NodeDesc]) -> (wgpu::Buffer, Vec<u64>) {
        let ualign = gpu.limits.min_uniform_buffer_offset_alignment as u64;
        let mut slots = Vec::with_capacity(nodes.len());
        let mut usize_total = 0u64;
        for n in nodes {
            slots.push(usize_total);
            usize_total += align_up((n.params.len() as u64).max(16), ualign);
        }
        let params = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("node params"),
            size: usize_total.max(16),
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut bytes = vec![0u8; usize_total as usize];
        for (n, &s) in nodes.iter().zip(&slots) {
            bytes[s as usize..s as usize + n.params.len()].copy_from_slice(&n.params);
        }
        gpu.queue.write_buffer(&params, 0, &bytes);
        (params, slots)
    }

    /// Pipelines and bind groups of all nodes, under one validation error scope.
    fn compile_nodes(
        gpu: &Gpu,
        descs: &[NodeDesc],
        bindings: &Bindings,
        max_wg: u32,
    ) -> Result<Vec<CompiledNode>> {
        Self::precompile(gpu, descs);
        let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut nodes = Vec::with_capacity(descs.len());
        for (ni, n) in descs.iter().enumerate() {
            nodes.push(Self::compile_node(gpu, ni, n, bindings, max_wg)?);
        }
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::gpu("building bind groups", e));
        }
        Ok(nodes)
    }

    /// Compiles the nodes' distinct pipelines on up to 4 threads into `gpu`'s cache. On
    /// llvmpipe pipeline creation is a synchronous compile of seconds per register-tile kernel
    /// (`conv2d_slide`, `conv2d_up`: ~10 s each), most of an engine's build, and the device is
    /// `Sync` with thread-local error scopes. Errors are dropped here: the failing pipeline is
    /// not cached, so [`Self::compile_node`] compiles it again and reports it with its node.
    fn precompile(gpu: &Gpu, descs: &[NodeDesc]) {
        let mut todo: Vec<&NodeDesc> = Vec::new();
        for n in descs {
            if !todo
                .iter()
                .any(|t| t.kernel == n.kernel && t.constants == n.constants)
            {
                todo.push(n);
            }
        }
        // The slowest compiles first, so that they do not end up alone on one thread.
        todo.sort_by_key(|n| !matches!(n.kernel, Kernel::Conv2dSlide | Kernel::Conv2dUp));
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(4)
            .min(todo.len());
        if threads < 2 {
            return;
        }
        let next = std::sync::atomic::AtomicUsize::new(0);
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(|| {
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some(n) = todo.get(i) else { break };
                        let _ = gpu.pipeline(n.kernel, &n.constants);
                    }
                });
            }
        });
    }

    /// Node `ni`'s pipeline and bind group (binding 0 its params slot, 1..=n its tensors),
    /// after checking its dispatch against the adapter's `max_wg` workgroups per dimension.
    fn compile_node(
        gpu: &Gpu,
        ni: usize,
        n: &NodeDesc,
        bindings: &Bindings,
        max_wg: u32,
    ) -> Result<CompiledNode> {
        if n.workgroups.iter().any(|&w| w > max_wg) {
            return Err(Error::node(
                &n.name,
                format!(
                    "dispatch {:?} exceeds the adapter's {} workgroups per dimension",
                    n.workgroups, max_wg
                ),
            ));
        }
        let pipeline = gpu
            .pipeline(n.kernel, &n.constants)
            .map_err(|e| Error::node(&n.name, e.to_string()))?;
        let layout = gpu.layout(n.kernel);
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: bindings.params,
                offset: bindings.slots[ni],
                size: NonZeroU64::new(align_up((n.params.len() as u64).max(16), 16)),
            }),
        }];
        let mut stage = None;
        for (k, &t) in n.tensors.iter().enumerate() {
            if n.kernel.texture_slots().contains(&k) {
                let view = match (bindings.mirrors.get(&t.0), bindings.staged) {
                    (Some(m), _) => &m.view,
                    (None, Some((texture, view))) if n.kernel.staged_slots().contains(&k) => {
                        let p = &bindings.placements[t.0];
                        stage = Some(StageCopy {
                            buffer: bindings.buffer_of(p).clone(),
                            offset: p.offset,
                            texels: Self::staged_texels(p),
                            texture: texture.clone(),
                        });
                        view
                    }
                    _ => {
                        return Err(Error::node(
                            &n.name,
                            "texture binding without its texture copy",
                        ));
                    }
                };
                entries.push(wgpu::BindGroupEntry {
                    binding: 1 + k as u32,
                    resource: wgpu::BindingResource::TextureView(view),
                });
                continue;
            }
            let p = &bindings.placements[t.0];
            entries.push(wgpu::BindGroupEntry {
                binding: 1 + k as u32,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: bindings.buffer_of(p),
                    offset: p.offset,
                    // Whole vec4s: kernels that bind `array<vec4<f32>>` see every element,
                    // the last partial vec4 included (placements leave that room).
                    size: NonZeroU64::new(align_up(p.size, 16)),
                }),
            });
        }
        let bind_group = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&n.name),
            layout: &layout.0,
            entries: &entries,
        });
        Ok(CompiledNode {
            name: n.name.clone(),
            kernel: n.kernel,
            pipeline,
            bind_group,
            workgroups: n.workgroups,
            params_offset: bindings.slots[ni],
            params_len: n.params.len(),
            stage,
        })
    }

    /// Where each output lands in the readback staging buffer, and its host vector.
    fn output_slots(b: &GraphBuilder, placements: &[Placement]) -> Readback {
        let mut outputs = Vec::new();
        let mut host = HashMap::new();
        let mut staging_size = 0u64;
        for &t in &b.outputs {
            outputs.push((t, staging_size));
            staging_size += placements[t.0].size;
            host.insert(t, vec![0f32; b.tensors[t.0].len()]);
        }
        Readback {
            outputs,
            host,
            staging_size,
        }
    }

    /// The per-node timestamp query set and its resolve buffer, when profiling was asked for
    /// and the adapter has timestamps.
    fn profiler(gpu: &Gpu, opts: BuildOptions, n_nodes: usize) -> Option<Profiler> {
        if opts.profile && gpu.has_timestamps() {
            let device = &gpu.device;
            let count = (2 * n_nodes).min(wgpu::QUERY_SET_MAX_QUERIES as usize) as u32;
            let queries = device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("node timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count,
            });
            let resolve = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timestamp resolve"),
                size: count as u64 * 8,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            Some(Profiler {
                queries,
                resolve,
                nodes: count as usize / 2,
                period_ns: gpu.queue.get_timestamp_period() as f64,
            })
        } else {
            None
        }
    }

    /// The mappable buffer a run copies its outputs, then its timestamps, into for readback.
    fn staging_buffer(
        device: &wgpu::Device,
        staging_size: u64,
        profiler: Option<&Profiler>,
    ) -> wgpu::Buffer {
        let ts_bytes = profiler.map_or(0, |p| p.nodes as u64 * 16);
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback staging"),
            size: (staging_size + ts_bytes).max(16),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    fn buffer(&self, t: TensorId) -> &wgpu::Buffer {
        let p = &self.placements[t.0];
        match p.pool {
            Pool::Arena => &self.arenas[p.buffer],
            Pool::Persistent => &self.persistent[p.buffer],
        }
    }

    fn check_writable(&self, t: TensorId, offset: u64, len: u64) -> Result<()> {
        let info = self.tensors.get(t.0).ok_or_else(|| Error::Tensor {
            tensor: format!("#{}", t.0),
            reason: "no such tensor in this graph".into(),
        })?;
        if info.kind == TensorKind::Transient {
            return Err(Error::Tensor {
                tensor: info.name.clone(),
                reason: "is transient; only inputs and persistent tensors can be written".into(),
            });
        }
        if offset + len > info.bytes() || !offset.is_multiple_of(4) || !len.is_multiple_of(4) {
            return Err(Error::Tensor {
                tensor: info.name.clone(),
                reason: format!(
                    "write of {len} bytes at {offset} does not fit its {} bytes (shape {:?})",
                    info.bytes(),
                    info.shape
                ),
            });
        }
        Ok(())
    }

    /// Writes a whole f32 input or persistent tensor.
    pub fn write(&self, t: TensorId, data: &[f32]) -> Result<()> {
        let info = &self.tensors[t.0];
        if data.len() != info.len() {
            return Err(Error::Shape {
                tensor: info.name.clone(),
                expected: info.shape.clone(),
                found: vec![data.len()],
            });
        }
        self.write_bytes(t, 0, bytemuck::cast_slice(data))
    }

    /// Writes raw 4-byte words at a byte offset into an input or persistent tensor.
    pub fn write_bytes(&self, t: TensorId, offset: u64, data: &[u8]) -> Result<()> {
        self.check_writable(t, offset, data.len() as u64)?;
        let p = self.placements[t.0];
        self.queue
            .write_buffer(self.buffer(t), p.offset + offset, data);
        if let Some(m) = self.mirrors.get(&t.0).filter(|_| !data.is_empty()) {
            let mut host = m.host.lock().unwrap_or_else(|p| p.into_inner());
            let (a, e) = (offset as usize, offset as usize + data.len());
            host[a..e].copy_from_slice(data);
            let rows = (a / Mirror::ROW_BYTES, e.div_ceil(Mirror::ROW_BYTES));
            Mirror::upload_rows(
                &m.texture,
                &self.queue,
                &host,
                rows.0,
                rows.1.max(rows.0 + 1),
            );
        }
        Ok(())
    }

    /// Replaces a node's params (per-frame values such as an ego-motion transform).
    pub fn set_params<P: GpuParams>(&self, node: NodeId, params: &P) -> Result<()> {
        let n = self
            .nodes
            .get(node.0)
            .ok_or_else(|| Error::node(format!("#{}", node.0), "no such node"))?;
        let bytes = bytemuck::bytes_of(params);
        if bytes.len() != n.params_len {
            return Err(Error::node(
                &n.name,
                format!("params of {} bytes, node has {}", bytes.len(), n.params_len),
            ));
        }
        self.queue
            .write_buffer(&self.params, n.params_offset, bytes);
        Ok(())
    }

    fn encode(&self, encoder: &mut wgpu::CommandEncoder, repeats: usize) {
        match &self.profiler {
            Some(prof) if repeats == 1 => {
                for (i, n) in self.nodes.iter().enumerate() {
                    let profiled = i < prof.nodes;
                    let mut begin = profiled.then_some(2 * i as u32);
                    if let Some(s) = &n.stage {
                        // The copy is part of the node's time: an empty pass writes the
                        // node's first timestamp before it.
                        if let Some(b) = begin.take() {
                            drop(encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                                label: Some(&n.name),
                                timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                                    query_set: &prof.queries,
                                    beginning_of_pass_write_index: Some(b),
                                    end_of_pass_write_index: None,
                                }),
                            }));
                        }
                        s.encode(encoder);
                    }
                    let tw = profiled.then(|| wgpu::ComputePassTimestampWrites {
                        query_set: &prof.queries,
                        beginning_of_pass_write_index: begin,
                        end_of_pass_write_index: Some(2 * i as u32 + 1),
                    });
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(&n.name),
                        timestamp_writes: tw,
                    });
                    pass.set_pipeline(&n.pipeline);
                    pass.set_bind_group(0, &n.bind_group, &[]);
                    let [x, y, z] = n.workgroups;
                    pass.dispatch_workgroups(x, y, z);
                }
            }
            _ => {
                // One pass, split only where a node's staged input is copied (a copy cannot
                // be recorded inside a compute pass).
                let begin = |encoder: &mut wgpu::CommandEncoder| {
                    encoder
                        .begin_compute_pass(&wgpu::ComputePassDescriptor {
                            label: Some("frame"),
                            timestamp_writes: None,
                        })
                        .forget_lifetime()
                };
                let mut pass = begin(encoder);
                for _ in 0..repeats {
                    for n in &self.nodes {
                        if let Some(s) = &n.stage {
                            drop(pass);
                            s.encode(encoder);
                            pass = begin(encoder);
                        }
                        pass.set_pipeline(&n.pipeline);
                        pass.set_bind_group(0, &n.bind_group, &[]);
                        let [x, y, z] = n.workgroups;
                        pass.dispatch_workgroups(x, y, z);
                    }
                }
            }
        }
    }

    fn take_error(&self, context: &str) -> Result<()> {
        if let Some(e) = self.errors.take() {
            return Err(Error::gpu(context, e));
        }
        Ok(())
    }

    /// Bounds how long [`Graph::run`] waits for the GPU and the readback: past `deadline` it
    /// returns [`Error::Timeout`] (the frame's results are then lost and the graph's staging
    /// buffer stays pending: rebuild the graph). `None` waits as long as it takes.
    pub fn set_deadline(&mut self, deadline: Option<std::time::Duration>) {
        self.deadline = deadline;
    }

    /// Runs one frame: all nodes in one encoder, one submit, one readback of the outputs.
    pub fn run(&mut self) -> Result<()> {
        let t_start = std::time::Instant::now();
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("frame"),
            });
        self.encode(&mut encoder, 1);
        for &(t, off) in &self.outputs {
            let p = self.placements[t.0];
            encoder.copy_buffer_to_buffer(self.buffer(t), p.offset, &self.staging, off, p.size);
        }
        if let Some(prof) = &self.profiler {
            encoder.resolve_query_set(&prof.queries, 0..(2 * prof.nodes) as u32, &prof.resolve, 0);
            encoder.copy_buffer_to_buffer(
                &prof.resolve,
                0,
                &self.staging,
                self.staging_size,
                prof.nodes as u64 * 16,
            );
        }
        self.queue.submit(Some(encoder.finish()));
        let t_submit = std::time::Instant::now();
        let slice = self.staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        let wait = wgpu::PollType::Wait {
            submission_index: None,
            timeout: self.deadline,
        };
        self.device.poll(wait).map_err(|e| match e {
            wgpu::PollError::Timeout => Error::Timeout {
                what: "the frame's GPU work and readback".into(),
                ms: self.deadline.map_or(0.0, |d| d.as_secs_f64() * 1e3),
            },
            e => Error::gpu("waiting for the frame", e),
        })?;
        self.take_error("frame")?;
        let t_done = std::time::Instant::now();
        rx.recv()
            .map_err(|e| Error::gpu("readback", e))?
            .map_err(|e| Error::gpu("readback map", e))?;
        {
            let view = slice
                .get_mapped_range()
                .map_err(|e| Error::gpu("readback view", e))?;
            for &(t, off) in &self.outputs {
                let n = self.tensors[t.0].len();
                let src: &[f32] = bytemuck::cast_slice(&view[off as usize..off as usize + 4 * n]);
                if let Some(h) = self.host.get_mut(&t) {
                    h.copy_from_slice(src);
                }
            }
            if let Some(prof) = &self.profiler {
                let ts: &[u64] = bytemuck::cast_slice(
                    &view[self.staging_size as usize..self.staging_size as usize + prof.nodes * 16],
                );
                self.timings.clear();
                for (i, n) in self.nodes.iter().take(prof.nodes).enumerate() {
                    let dt = ts[2 * i + 1].saturating_sub(ts[2 * i]) as f64 * prof.period_ns;
                    self.timings.push(NodeTiming {
                        name: n.name.clone(),
                        kernel: format!("{:?}", n.kernel),
                        ms: dt / 1e6,
                    });
                }
            }
        }
        self.staging.unmap();
        let ms = |a: std::time::Instant, b: std::time::Instant| (b - a).as_secs_f64() * 1e3;
        self.run_times = RunTimes {
            encode_ms: ms(t_start, t_submit),
            wait_ms: ms(t_submit, t_done),
            readback_ms: ms(t_done, std::time::Instant::now()),
        };
        Ok(())
    }

    /// Host phases of the last [`Graph::run`].
    pub fn run_times(&self) -> RunTimes {
        self.run_times
    }

    /// Encodes the whole graph `repeats` times in one pass, submits and waits; no readback.
    /// Used by benchmarks to amortise the submit cost.
    pub fn run_repeated(&mut self, repeats: usize) -> Result<std::time::Duration> {
        let t0 = std::time::Instant::now();
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("repeated"),
            });
        self.encode(&mut encoder, repeats.max(1));
        self.queue.submit(Some(encoder.finish()));
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::gpu("waiting for the frame", e))?;
        self.take_error("repeated run")?;
        Ok(t0.elapsed())
    }

    /// Host copy of an output after the last `run`.
    pub fn read(&self, t: TensorId) -> Result<&[f32]> {
        self.host
            .get(&t)
            .map(|v| v.as_slice())
            .ok_or_else(|| Error::Tensor {
                tensor: self.tensors[t.0].name.clone(),
                reason: "is not a declared output of this graph".into(),
            })
    }

    /// Per-node GPU times of the last frame (empty unless built with `profile` on an adapter
    /// with TIMESTAMP_QUERY).
    pub fn timings(&self) -> &[NodeTiming] {
        &self.timings
    }

    /// Every tensor's declaration, indexed by [`TensorId`].
    pub fn tensors(&self) -> &[TensorInfo] {
        &self.tensors
    }
    /// Every tensor's placement, indexed by [`TensorId`] (aliases lie inside their root's bytes).
    pub fn placements(&self) -> &[Placement] {
        &self.placements
    }
    /// Every tensor's live interval, indexed by [`TensorId`]; `None` for persistent tensors and for
    /// transient aliases (which live with their root).
    pub fn intervals(&self) -> &[Option<Interval>] {
        &self.intervals
    }

    /// The first two distinct tensors (aliases excluded: they share their root's bytes by
    /// design) that are live at once and share bytes; `None` for a correct placement.
    pub fn live_overlap(&self) -> Option<(String, String)> {
        let roots: Vec<usize> = (0..self.tensors.len())
            .filter(|&i| self.tensors[i].alias.is_none())
            .collect();
        let pl: Vec<Placement> = roots.iter().map(|&i| self.placements[i]).collect();
        let iv: Vec<Option<Interval>> = roots.iter().map(|&i| self.intervals[i]).collect();
        find_live_overlap(&pl, &iv).map(|(a, b)| {
            (
                self.tensors[roots[a]].name.clone(),
                self.tensors[roots[b]].name.clone(),
            )
        })
    }
    /// Node names in dispatch order.
    pub fn node_names(&self) -> impl Iterator<Item = &str> {
        self.nodes.iter().map(|n| n.name.as_str())
    }

    /// Test hook (fault injection): destroys the readback buffer, so the next `run` fails the
    /// way a failed `map_async` does.
    #[doc(hidden)]
    pub fn inject_map_failure(&self) {
        self.staging.destroy();
    }

    /// Bytes of GPU memory held: (arena, persistent).
    pub fn memory_bytes(&self) -> (u64, u64) {
        (
            self.arenas.iter().map(|b| b.size()).sum(),
            self.persistent.iter().map(|b| b.size()).sum(),
        )
    }
}
