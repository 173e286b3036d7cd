//! Maps keyed by landmark ID, hashed for the inner loops.
//!
//! Landmark IDs are small integers that the caller chooses (a grid index, a dataset's
//! barcode), so they need no protection against chosen collisions: one multiplication by a
//! large odd constant (Fibonacci hashing) will do. `HashMap` picks the bucket from the hash's
//! low bits, which the multiplication maps one to one (distinct IDs modulo the table size
//! stay distinct), and a tag byte from its top bits, which the multiplication mixes. A lookup
//! is then a multiply and a probe, against the dozens of comparisons of an ordered map's
//! descent, and its cost does not grow with the map. Iteration order is arbitrary: callers
//! that iterate sort first.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// A hash map keyed by landmark ID.
pub type IdMap<V> = HashMap<u32, V, BuildHasherDefault<IdHasher>>;

/// Fibonacci hashing of one integer key.
#[derive(Debug, Default, Clone, Copy)]
pub struct IdHasher(u64);

impl Hasher for IdHasher {
    fn finish(&self) -> u64 {
        self.0
    }

    fn write(&mut self, bytes: &[u8]) {
        // Only integer keys are hashed here; bytes are folded in for completeness.
        for &b in bytes {
            self.write_u64(u64::from(b));
        }
    }

    fn write_u32(&mut self, v: u32) {
        self.write_u64(u64::from(v));
    }

    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::hash::BuildHasher;

    #[test]
    fn consecutive_ids_spread_over_buckets_and_tags() {
        // The bucket comes from the low bits: 1024 consecutive IDs fill 1024 buckets.
        let build = BuildHasherDefault::<IdHasher>::default();
        let low: std::collections::BTreeSet<u64> =
            (0..1024u32).map(|id| build.hash_one(id) & 1023).collect();
        assert_eq!(low.len(), 1024);
        // The tag from the top seven bits: all 128 values occur.
        let tags: std::collections::BTreeSet<u64> =
            (0..1024u32).map(|id| build.hash_one(id) >> 57).collect();
        assert_eq!(tags.len(), 128);
    }

    #[test]
    fn a_map_holds_and_finds_every_id() {
        let mut m: IdMap<u32> = IdMap::default();
        for id in (0..5000u32).map(|i| i.wrapping_mul(7919)) {
            m.insert(id, id ^ 1);
        }
        assert_eq!(m.len(), 5000);
        assert!((0..5000u32).all(|i| m[&i.wrapping_mul(7919)] == i.wrapping_mul(7919) ^ 1));
    }
}
