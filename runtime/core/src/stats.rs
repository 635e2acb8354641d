//! Order statistics of latency and jitter samples, written once for every user: the loop's
//! health window ([`rtloop`](crate::rtloop)) and every benchmark of `valhil-bench` (IPC, CAN,
//! loop jitter, logger).
//!
//! Percentiles are by *nearest rank*: the `p`-th percentile of `n` ascending values is the
//! value at 1-based rank `max(1, ceil(p * n / 100))`, always one of the values (never an
//! interpolation), so the median of an even count is the lower middle value. The one
//! exception is [`median_of_finite`], the midpoint median the logger bench reports over a
//! handful of ratios.
//!
//! ```
//! use valhil_core::stats::{Summary, percentile};
//! let mut v: Vec<u64> = (1..=100).rev().collect();
//! let s = Summary::of(&mut v).unwrap();
//! assert_eq!((s.min, s.median, s.p90, s.p99, s.max), (1, 50, 90, 99, 100));
//! // `of` sorted `v` in place:
//! assert_eq!(percentile(&v, 25), Some(25));
//! ```

/// The `pct`-th percentile (0..=100; more counts as 100) of ascending `sorted` by nearest
/// rank: the value at 1-based rank `max(1, ceil(pct * n / 100))`, in exact integer
/// arithmetic. `None` when empty.
///
/// ```
/// use valhil_core::stats::percentile;
/// let v = [1, 2, 3, 4];
/// assert_eq!(percentile(&v, 50), Some(2)); // the lower middle
/// assert_eq!(percentile(&v, 0), Some(1));
/// assert_eq!(percentile(&v, 99), Some(4));
/// assert_eq!(percentile::<u8>(&[], 50), None);
/// ```
pub fn percentile<T: Copy>(sorted: &[T], pct: u32) -> Option<T> {
    let n = sorted.len();
    if n == 0 {
        return None;
    }
    let rank = (n as u128 * u128::from(pct.min(100))).div_ceil(100) as usize;
    Some(sorted[rank.clamp(1, n) - 1])
}

/// The `q`-quantile (0 <= q <= 1) of ascending `sorted` by nearest rank: the value at 1-based
/// rank `max(1, ceil(q * n))` (so q = 0 is the smallest). `None` when empty.
///
/// For `q = p / 100` it agrees with [`percentile`]`(sorted, p)` (a test checks every `p` and
/// every `n` up to 100 000); use [`percentile`] where the quantile is a whole percent.
///
/// ```
/// use valhil_core::stats::nearest_rank;
/// let v: Vec<i64> = (1..=100).collect();
/// assert_eq!(nearest_rank(&v, 0.5), Some(50));
/// assert_eq!(nearest_rank(&v, 0.99), Some(99));
/// assert_eq!(nearest_rank(&v, 1.0), Some(100));
/// ```
pub fn nearest_rank<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    let n = sorted.len();
    if n == 0 {
        return None;
    }
    // ceil(q * n), less a hair so that e.g. 0.99 * 100 lands on rank 99 despite rounding.
    let rank = ((q * n as f64) - 1e-9).ceil().max(1.0) as usize;
    Some(sorted[rank.clamp(1, n) - 1])
}

/// Min, median, p99 and max of `values`, sorted in place (nearest rank). Zeros
/// (`T::default()`) when empty. Does not allocate.
///
/// ```
/// let mut v = [5_i64, -1, 3];
/// assert_eq!(valhil_core::stats::summarize(&mut v), [-1, 3, 5, 5]);
/// assert_eq!(valhil_core::stats::summarize::<u64>(&mut []), [0; 4]);
/// ```
pub fn summarize<T: Copy + Ord + Default>(values: &mut [T]) -> [T; 4] {
    match Summary::of(values) {
        Some(s) => [s.min, s.median, s.p99, s.max],
        None => [T::default(); 4],
    }
}

