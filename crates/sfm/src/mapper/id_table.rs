//! [`IdTable`]: values by image id in a table where the ids are dense (database ids are
//! 1..=N), in a map where they are not.

use std::collections::BTreeMap;

/// Values by image id, for loops that look an image up for every observation of many points:
/// one slot read instead of a map lookup, where the ids allow it.
pub(super) struct IdTable<T> {
    dense: Vec<Option<T>>,
    sparse: BTreeMap<u32, T>,
}

impl<T> IdTable<T> {
    /// A table of `entries`, given in increasing id order (a later duplicate replaces an
    /// earlier one); `len`, the number of ids there can be, bounds the table's size (ids above
    /// `2 len + 1024` take the map).
    pub(super) fn new(entries: impl IntoIterator<Item = (u32, T)>, len: usize) -> Self {
        let mut table = IdTable {
            dense: Vec::new(),
            sparse: BTreeMap::new(),
        };
        let limit = 2 * len + 1024;
        for (id, value) in entries {
            let i = id as usize;
            if i < limit {
                if table.dense.len() <= i {
                    table.dense.resize_with(i + 1, || None);
                }
                table.dense[i] = Some(value);
            } else {
                table.sparse.insert(id, value);
            }
        }
        table
    }

    /// The value of image `id`.
    pub(super) fn get(&self, id: u32) -> Option<&T> {
        match self.dense.get(id as usize) {
            Some(v) => v.as_ref(),
            None => self.sparse.get(&id),
        }
    }
}

impl<T> std::ops::Index<u32> for IdTable<T> {
    type Output = T;

    fn index(&self, id: u32) -> &T {
        self.get(id).expect("image id in the table")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dense_and_sparse_ids_are_found_alike() {
        let t = IdTable::new([(1, 'a'), (3, 'b'), (4_000_000_000, 'c')], 3);
        assert_eq!(t.get(1), Some(&'a'));
        assert_eq!(t.get(3), Some(&'b'));
        assert_eq!(t[4_000_000_000], 'c');
        assert_eq!(t.get(2), None);
        assert_eq!(t.get(0), None);
        assert_eq!(t.get(17), None);
        assert_eq!(t.get(3_999_999_999), None);
        assert!(t.dense.len() == 4 && t.sparse.len() == 1);
    }
}
