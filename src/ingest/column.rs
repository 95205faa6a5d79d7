//! [`Column`]: the growable sample array of the stream model (one per robot field).
//!
//! A small column is a `Vec`. From [`MAPPED_MIN_BYTES`] on Linux, a column lives in an
//! anonymous map advised for transparent huge pages (`MADV_HUGEPAGE`, which the usual THP
//! setting `madvise` requires). Filling it then takes one page fault per 2 MiB instead of one
//! per 4 KiB. On the bench VM a 4 KiB fault costs about 2.3 µs, and the 116 MB of columns of
//! the bench RTDE log took 28.6 K of them: 60 ms of a 320 ms read. Where huge pages are off or
//! the map fails, the column is a `Vec` and nothing else changes.

use std::fmt;
use std::ops::{Deref, DerefMut};

use bytemuck::Pod;

/// Capacity in bytes from which a column is mapped (twice a huge page: a smaller one gains
/// little and would round up to a whole huge page). The crate's unit tests map from 64 KiB,
/// so every reader test with a few thousand rows fills mapped columns.
pub const MAPPED_MIN_BYTES: usize = if cfg!(test) { 64 << 10 } else { 4 << 20 };

/// A growable array of plain values with `Vec`'s interface for what the readers need:
/// `push`, `extend_from_slice`, `reserve`, and a slice view through `Deref`.
pub struct Column<T: Pod> {
    store: Store<T>,
}

enum Store<T> {
    Heap(Vec<T>),
    /// `map.len()` is a multiple of `size_of::<T>()`, and the map is page aligned.
    #[cfg(target_os = "linux")]
    Mapped {
        map: memmap2::MmapMut,
        len: usize,
    },
}

impl<T: Pod> Column<T> {
    /// An empty column (no allocation).
    pub const fn new() -> Self {
        Column {
            store: Store::Heap(Vec::new()),
        }
    }

    /// An empty column with room for `n` values.
    pub fn with_capacity(n: usize) -> Self {
        let mut c = Column::new();
        c.reserve_exact(n);
        c
    }

    /// Number of values.
    pub fn len(&self) -> usize {
        match &self.store {
            Store::Heap(v) => v.len(),
            #[cfg(target_os = "linux")]
            Store::Mapped { len, .. } => *len,
        }
    }

    /// True when there are no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Values the column holds before it must grow.
    pub fn capacity(&self) -> usize {
        match &self.store {
            Store::Heap(v) => v.capacity(),
            #[cfg(target_os = "linux")]
            Store::Mapped { map, .. } => map.len() / size_of::<T>(),
        }
    }

    /// Whether the values live in a huge-page-advised map (for tests and diagnostics).
    pub fn is_mapped(&self) -> bool {
        match &self.store {
            Store::Heap(_) => false,
            #[cfg(target_os = "linux")]
            Store::Mapped { .. } => true,
        }
    }

    /// Room for at least `additional` more values (amortised: at least doubles).
    pub fn reserve(&mut self, additional: usize) {
        let needed = self.needed(additional);
        if needed > self.capacity() {
            self.grow_to(needed.max(2 * self.capacity()));
        }
    }

    /// Room for exactly `additional` more values (when the column must grow).
    pub fn reserve_exact(&mut self, additional: usize) {
        let needed = self.needed(additional);
        if needed > self.capacity() {
            self.grow_to(needed);
        }
    }

    fn needed(&self, additional: usize) -> usize {
        // Same failure as `Vec` on an impossible size.
        self.len()
            .checked_add(additional)
            .expect("column capacity overflow")
    }

    /// Moves the values to storage for exactly `cap` values (`cap` > the capacity).
    fn grow_to(&mut self, cap: usize) {
        #[cfg(target_os = "linux")]
        if let Some(bytes) = cap.checked_mul(size_of::<T>())
            && bytes >= MAPPED_MIN_BYTES
            && let Ok(mut map) = memmap2::MmapOptions::new().len(bytes).map_anon()
        {
            // Advice only: without THP the map still works, with 4 KiB pages.
            let _ = map.advise(memmap2::Advice::HugePage);
            let old = self.as_slice();
            let n = old.len();
            bytemuck::cast_slice_mut::<u8, T>(&mut map[..])[..n].copy_from_slice(old);
            self.store = Store::Mapped { map, len: n };
            return;
        }
        match &mut self.store {
            Store::Heap(v) => v.reserve_exact(cap - v.len()),
            #[cfg(target_os = "linux")]
            Store::Mapped { .. } => {
                // The bigger map failed: fall back to the heap.
                let mut v = Vec::with_capacity(cap);
                v.extend_from_slice(self.as_slice());
                self.store = Store::Heap(v);
            }
        }
    }

