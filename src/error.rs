//! The library's one error type: every failure names what is wrong (tensor, node, shape, file).

use std::path::PathBuf;

/// Everything the library can fail with. Binaries wrap it in `anyhow`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// wgpu enumerated no adapter at all (no Vulkan / Metal / DX12 driver).
    #[error(
        "no GPU adapter found{hint}. On Debian/Ubuntu install the software renderer: \
         `apt-get install -y mesa-vulkan-drivers libvulkan1`"
    )]
    NoAdapter {
        /// Detail appended to the message (what was enumerated).
        hint: String,
    },

    /// No adapter's name contains the requested substring (`GpuOptions::adapter` or
    /// `IVMP_ADAPTER`).
    #[error("no adapter matches {wanted:?}; available: {available}")]
    AdapterNotFound {
        /// The requested substring.
        wanted: String,
        /// The names of the adapters found, comma-separated.
        available: String,
    },

    /// The adapter refused to open a device with the requested limits and features.
    #[error("requesting a device from adapter {adapter:?} failed: {reason}")]
    Device {
        /// Name of the adapter.
        adapter: String,
        /// wgpu's error.
        reason: String,
    },

    /// The GPU did not finish a frame within the deadline (`EngineOptions::readback_timeout`).
    /// From `Engine::step` it leaves the engine refusing frames until `recover`.
    #[error("timed out after {ms} ms waiting for {what}")]
    Timeout {
        /// What was waited for.
        what: String,
        /// The deadline (ms).
        ms: f64,
    },

    /// A wgpu failure: shader or pipeline validation, device loss, a failed submit or
    /// readback. From `Engine::step` it leaves the engine refusing frames until `recover`.
    #[error("GPU error in {context}: {reason}")]
    Gpu {
        /// What was being done (a shader, a pipeline, "frame", "readback", ..).
        context: String,
        /// wgpu's error, or the first error it reported outside an error scope.
        reason: String,
    },

    /// A graph node was declared wrongly (binding count, unknown tensor, zero workgroups, a
    /// view whose shape does not fit the op, bad layer parameters).
    #[error("graph node {node:?}: {reason}")]
    Node {
        /// Name of the node.
        node: String,
        /// What is wrong.
        reason: String,
    },

    /// Data for a tensor or weight has the wrong size.
    #[error("tensor {tensor:?}: expected shape {expected:?}, found {found:?}")]
    Shape {
        /// Name of the tensor (or weight).
        tensor: String,
        /// The shape it must have.
        expected: Vec<usize>,
        /// What was given: often only the element count (a one-entry vector).
        found: Vec<usize>,
    },

    /// A tensor cannot be declared, placed, written or read as asked (a duplicate name, an
    /// empty shape, an alias outside its parent, a write to a transient, a read of a tensor that
    /// is no output), or a weight tensor is missing or holds a non-finite value.
    #[error("tensor {tensor:?}: {reason}")]
    Tensor {
        /// Name of the tensor (`#id` when only the id is known).
        tensor: String,
        /// What is wrong.
        reason: String,
    },

    /// An invalid argument or setting, including malformed input to `Engine::step` (the name
    /// is the field, e.g. `ego.speed`, `images`, `route.lane_width`).
    #[error("invalid parameter {name}: {reason}")]
    Param {
        /// The parameter or input field.
        name: String,
        /// What is wrong, with the value found.
        reason: String,
    },

    /// A camera rig fails `Rig::validate`.
    #[error("camera rig, camera {camera}, field {field}: {reason}")]
    Rig {
        /// Name of the camera (`-` for the camera list itself).
        camera: String,
        /// The field, e.g. `intrinsics.fx`.
        field: String,
        /// What is wrong, with the value found.
        reason: String,
    },

    /// A file's contents are invalid (weights, rig JSON, data set files).
    #[error("{path}: {reason}")]
    File {
        /// The file (or a label such as `<embedded weights/...>`).
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },

    /// A nuScenes table file is absent.
    #[error("nuScenes table missing: {path}")]
    NuscenesMissingTable {
        /// The table file expected.
        path: PathBuf,
    },

    /// A nuScenes record refers to a token that no record of the target table has.
    #[error(
        "nuScenes table {table}, record {record}: field {field} = {token:?} resolves to no record of {target}"
    )]
    NuscenesForeignKey {
        /// Table of the referring record.
        table: String,
        /// Token of the referring record.
        record: String,
        /// The foreign-key field.
        field: String,
        /// The token it holds.
        token: String,
        /// The table it should resolve in.
        target: String,
    },

    /// An image file that a nuScenes sample refers to is absent.
    #[error("nuScenes image missing: {path}")]
    NuscenesMissingImage {
        /// The image file expected.
        path: PathBuf,
    },

    /// A nuScenes sample lacks a key frame for one of the six cameras.
    #[error("nuScenes sample {sample}: camera {camera} has no key frame")]
    NuscenesMissingCamera {
        /// The camera channel, e.g. `CAM_BACK`.
        camera: String,
        /// Token of the sample.
        sample: String,
    },

    /// Any other problem with a nuScenes data set.
    #[error("nuScenes: {reason}")]
    Nuscenes {
        /// What is wrong.
        reason: String,
    },

    /// Reading or writing a file failed.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
}

/// The library's result type: `Result<T, Error>`.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn node(node: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Node {
            node: node.into(),
            reason: reason.into(),
        }
    }
    pub(crate) fn param(name: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Param {
            name: name.into(),
            reason: reason.into(),
        }
    }
    pub(crate) fn gpu(context: impl Into<String>, reason: impl std::fmt::Display) -> Self {
        Error::Gpu {
            context: context.into(),
            reason: reason.to_string(),
        }
    }
}
