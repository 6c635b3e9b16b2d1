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

/// Holds a kernel's table row (`kernels.rs`) against naga's view of its entry point: every
/// resource the entry point uses sits at a binding the row declares (0: a uniform of the row's
/// params struct; 1..=n: read-write storage named as in the row), and every declared storage
/// binding exists in the family's source under that name and number.
pub fn check_bindings(kernel: crate::gpu::Kernel) -> Result<(), String> {
    let family = kernel.family();
    check_binding_row(
        family.source(),
        family.name(),
        kernel.entry(),
        kernel.params_struct(),
        kernel.bindings(),
        kernel.texture_slots(),
    )
    .and_then(|()| {
        check_workgroup_row(
            family.source(),
            family.name(),
            kernel.entry(),
            kernel.workgroup(),
        )
    })
    .map_err(|e| format!("{kernel:?}: {e}"))
}

/// Holds a table row's workgroup size against the entry point's `@workgroup_size` as naga
/// reports it: the same three literals, or the single named override constant.
pub fn check_workgroup_row(
    source: &str,
    family: &str,
    entry: &str,
    wg: crate::gpu::kernels::Wg,
) -> Result<(), String> {
    use crate::gpu::kernels::Wg;
    use wgpu::naga;
    let module = naga::front::wgsl::parse_str(source)
        .map_err(|e| format!("{family}.wgsl does not parse: {e}"))?;
    let ep = module
        .entry_points
        .iter()
        .find(|e| e.name == entry)
        .ok_or_else(|| format!("no entry point {entry}"))?;
    let named = |h: naga::Handle<naga::Expression>| match module.global_expressions[h] {
        naga::Expression::Override(o) => module.overrides[o].name.clone(),
        _ => None,
    };
    let found = match ep.workgroup_size_overrides {
        None => Wg::Fixed(ep.workgroup_size),
        Some([Some(x), None, None]) => match named(x) {
            Some(name) if matches!(wg, Wg::Override(n) if n == name) => return Ok(()),
            Some(name) => {
                return Err(format!(
                    "{entry} has @workgroup_size({name}), the table says {wg:?}"
                ));
            }
            None => {
                return Err(format!(
                    "{entry}'s workgroup size is an expression, not one override"
                ));
            }
        },
        Some(_) => {
            return Err(format!(
                "{entry}'s workgroup size mixes overrides and literals"
            ));
        }
    };
    if found != wg {
        return Err(format!("{entry} has {found:?}, the table says {wg:?}"));
    }
    Ok(())
}

/// [`check_bindings`] for an explicit row (entry point, params struct, storage names) of a
/// WGSL source.
pub fn check_binding_row(
    source: &str,
    family: &str,
    entry: &str,
    params: &str,
    names: &[&str],
    textures: &[usize],
) -> Result<(), String> {
    use wgpu::naga;
    let module = naga::front::wgsl::parse_str(source)
        .map_err(|e| format!("{family}.wgsl does not parse: {e}"))?;
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .map_err(|e| format!("{family}.wgsl does not validate: {e:?}"))?;
    let ep = module
        .entry_points
        .iter()
        .position(|e| e.name == entry)
        .ok_or_else(|| format!("no entry point {entry}"))?;
    let uses = info.get_entry_point(ep);
    let at = |b: u32| {
        module.global_variables.iter().find(|(_, g)| {
            g.binding
                .as_ref()
                .is_some_and(|r| r.group == 0 && r.binding == b)
                && g.name.as_deref() == names.get(b as usize - 1).copied()
        })
    };
    for (i, name) in names.iter().enumerate() {
        let b = i as u32 + 1;
        let Some((_, g)) = at(b) else {
            return Err(format!(
                "no global `{name}` at @binding({b}) in {family}.wgsl"
            ));
        };
        if textures.contains(&i) {
            let read_only_rgba32f = matches!(
                module.types[g.ty].inner,
                naga::TypeInner::Image {
                    dim: naga::ImageDimension::D2,
                    arrayed: false,
                    class: naga::ImageClass::Storage {
                        format: naga::StorageFormat::Rgba32Float,
                        access,
                    },
                } if access == naga::StorageAccess::LOAD
            );
            if !read_only_rgba32f {
                return Err(format!(
                    "`{name}` is not a texture_storage_2d<rgba32float, read>"
                ));
            }
        } else if !matches!(g.space, naga::AddressSpace::Storage { .. }) {
            return Err(format!("`{name}` is not a storage buffer"));
        }
    }
    for (h, g) in module.global_variables.iter() {
        let Some(r) = &g.binding else { continue };
        if uses[h].is_empty() {
            continue;
        }
        let name = g.name.clone().unwrap_or_default();
        if r.group != 0 {
            return Err(format!("`{name}` is in group {}", r.group));
        }
        if r.binding == 0 {
            let ty = module.types[g.ty].name.as_deref();
            if g.space != naga::AddressSpace::Uniform || ty != Some(params) {
                return Err(format!("binding 0 `{name}` is not a uniform {params}"));
            }
        } else if names.get(r.binding as usize - 1) != Some(&name.as_str()) {
            return Err(format!(
                "{entry} uses `{name}` at @binding({}), the table says {:?}",
                r.binding,
                names.get(r.binding as usize - 1)
            ));
        }
    }
    Ok(())
}
