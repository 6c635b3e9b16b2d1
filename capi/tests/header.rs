//! `include/ivmp.h` and the Rust side agree: every function the header declares is exported,
//! the constants and enum values match, and each `#[repr(C)]` struct has the size, alignment and
//! field offsets and sizes the C compiler gives its declaration (compiled with `cc`, or `$CC`).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::mem::{align_of, offset_of, size_of};
use std::path::{Path, PathBuf};
use std::process::Command;

use ivmp::*;

fn header_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("include/ivmp.h")
}

/// The header without its comments.
fn header() -> String {
    let text = std::fs::read_to_string(header_path()).unwrap();
    let mut out = String::new();
    let mut rest = text.as_str();
    while let Some(i) = rest.find("/*") {
        out.push_str(&rest[..i]);
        let j = rest[i..].find("*/").expect("unterminated comment") + i + 2;
        rest = &rest[j..];
    }
    out.push_str(rest);
    out
}

/// Names `ivmp_*` directly followed by `(`: the declared functions.
fn declared_functions(h: &str) -> Vec<String> {
    let b = h.as_bytes();
    let mut names = Vec::new();
    let mut i = 0;
    while let Some(k) = h[i..].find("ivmp_") {
        let start = i + k;
        let mut end = start;
        while end < b.len() && (b[end].is_ascii_alphanumeric() || b[end] == b'_') {
            end += 1;
        }
        let preceded = start > 0 && (b[start - 1].is_ascii_alphanumeric() || b[start - 1] == b'_');
        let mut p = end;
        while p < b.len() && b[p].is_ascii_whitespace() {
            p += 1;
        }
        if !preceded && p < b.len() && b[p] == b'(' {
            names.push(h[start..end].to_string());
        }
        i = end;
    }
    names
}

/// Every exported function, as the test sees it through the Rust items (a missing or renamed
/// one does not compile).
fn exported() -> Vec<(&'static str, *const ())> {
    vec![
        ("ivmp_engine_create", ivmp_engine_create as *const ()),
        ("ivmp_engine_step", ivmp_engine_step as *const ()),
        ("ivmp_engine_maps_len", ivmp_engine_maps_len as *const ()),
        ("ivmp_engine_reset", ivmp_engine_reset as *const ()),
        ("ivmp_engine_recover", ivmp_engine_recover as *const ()),
        ("ivmp_engine_destroy", ivmp_engine_destroy as *const ()),
        ("ivmp_last_error", ivmp_last_error as *const ()),
        ("ivmp_version", ivmp_version as *const ()),
    ]
}

#[test]
fn every_declared_function_is_exported_and_every_export_declared() {
    let mut declared = declared_functions(&header());
    declared.sort();
    let mut ours: Vec<String> = exported().iter().map(|(n, _)| n.to_string()).collect();
    ours.sort();
    assert_eq!(
        declared, ours,
        "header functions vs exported Rust functions"
    );
    assert!(exported().iter().all(|(_, p)| !p.is_null()));
}

#[test]
fn constants_and_enum_values_match() {
    let h = header();
    let mut defines = BTreeMap::new();
    for line in h.lines() {
        let mut w = line.split_whitespace();
        if w.next() == Some("#define")
            && let (Some(name), Some(value)) = (w.next(), w.next())
        {
            defines.insert(name.to_string(), value.to_string());
        }
    }
    let num = |n: &str| -> usize { defines[n].parse().unwrap() };
    assert_eq!(num("IVMP_CAMERAS"), IVMP_CAMERAS);
    assert_eq!(num("IVMP_PLAN_STEPS"), IVMP_PLAN_STEPS);
    assert_eq!(num("IVMP_MAP_STEPS"), IVMP_MAP_STEPS);
    assert_eq!(num("IVMP_MAP_CHANNELS"), IVMP_MAP_CHANNELS);
    assert_eq!(defines["IVMP_VERSION"], format!("\"{IVMP_VERSION}\""));
    let cams = [
        "IVMP_CAM_FRONT",
        "IVMP_CAM_FRONT_LEFT",
        "IVMP_CAM_FRONT_RIGHT",
        "IVMP_CAM_BACK",
        "IVMP_CAM_BACK_LEFT",
        "IVMP_CAM_BACK_RIGHT",
    ];
    for (i, c) in cams.iter().enumerate() {
        assert_eq!(num(c), i, "{c}");
    }

    // Enumerators `IVMP_X = n` in the header.
    let mut enums = BTreeMap::new();
    for line in h.lines() {
        let t = line.trim().trim_end_matches(',');
        if let Some((name, value)) = t.split_once('=')
            && name.trim().starts_with("IVMP_")
        {
            enums.insert(
                name.trim().to_string(),
                value.trim().parse::<i64>().unwrap(),
            );
        }
    }
    use ivmp_fallback_code::*;
    use ivmp_status::*;
    let statuses = [
        ("IVMP_OK", IVMP_OK),
        ("IVMP_ERR_INVALID_ARGUMENT", IVMP_ERR_INVALID_ARGUMENT),
        ("IVMP_ERR_BAD_INPUT", IVMP_ERR_BAD_INPUT),
        ("IVMP_ERR_GPU", IVMP_ERR_GPU),
        ("IVMP_ERR_IO", IVMP_ERR_IO),
        ("IVMP_ERR_INTERNAL", IVMP_ERR_INTERNAL),
    ];
    let fallbacks = [
        ("IVMP_FALLBACK_NONE", IVMP_FALLBACK_NONE),
        (
            "IVMP_FALLBACK_NON_FINITE_MAPS",
            IVMP_FALLBACK_NON_FINITE_MAPS,
        ),
        (
            "IVMP_FALLBACK_NO_FEASIBLE_SAMPLE",
            IVMP_FALLBACK_NO_FEASIBLE_SAMPLE,
        ),
        ("IVMP_FALLBACK_ALL_BLOCKED", IVMP_FALLBACK_ALL_BLOCKED),
        (
            "IVMP_FALLBACK_COST_ABOVE_THRESHOLD",
            IVMP_FALLBACK_COST_ABOVE_THRESHOLD,
        ),
        ("IVMP_FALLBACK_CAMERA_DROPPED", IVMP_FALLBACK_CAMERA_DROPPED),
    ];
    let mut ours = BTreeMap::new();
    for (n, v) in statuses {
        ours.insert(n.to_string(), v as i64);
    }
    for (n, v) in fallbacks {
        ours.insert(n.to_string(), v as i64);
    }
    assert_eq!(enums, ours, "enumerators: header vs Rust");
}