/// Order statistics of one series of samples (nearest-rank percentiles), in the samples' unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Summary<T> {
    /// Number of samples.
    pub samples: usize,
    /// Smallest.
    pub min: T,
    /// Median (the lower middle value of an even count).
    pub median: T,
    /// 90th percentile.
    pub p90: T,
    /// 99th percentile.
    pub p99: T,
    /// Largest.
    pub max: T,
}

impl<T: Copy + Ord> Summary<T> {
    /// The statistics of `values`, which it sorts in place; `None` when empty. Does not
    /// allocate.
    ///
    /// ```
    /// use valhil_core::stats::Summary;
    /// let s = Summary::of(&mut [5_u64, 1, 3]).unwrap();
    /// assert_eq!((s.samples, s.min, s.median, s.p99, s.max), (3, 1, 3, 5, 5));
    /// assert!(Summary::<u64>::of(&mut []).is_none());
    /// ```
    pub fn of(values: &mut [T]) -> Option<Self> {
        values.sort_unstable();
        let q = |p| percentile(values, p);
        Some(Self {
            samples: values.len(),
            min: *values.first()?,
            median: q(50)?,
            p90: q(90)?,
            p99: q(99)?,
            max: *values.last()?,
        })
    }
}

/// The lower median (nearest rank, as [`percentile`] 50) of `values`, sorted in place by
/// [`f64::total_cmp`] (so NaNs sort last, after `inf`); `None` when empty.
///
/// ```
/// let mut v = [3.0, 1.0, 4.0, 2.0];
/// assert_eq!(valhil_core::stats::lower_median_f64(&mut v), Some(2.0));
/// assert_eq!(valhil_core::stats::lower_median_f64(&mut []), None);
/// ```
pub fn lower_median_f64(values: &mut [f64]) -> Option<f64> {
    values.sort_by(f64::total_cmp);
    percentile(values, 50)
}

/// The midpoint median of the finite values of `values`: the middle one of an odd count, the
/// mean of the two middle ones of an even count; NaN when none is finite.
///
/// ```
/// use valhil_core::stats::median_of_finite;
/// assert_eq!(median_of_finite(&[4.0, 1.0, 2.0, 3.0]), 2.5);
/// assert_eq!(median_of_finite(&[f64::NAN, 1.0]), 1.0);
/// assert!(median_of_finite(&[]).is_nan());
/// ```
pub fn median_of_finite(values: &[f64]) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_ranks_are_nearest_rank() {
        let v: Vec<u32> = (1..=100).collect();
        for p in 1..=100 {
            assert_eq!(percentile(&v, p), Some(p), "p{p}");
        }
        assert_eq!(percentile(&v, 0), Some(1));
        assert_eq!(percentile(&v, 1000), Some(100));
        assert_eq!(percentile(&v[..70], 99), Some(70));
        assert_eq!(percentile(&[7], 50), Some(7));
    }

    #[test]
    fn summary_of_three_and_of_one() {
        let s = Summary::of(&mut [5_i64, 1, 3]).unwrap();
        assert_eq!((s.min, s.median, s.p90, s.p99, s.max), (1, 3, 5, 5, 5));
        let s = Summary::of(&mut [-4_i64]).unwrap();
        assert_eq!(
            (s.samples, s.min, s.median, s.p99, s.max),
            (1, -4, -4, -4, -4)
        );
    }

    #[test]
    fn median_of_finite_odd_even_and_nan() {
        assert_eq!(median_of_finite(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median_of_finite(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median_of_finite(&[f64::NAN, 1.0, f64::INFINITY]), 1.0);
        assert!(median_of_finite(&[f64::NAN]).is_nan());
    }

    #[test]
    fn lower_median_f64_sorts_nan_last() {
        let mut v = [f64::NAN, 2.0, 1.0];
        assert_eq!(lower_median_f64(&mut v), Some(2.0));
        assert!(v[2].is_nan());
    }
}
