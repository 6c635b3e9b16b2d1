//! Fuzz target: the nuScenes table reader. First byte 0: the 13 tables as one JSON object
//! (record parsing + every foreign key); 1: a map expansion JSON (nodes, lines, polygons,
//! drivable areas, dividers, with its own token checks).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    if mode % 2 == 0 {
        let _ = ivmp::data::nuscenes::parse_tables(rest);
    } else {
        let _ = ivmp::data::nuscenes::import::MapLayers::parse(rest, std::path::Path::new("fuzz-map.json"));
    }
});
