//! Fuzz target: the dataset sample reader. The first byte picks the parser: 0 = dataset.json,
//! 1 = sequence.json and then every sample built from it (poses, expert future, route), 2 = a
//! label PNG on the default 128 x 128 grid.
#![no_main]
use std::path::Path;

use ivmp::data::{DatasetMeta, Sequence, SequenceMeta, decode_labels};
use ivmp::sim::{DEFAULT_GRID, LabelMaps};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let p = Path::new("fuzz");
    match mode % 3 {
        0 => {
            let _ = DatasetMeta::parse(rest, p);
        }
        1 => {
            if let Ok(meta) = SequenceMeta::parse(rest, p) {
                let seq = Sequence {
                    dir: p.to_path_buf(),
                    meta,
                    grid: DEFAULT_GRID,
                    width: 16,
                    height: 8,
                };
                for j in 0..seq.num_samples() {
                    let labels = LabelMaps {
                        steps: 11,
                        rows: 1,
                        cols: 1,
                        bits: vec![0; 11],
                    };
                    let _ = seq.sample_with_labels(j, labels);
                }
            }
        }
        _ => {
            let _ = decode_labels(rest, &DEFAULT_GRID, p);
        }
    }
});
