//! Uniform params structs shared by Rust and WGSL, and the check that their `#[repr(C)]`
//! layout equals what naga computes for the WGSL struct of the same name.

use crate::gpu::kernels::Family;

/// A `#[repr(C)]` struct uploaded as a kernel's binding-0 uniform.
pub trait GpuParams: bytemuck::Pod {
    /// Name of the WGSL struct it mirrors.
    const WGSL_NAME: &'static str;
    /// (field name, byte offset) in declaration order.
    fn fields() -> Vec<(&'static str, usize)>;
}

/// Declares a params struct of 4-byte scalars with its `GpuParams` impl.
#[macro_export]
macro_rules! gpu_params {
    ($(#[$m:meta])* pub struct $name:ident { $($(#[$fm:meta])* pub $field:ident : $ty:ty),* $(,)? }) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
        pub struct $name { $($(#[$fm])* pub $field: $ty),* }
        impl $crate::gpu::params::GpuParams for $name {
            const WGSL_NAME: &'static str = stringify!($name);
            fn fields() -> Vec<(&'static str, usize)> {
                vec![$((stringify!($field), std::mem::offset_of!($name, $field))),*]
            }
        }
    };
}

/// Compares the Rust layout of `P` with naga's layout of the WGSL struct `P::WGSL_NAME` in the
/// family's source: member names, offsets and total size must all agree.
pub fn check_layout<P: GpuParams>(family: Family) -> Result<(), String> {
    let module = wgpu::naga::front::wgsl::parse_str(family.source())
        .map_err(|e| format!("{}.wgsl does not parse: {e}", family.name()))?;
    let ty = module
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(P::WGSL_NAME))
        .map(|(_, t)| t)
        .ok_or_else(|| {
            format!(
                "struct {} not found in {}.wgsl",
                P::WGSL_NAME,
                family.name()
            )
        })?;
    let wgpu::naga::TypeInner::Struct { members, span } = &ty.inner else {
        return Err(format!("{} is not a struct", P::WGSL_NAME));
    };
    let rust = P::fields();
    let wgsl: Vec<(String, usize)> = members
        .iter()
        .map(|m| (m.name.clone().unwrap_or_default(), m.offset as usize))
        .collect();
    let rust_owned: Vec<(String, usize)> = rust.iter().map(|(n, o)| (n.to_string(), *o)).collect();
    if rust_owned != wgsl {
        return Err(format!(
            "{}: Rust fields {:?} != WGSL members {:?}",
            P::WGSL_NAME,
            rust_owned,
            wgsl
        ));
    }
    if *span as usize != std::mem::size_of::<P>() {
        return Err(format!(
            "{}: Rust size {} != WGSL size {}",
            P::WGSL_NAME,
            std::mem::size_of::<P>(),
            span
        ));
    }
    Ok(())
}
