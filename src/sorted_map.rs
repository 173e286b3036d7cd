//! An ordered map kept as one sorted vector, for the small maps a window refills every step.
//!
//! A window's states, its landmarks' bookkeeping and the like hold tens to hundreds of
//! entries, and each step adds a few at the end (state ids grow) and removes a few at the
//! front. An ordered tree allocates and frees nodes as that happens; a sorted vector keeps its
//! storage once it has reached the window's size, finds a key by binary search, and iterates
//! in key order as the tree does. Inserting or removing away from the end moves the entries
//! after it, which at these sizes is a short copy.

use std::borrow::Borrow;
use std::fmt;
use std::ops::{Bound, RangeBounds};

/// A map ordered by key, stored as a vector of entries sorted by key.
#[derive(Clone, PartialEq)]
pub struct SortedMap<K, V> {
    entries: Vec<(K, V)>,
}

impl<K, V> Default for SortedMap<K, V> {
    fn default() -> Self {
        Self {
            entries: Vec::new(),
        }
    }
}

impl<K: fmt::Debug, V: fmt::Debug> fmt::Debug for SortedMap<K, V> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_map().entries(self.iter()).finish()
    }
}

/// The entries as `(&key, &value)`, in key order.
pub type Iter<'a, K, V> =
    std::iter::Map<std::slice::Iter<'a, (K, V)>, fn(&'a (K, V)) -> (&'a K, &'a V)>;

fn pair<K, V>(e: &(K, V)) -> (&K, &V) {
    (&e.0, &e.1)
}

/// Lookups of ascending keys among entries sorted by key (a map's, or any sorted list's),
/// each found by walking on from the last one instead of by a search: for keys that come in
/// order, what a lookup of each would find, at one pass over the entries for all of them.
pub struct AscendingLookup<'e, K: 'e, V, I: Iterator<Item = (&'e K, V)>> {
    entries: std::iter::Peekable<I>,
    last: Option<K>,
}

impl<'e, K: Ord + Copy + 'e, V, I: Iterator<Item = (&'e K, V)>> AscendingLookup<'e, K, V, I> {
    /// Over `entries`, ascending and distinct by key.
    pub fn new(entries: I) -> Self {
        Self {
            entries: entries.peekable(),
            last: None,
        }
    }

    /// The value at `key`, which must be above every key asked for before; `None` if there
    /// is none.
    pub fn get(&mut self, key: &K) -> Option<V> {
        debug_assert!(self.last.is_none_or(|l| l < *key), "the keys ascend");
        self.last = Some(*key);
        while self.entries.next_if(|(e, _)| *e < key).is_some() {}
        self.entries.next_if(|(e, _)| *e == key).map(|(_, v)| v)
    }
}

impl<K, V> SortedMap<K, V> {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Removes every entry, keeping the storage.
    pub fn clear(&mut self) {
        self.entries.clear();
    }

    pub fn iter(&self) -> Iter<'_, K, V> {
        self.entries.iter().map(pair as fn(&(K, V)) -> (&K, &V))
    }

    pub fn iter_mut(
        &mut self,
    ) -> impl DoubleEndedIterator<Item = (&K, &mut V)> + ExactSizeIterator {
        self.entries.iter_mut().map(|(k, v)| (&*k, v))
    }

    pub fn keys(&self) -> impl DoubleEndedIterator<Item = &K> + ExactSizeIterator + Clone {
        self.entries.iter().map(|(k, _)| k)
    }

    pub fn values(&self) -> impl DoubleEndedIterator<Item = &V> + ExactSizeIterator + Clone {
        self.entries.iter().map(|(_, v)| v)
    }

    pub fn values_mut(&mut self) -> impl DoubleEndedIterator<Item = &mut V> + ExactSizeIterator {
        self.entries.iter_mut().map(|(_, v)| v)
    }

    pub fn first_key_value(&self) -> Option<(&K, &V)> {
        self.entries.first().map(pair)
    }

    pub fn last_key_value(&self) -> Option<(&K, &V)> {
        self.entries.last().map(pair)
    }
}

