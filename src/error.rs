//! The library's one error type: every failure names what is wrong (tensor, node, shape, file).

use std::path::PathBuf;

/// Everything the library can fail with. Binaries wrap it in `anyhow`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(
        "no GPU adapter found{hint}. On Debian/Ubuntu install the software renderer: \
         `apt-get install -y mesa-vulkan-drivers libvulkan1`"
    )]
    NoAdapter { hint: String },

    #[error("no adapter matches {wanted:?}; available: {available}")]
    AdapterNotFound { wanted: String, available: String },

    #[error("requesting a device from adapter {adapter:?} failed: {reason}")]
    Device { adapter: String, reason: String },

    #[error("GPU error in {context}: {reason}")]
    Gpu { context: String, reason: String },

    #[error("graph node {node:?}: {reason}")]
    Node { node: String, reason: String },

    #[error("tensor {tensor:?}: expected shape {expected:?}, found {found:?}")]
    Shape {
        tensor: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },

    #[error("tensor {tensor:?}: {reason}")]
    Tensor { tensor: String, reason: String },

    #[error("invalid parameter {name}: {reason}")]
    Param { name: String, reason: String },

    #[error("camera rig, camera {camera}, field {field}: {reason}")]
    Rig {
        camera: String,
        field: String,
        reason: String,
    },

    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },

    #[error("nuScenes table missing: {path}")]
    NuscenesMissingTable { path: PathBuf },

    #[error(
        "nuScenes table {table}, record {record}: field {field} = {token:?} resolves to no record of {target}"
    )]
    NuscenesForeignKey {
        table: String,
        record: String,
        field: String,
        token: String,
        target: String,
    },

    #[error("nuScenes image missing: {path}")]
    NuscenesMissingImage { path: PathBuf },

    #[error("nuScenes sample {sample}: camera {camera} has no key frame")]
    NuscenesMissingCamera { camera: String, sample: String },

    #[error("nuScenes: {reason}")]
    Nuscenes { reason: String },

    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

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