    /// Appends one value.
    #[inline(always)]
    pub fn push(&mut self, value: T) {
        self.extend_from_slice(&[value]);
    }

    /// Appends a copy of `values`. The common case (room left) is inline; growing, which
    /// may move the values into a map, is not.
    #[inline(always)]
    pub fn extend_from_slice(&mut self, values: &[T]) {
        match &mut self.store {
            Store::Heap(v) if v.capacity() - v.len() >= values.len() => v.extend_from_slice(values),
            #[cfg(target_os = "linux")]
            Store::Mapped { map, len } if map.len() / size_of::<T>() - *len >= values.len() => {
                let end = *len + values.len();
                bytemuck::cast_slice_mut::<u8, T>(&mut map[..])[*len..end].copy_from_slice(values);
                *len = end;
            }
            _ => self.grow_and_extend(values),
        }
    }

    #[cold]
    #[inline(never)]
    fn grow_and_extend(&mut self, values: &[T]) {
        // Also where a growing heap column moves into a map; then there is room.
        self.reserve(values.len());
        self.extend_from_slice(values);
    }

    /// The values.
    #[inline]
    pub fn as_slice(&self) -> &[T] {
        match &self.store {
            Store::Heap(v) => v,
            #[cfg(target_os = "linux")]
            Store::Mapped { map, len } => &bytemuck::cast_slice::<u8, T>(&map[..])[..*len],
        }
    }

    /// The values, mutable.
    #[inline]
    pub fn as_mut_slice(&mut self) -> &mut [T] {
        match &mut self.store {
            Store::Heap(v) => v,
            #[cfg(target_os = "linux")]
            Store::Mapped { map, len } => {
                &mut bytemuck::cast_slice_mut::<u8, T>(&mut map[..])[..*len]
            }
        }
    }

    /// Keeps the first `n` values.
    pub fn truncate(&mut self, n: usize) {
        match &mut self.store {
            Store::Heap(v) => v.truncate(n),
            #[cfg(target_os = "linux")]
            Store::Mapped { len, .. } => *len = (*len).min(n),
        }
    }
}

impl<T: Pod> Default for Column<T> {
    fn default() -> Self {
        Column::new()
    }
}

impl<T: Pod> Deref for Column<T> {
    type Target = [T];
    #[inline]
    fn deref(&self) -> &[T] {
        self.as_slice()
    }
}

impl<T: Pod> DerefMut for Column<T> {
    #[inline]
    fn deref_mut(&mut self) -> &mut [T] {
        self.as_mut_slice()
    }
}

impl<T: Pod> AsRef<[T]> for Column<T> {
    fn as_ref(&self) -> &[T] {
        self.as_slice()
    }
}

impl<T: Pod> Clone for Column<T> {
    fn clone(&self) -> Self {
        Column::from(self.as_slice())
    }
}

impl<T: Pod + PartialEq> PartialEq for Column<T> {
    fn eq(&self, other: &Self) -> bool {
        self.as_slice() == other.as_slice()
    }
}

impl<T: Pod + PartialEq, const N: usize> PartialEq<[T; N]> for Column<T> {
    fn eq(&self, other: &[T; N]) -> bool {
        self.as_slice() == other
    }
}

impl<T: Pod + PartialEq> PartialEq<[T]> for Column<T> {
    fn eq(&self, other: &[T]) -> bool {
        self.as_slice() == other
    }
}

impl<T: Pod + PartialEq> PartialEq<Vec<T>> for Column<T> {
    fn eq(&self, other: &Vec<T>) -> bool {
        self.as_slice() == other.as_slice()
    }
}

impl<T: Pod + fmt::Debug> fmt::Debug for Column<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_list().entries(self.as_slice()).finish()
    }
}

impl<T: Pod> From<Vec<T>> for Column<T> {
    /// Takes the vector as it is (no copy).
    fn from(v: Vec<T>) -> Self {
        Column {
            store: Store::Heap(v),
        }
    }
}