impl<K: Ord, V> SortedMap<K, V> {
    /// The entries whose keys are in `range`, in key order.
    pub fn range(&self, range: impl RangeBounds<K>) -> Iter<'_, K, V> {
        let start = match range.start_bound() {
            Bound::Included(s) => self.entries.partition_point(|(k, _)| k < s),
            Bound::Excluded(s) => self.entries.partition_point(|(k, _)| k <= s),
            Bound::Unbounded => 0,
        };
        let end = match range.end_bound() {
            Bound::Included(e) => self.entries.partition_point(|(k, _)| k <= e),
            Bound::Excluded(e) => self.entries.partition_point(|(k, _)| k < e),
            Bound::Unbounded => self.entries.len(),
        };
        self.entries[start..end.max(start)]
            .iter()
            .map(pair as fn(&(K, V)) -> (&K, &V))
    }

    fn find<Q: Ord + ?Sized>(&self, key: &Q) -> Result<usize, usize>
    where
        K: Borrow<Q>,
    {
        // Keys usually arrive in order: the last entry first.
        match self.entries.last() {
            Some((last, _)) if last.borrow() < key => Err(self.entries.len()),
            _ => self.entries.binary_search_by(|(k, _)| k.borrow().cmp(key)),
        }
    }

    /// Inserts `value` at `key`; the value it replaces, if any.
    pub fn insert(&mut self, key: K, value: V) -> Option<V> {
        match self.find(&key) {
            Ok(i) => Some(std::mem::replace(&mut self.entries[i].1, value)),
            Err(i) => {
                self.entries.insert(i, (key, value));
                None
            }
        }
    }

    pub fn get<Q: Ord + ?Sized>(&self, key: &Q) -> Option<&V>
    where
        K: Borrow<Q>,
    {
        self.find(key).ok().map(|i| &self.entries[i].1)
    }

    pub fn get_mut<Q: Ord + ?Sized>(&mut self, key: &Q) -> Option<&mut V>
    where
        K: Borrow<Q>,
    {
        self.find(key).ok().map(|i| &mut self.entries[i].1)
    }

    pub fn contains_key<Q: Ord + ?Sized>(&self, key: &Q) -> bool
    where
        K: Borrow<Q>,
    {
        self.find(key).is_ok()
    }

    /// Removes `key`'s entry; its value, if there was one.
    pub fn remove<Q: Ord + ?Sized>(&mut self, key: &Q) -> Option<V>
    where
        K: Borrow<Q>,
    {
        self.find(key).ok().map(|i| self.entries.remove(i).1)
    }

    /// The value at `key`, inserted from `make` first if there is none.
    pub fn get_or_insert_with(&mut self, key: K, make: impl FnOnce() -> V) -> &mut V {
        let i = match self.find(&key) {
            Ok(i) => i,
            Err(i) => {
                self.entries.insert(i, (key, make()));
                i
            }
        };
        &mut self.entries[i].1
    }

    /// Keeps the entries for which `keep` is true, in order.
    pub fn retain(&mut self, mut keep: impl FnMut(&K, &mut V) -> bool) {
        self.entries.retain_mut(|(k, v)| keep(k, v));
    }
}