/// `size_of` the field `f` selects.
fn field_size<T, F>(_: impl Fn(&T) -> &F) -> usize {
    size_of::<F>()
}

/// (type, size, align, [(field, offset, size)]) of the Rust side, and the C program printing
/// the same for the header's declarations.
macro_rules! layouts {
    ($($ty:ident { $($field:ident),* $(,)? })*) => {{
        let rust: Vec<(String, usize, usize, Vec<(String, usize, usize)>)> = vec![$(
            (
                stringify!($ty).to_string(),
                size_of::<$ty>(),
                align_of::<$ty>(),
                vec![$((
                    stringify!($field).to_string(),
                    offset_of!($ty, $field),
                    field_size(|s: &$ty| &s.$field),
                )),*],
            )
        ),*];
        // Alignment in C99 (no _Alignof): the offset of the member after a char.
        let mut c = String::from(
            "#include <stdio.h>\n#include <stddef.h>\n#include \"ivmp.h\"\n",
        );
        $(
            c.push_str(&format!("struct align_{0} {{ char c; {0} t; }};\n", stringify!($ty)));
        )*
        c.push_str("int main(void) {\n");
        $(
            c.push_str(&format!(
                "  printf(\"{0} %zu %zu\\n\", sizeof({0}), offsetof(struct align_{0}, t));\n",
                stringify!($ty)
            ));
            $(
                c.push_str(&format!(
                    "  printf(\"{0}.{1} %zu %zu\\n\", offsetof({0}, {1}), sizeof((({0} *)0)->{1}));\n",
                    stringify!($ty),
                    stringify!($field)
                ));
            )*
        )*
        c.push_str("  return 0;\n}\n");
        (rust, c)
    }};
}

#[test]
fn struct_layouts_match_the_c_compiler() {
    let (rust, c_src) = layouts! {
        ivmp_options { weights_path, image_width, image_height, adapter, profile }
        ivmp_pose { x, y, yaw }
        ivmp_motion { curvature, speed, accel }
        ivmp_route { xy, points, lane_width, lanes_left, lanes_right, speed }
        ivmp_frame { images, image_len, stamp, ego_pose, ego_motion, route }
        ivmp_state { x, y, heading, curvature, speed, accel }
        ivmp_cost_terms {
            total, vehicle, pedestrian, non_drivable, route, lane_change, comfort_lon,
            comfort_lat, comfort_jerk, comfort_curvature, max_obstacle_p, feasible
        }
        ivmp_fallback { code, non_finite_count, p_block, best_cost, threshold, camera, frames }
        ivmp_timing {
            validate_ms, upload_ms, encode_ms, gpu_ms, readback_ms, output_ms, wall_ms,
            profiled_gpu_ms, profiled_nodes
        }
        ivmp_plan { states, explanation, fallback, reused_cameras, timing }
        ivmp_status {}
        ivmp_fallback_code {}
    };
    // The C compiler is the linker Rust uses on this platform, so it is present.
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("ivmp-capi-layout");
    std::fs::create_dir_all(&dir).unwrap();
    let src = dir.join("layout.c");
    let exe = dir.join("layout");
    std::fs::write(&src, c_src).unwrap();
    let include = Path::new(env!("CARGO_MANIFEST_DIR")).join("include");
    let built = Command::new(&cc)
        .args(["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"])
        .arg("-I")
        .arg(&include)
        .arg(&src)
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| panic!("running {cc}: {e}"));
    assert!(
        built.status.success(),
        "{cc} failed on the header:\n{}",
        String::from_utf8_lossy(&built.stderr)
    );
    let run = Command::new(&exe).output().unwrap();
    assert!(run.status.success());
    let c_out = String::from_utf8(run.stdout).unwrap();
    let mut want = String::new();
    for (ty, size, align, fields) in &rust {
        want.push_str(&format!("{ty} {size} {align}\n"));
        for (f, off, size) in fields {
            want.push_str(&format!("{ty}.{f} {off} {size}\n"));
        }
    }
    let differ: Vec<(&str, &str)> = c_out
        .lines()
        .zip(want.lines())
        .filter(|(c, r)| c != r)
        .collect();
    assert!(
        differ.is_empty() && c_out.lines().count() == want.lines().count(),
        "(C, Rust) lines that differ (type size align / type.field offset size): {differ:?}"
    );
}

#[test]
fn the_version_is_the_headers() {
    // SAFETY: ivmp_version returns a static NUL-terminated string.
    let v = unsafe { std::ffi::CStr::from_ptr(ivmp_version()) };
    assert_eq!(v.to_str().unwrap(), IVMP_VERSION);
}