impl<T: Pod> From<&[T]> for Column<T> {
    fn from(s: &[T]) -> Self {
        let mut c = Column::with_capacity(s.len());
        c.extend_from_slice(s);
        c
    }
}

impl<T: Pod> FromIterator<T> for Column<T> {
    fn from_iter<I: IntoIterator<Item = T>>(iter: I) -> Self {
        let mut c = Column::new();
        c.extend(iter);
        c
    }
}

impl<T: Pod> Extend<T> for Column<T> {
    fn extend<I: IntoIterator<Item = T>>(&mut self, iter: I) {
        let iter = iter.into_iter();
        self.reserve(iter.size_hint().0);
        for v in iter {
            self.push(v);
        }
    }
}

impl<'a, T: Pod> IntoIterator for &'a Column<T> {
    type Item = &'a T;
    type IntoIter = std::slice::Iter<'a, T>;
    fn into_iter(self) -> Self::IntoIter {
        self.as_slice().iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grows_from_heap_into_a_map_and_keeps_every_value() {
        let mut c: Column<[f64; 3]> = Column::new();
        let n = 2 * MAPPED_MIN_BYTES / size_of::<[f64; 3]>() + 7;
        for k in 0..n {
            let x = k as f64;
            if k % 3 == 0 {
                c.extend_from_slice(&[[x, -x, 0.5 * x]]);
            } else {
                c.push([x, -x, 0.5 * x]);
            }
        }
        assert_eq!(c.len(), n);
        #[cfg(target_os = "linux")]
        assert!(c.is_mapped());
        for (k, v) in c.iter().enumerate() {
            let x = k as f64;
            assert_eq!(*v, [x, -x, 0.5 * x], "value {k}");
        }
        let d = c.clone();
        assert_eq!(c, d);
        c.truncate(5);
        assert_eq!(c.len(), 5);
        assert_eq!(c[4], [4.0, -4.0, 2.0]);
        assert_ne!(c, d);
    }

    #[test]
    fn small_columns_stay_on_the_heap_and_behave_like_a_vec() {
        let mut c: Column<i64> = vec![3, 1, 2].into();
        c.push(9);
        c.extend(4..6);
        c[0] = 7;
        assert!(!c.is_mapped());
        assert_eq!(&c[..], &[7, 1, 2, 9, 4, 5]);
        assert_eq!(c.iter().sum::<i64>(), 28);
        assert_eq!(format!("{c:?}"), "[7, 1, 2, 9, 4, 5]");
        let e: Column<i64> = Column::default();
        assert!(e.is_empty() && e.as_slice().is_empty());
    }

    #[test]
    fn reserve_exact_maps_a_large_column_up_front() {
        let n = MAPPED_MIN_BYTES / 8 + 1;
        let mut c: Column<f64> = Column::with_capacity(n);
        assert_eq!(c.capacity(), n);
        #[cfg(target_os = "linux")]
        assert!(c.is_mapped());
        let row = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        while c.len() + row.len() <= n {
            c.extend_from_slice(&row);
        }
        assert_eq!(c.capacity(), n, "no growth within the reserved room");
        c.extend_from_slice(&row);
        assert!(c.capacity() >= 2 * n);
        assert_eq!(c[c.len() - 6..], row);
        assert_eq!(c.chunks(6).filter(|r| *r == row).count(), c.len() / 6);
    }

    #[test]
    fn a_mapped_column_fills_exactly_truncates_and_grows_again() {
        let n = MAPPED_MIN_BYTES / 8;
        let mut c: Column<f64> = Column::with_capacity(n);
        #[cfg(target_os = "linux")]
        assert!(c.is_mapped());
        let values: Vec<f64> = (0..n).map(|k| k as f64).collect();
        c.extend_from_slice(&values);
        assert_eq!((c.len(), c.capacity()), (n, n), "filled exactly, no growth");
        c.reserve(0);
        assert_eq!(c.capacity(), n, "reserve with room left changes nothing");
        c.push(-1.0);
        assert!(c.capacity() >= 2 * n);
        assert_eq!(c[n], -1.0);
        assert_eq!(&c[..n], &values[..]);
        c.truncate(3);
        c.push(7.0);
        assert_eq!(&c[..], &[0.0, 1.0, 2.0, 7.0]);
        let cap = c.capacity();
        c.reserve(10);
        assert_eq!(c.capacity(), cap, "room for 10 more already");
    }
}
