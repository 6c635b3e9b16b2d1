//! Fuzz target: the safetensors weight loader (header length and JSON, offsets, dtypes, shapes,
//! metadata, the schema check). Any input must give Ok or a typed error, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = ivmp::model::weights::Weights::from_bytes(data, std::path::Path::new("fuzz.safetensors"));
});
