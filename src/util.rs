//! Small deterministic helpers: a seeded PRNG (SplitMix64) for tests, weights and sampling,
//! medians for benchmarks, and safetensors bytes with a canonical header.

/// SplitMix64: tiny, fast, and the same sequence on every platform.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    /// A generator whose sequence is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    /// The next 64 uniformly distributed bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.f32()
    }
    /// Uniform integer in [lo, hi] (inclusive).
    pub fn int(&mut self, lo: usize, hi: usize) -> usize {
        lo + (self.next_u64() % (hi - lo + 1) as u64) as usize
    }
    /// `n` values uniform in [lo, hi).
    pub fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.range(lo, hi)).collect()
    }
}

/// The sample at quantile `q` (nearest rank, 0..=1); NaN for no samples.
pub fn percentile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

/// Median (mean of the two middle values for even lengths); NaN for no samples.
pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let n = s.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// FNV-1a, 64 bit: the hash of weights files and of frame outputs (stable across runs and
/// machines, no dependency).
#[derive(Clone, Copy, Debug)]
pub struct Fnv(pub u64);

impl Default for Fnv {
    fn default() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv {
    /// Feeds `bytes` into the hash; chainable.
    pub fn write(&mut self, bytes: &[u8]) -> &mut Self {
        for &b in bytes {
            self.0 ^= b as u64;
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
        self
    }
    /// Feeds the native-endian bytes of `v` into the hash; chainable.
    pub fn write_f32(&mut self, v: &[f32]) -> &mut Self {
        self.write(bytemuck::cast_slice(v))
    }
}

/// The same safetensors file with its JSON header's keys in sorted order. The `safetensors`
/// crate takes the metadata as a `HashMap` and writes it in hash order, which changes from run
/// to run, so the same tensors and metadata gave different bytes; every file the project writes
/// goes through this. The data section is unchanged (its offsets are relative to the header's
/// end); the header is padded with spaces to a multiple of 8 bytes, as the format asks. Bytes
/// that do not parse as a safetensors header are returned as they are.
pub fn canonical_safetensors(bytes: Vec<u8>) -> Vec<u8> {
    let Some(n) = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as usize)
    else {
        return bytes;
    };
    let Some(header) = bytes.get(8..8usize.saturating_add(n)) else {
        return bytes;
    };
    // serde_json's map is ordered by key (no `preserve_order` feature here).
    let Ok(v) = serde_json::from_slice::<serde_json::Value>(header) else {
        return bytes;
    };
    let Ok(mut h) = serde_json::to_string(&v) else {
        return bytes;
    };
    while h.len() % 8 != 0 {
        h.push(' ');
    }
    let mut out = Vec::with_capacity(8 + h.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(h.len() as u64).to_le_bytes());
    out.extend_from_slice(h.as_bytes());
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::tensor::{Dtype, TensorView};
    use std::collections::HashMap;

    #[test]
    fn canonical_safetensors_bytes_do_not_depend_on_hash_order() {
        let a: Vec<f32> = (0..10).map(|i| i as f32 * 0.5).collect();
        let b: Vec<f32> = vec![-1.0, 2.0, 3.5];
        let write = || {
            let md: HashMap<String, String> = (0..12)
                .map(|i| (format!("key{i}"), format!("value {i}")))
                .collect();
            let views = [
                (
                    "zeta",
                    TensorView::new(Dtype::F32, vec![2, 5], bytemuck::cast_slice(&a)).unwrap(),
                ),
                (
                    "alpha",
                    TensorView::new(Dtype::F32, vec![3], bytemuck::cast_slice(&b)).unwrap(),
                ),
            ];
            canonical_safetensors(safetensors::serialize(views, Some(md)).unwrap())
        };
        let first = write();
        // Fresh maps get fresh hash seeds: the raw bytes differ between some of these writes.
        for _ in 0..8 {
            assert_eq!(write(), first);
        }
        let n = u64::from_le_bytes(first[..8].try_into().unwrap()) as usize;
        assert_eq!(n % 8, 0, "header padded to 8 bytes");
        // Read back by the crate's reader: the same tensors and metadata.
        let st = safetensors::SafeTensors::deserialize(&first).unwrap();
        let got: &[f32] = bytemuck::cast_slice(st.tensor("zeta").unwrap().data());
        assert_eq!(got, a.as_slice());
        let got: &[f32] = bytemuck::cast_slice(st.tensor("alpha").unwrap().data());
        assert_eq!(got, b.as_slice());
        let (_, meta) = safetensors::SafeTensors::read_metadata(&first).unwrap();
        let md = meta.metadata().clone().unwrap();
        assert_eq!(md.len(), 12);
        assert_eq!(md["key7"], "value 7");
        // Not a safetensors file: returned unchanged.
        assert_eq!(canonical_safetensors(vec![1, 2, 3]), vec![1, 2, 3]);
    }
}
