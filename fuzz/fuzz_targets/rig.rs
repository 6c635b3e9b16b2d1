//! Fuzz target: the camera rig JSON (`rig.json`: intrinsics, extrinsics, image size).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(s) = std::str::from_utf8(data) {
        let _ = ivmp::geometry::rig::Rig::from_json_str(s, std::path::Path::new("fuzz-rig.json"));
    }
});