impl<'a, K, V> IntoIterator for &'a SortedMap<K, V> {
    type Item = (&'a K, &'a V);
    type IntoIter = Iter<'a, K, V>;
    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

impl<K: Ord, V> IntoIterator for SortedMap<K, V> {
    type Item = (K, V);
    type IntoIter = std::vec::IntoIter<(K, V)>;
    fn into_iter(self) -> Self::IntoIter {
        self.entries.into_iter()
    }
}

impl<K: Ord, V> Extend<(K, V)> for SortedMap<K, V> {
    /// Inserts every entry, a later one for a key replacing an earlier one as
    /// [`SortedMap::insert`] would: appended, then sorted once unless they came in order.
    fn extend<I: IntoIterator<Item = (K, V)>>(&mut self, items: I) {
        let before = self.entries.len();
        self.entries.extend(items);
        let tail = &self.entries[before.saturating_sub(1)..];
        if tail.windows(2).all(|w| w[0].0 < w[1].0) {
            return;
        }
        // A stable sort keeps equal keys in the order they came; the last of each stays.
        self.entries.sort_by(|a, b| a.0.cmp(&b.0));
        self.entries.dedup_by(|later, kept| {
            let same = later.0 == kept.0;
            if same {
                std::mem::swap(later, kept);
            }
            same
        });
    }
}

impl<K: Ord, V> FromIterator<(K, V)> for SortedMap<K, V> {
    fn from_iter<I: IntoIterator<Item = (K, V)>>(items: I) -> Self {
        let mut map = Self::new();
        map.extend(items);
        map
    }
}

impl<K: Ord + Borrow<Q>, Q: Ord + ?Sized, V> std::ops::Index<&Q> for SortedMap<K, V> {
    type Output = V;
    fn index(&self, key: &Q) -> &V {
        self.get(key).expect("a key in the map")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    #[test]
    fn it_does_what_an_ordered_tree_does() {
        // The same inserts, replacements, removals and retains on both, in and out of order:
        // the same answers and the same entries in the same order after each.
        let mut sorted = SortedMap::new();
        let mut tree = BTreeMap::new();
        let (mut k, mut largest) = (7u64, 0);
        for step in 0..2000u64 {
            k = k
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407)
                >> 1;
            let key = if step % 3 == 0 { k % 97 } else { step };
            match k % 5 {
                0..=2 => assert_eq!(sorted.insert(key, step), tree.insert(key, step)),
                3 => assert_eq!(sorted.remove(&(k % 97)), tree.remove(&(k % 97))),
                _ => {
                    let keep = |key: &u64, v: &mut u64| {
                        *v += 1;
                        !(key + *v).is_multiple_of(4)
                    };
                    sorted.retain(keep);
                    tree.retain(keep);
                }
            }
            assert_eq!(sorted.get(&(k % 97)), tree.get(&(k % 97)));
            assert_eq!(sorted.contains_key(&step), tree.contains_key(&step));
            assert_eq!(sorted.first_key_value(), tree.first_key_value());
            assert_eq!(sorted.last_key_value(), tree.last_key_value());
            assert!(sorted.iter().eq(tree.iter()));
            largest = largest.max(sorted.len());
        }
        assert!(largest > 20, "the maps held entries: at most {largest}");
    }

    #[test]
    fn ascending_lookups_find_what_searches_find() {
        // Entries with gaps, keys that miss below, between and above them, runs of keys
        // skipped: each lookup as the map's own search gives it.
        let mut k = 11u64;
        let mut next = || {
            k = k
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            k >> 33
        };
        let (mut hits, mut misses) = (0, 0);
        for _ in 0..200 {
            let mut map = SortedMap::new();
            for _ in 0..next() % 40 {
                let key = next() % 100;
                map.insert(key, next());
            }
            let keys: Vec<u64> = (0..120).filter(|_| next() % 3 == 0).collect();
            let mut lookup = AscendingLookup::new(map.iter());
            for key in &keys {
                let found = lookup.get(key);
                assert_eq!(found, map.get(key), "key {key}");
                match found {
                    Some(_) => hits += 1,
                    None => misses += 1,
                }
            }
        }
        assert!(hits > 500 && misses > 500, "{hits} hits, {misses} misses");
    }

    #[test]
    #[cfg(debug_assertions)]
    #[should_panic(expected = "the keys ascend")]
    fn a_lookup_below_the_last_one_is_refused() {
        let map: SortedMap<u32, u32> = [(1, 10), (5, 50)].into_iter().collect();
        let mut lookup = AscendingLookup::new(map.iter());
        assert_eq!(lookup.get(&5), Some(&50));
        lookup.get(&1);
    }

    #[test]
    fn extending_inserts_as_one_insert_after_another() {
        // In order, out of order, with keys already there and keys repeated: the same map as
        // inserting each entry in turn.
        let first: Vec<(u32, u32)> = vec![(5, 0), (9, 1), (2, 2)];
        for more in [
            vec![(10, 3), (11, 4)],
            vec![(7, 3), (1, 4), (9, 5)],
            vec![(3, 3), (3, 4), (12, 5), (3, 6)],
            vec![],
        ] {
            let mut extended: SortedMap<u32, u32> = first.iter().copied().collect();
            extended.extend(more.iter().copied());
            let mut tree: BTreeMap<u32, u32> = first.iter().copied().collect();
            for (k, v) in &more {
                tree.insert(*k, *v);
            }
            assert!(extended.iter().eq(tree.iter()), "{more:?}");
        }
    }

    #[test]
    fn a_map_at_its_size_keeps_its_storage() {
        let mut map = SortedMap::new();
        for k in 0..20usize {
            map.insert(k, k);
        }
        let at = map.entries.as_ptr();
        for k in 20..200usize {
            map.remove(&(k - 20));
            map.insert(k, k);
        }
        assert_eq!(map.entries.as_ptr(), at);
        assert_eq!(map.len(), 20);
    }
}
