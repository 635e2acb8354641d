//! The shared order statistics (`valhil_core::stats`) against a reference written from the
//! definition of the nearest-rank percentile, not from the index formula: the `p`-th
//! percentile is the smallest sample `x` such that at least `p` per cent of the samples are
//! `<= x`.

use proptest::prelude::*;
use valhil_core::stats::{
    Summary, lower_median_f64, median_of_finite, nearest_rank, percentile, summarize,
};

/// The smallest `x` of `v` with `count(v <= x) * 100 >= p * n`.
fn reference<T: Copy + Ord>(v: &[T], p: u32) -> Option<T> {
    let n = v.len() as u64;
    v.iter()
        .copied()
        .filter(|&x| v.iter().filter(|&&y| y <= x).count() as u64 * 100 >= u64::from(p) * n)
        .min()
}

proptest! {
    #[test]
    fn percentile_matches_the_definition(
        mut v in prop::collection::vec(-1000_i64..1000, 0..300),
        p in 0_u32..=100,
    ) {
        let want = reference(&v, p);
        v.sort_unstable();
        prop_assert_eq!(percentile(&v, p), want);
        prop_assert_eq!(nearest_rank(&v, f64::from(p) / 100.0), want);
    }

    #[test]
    fn summary_matches_the_definition(v in prop::collection::vec(any::<u64>(), 1..300)) {
        let mut sorted = v.clone();
        let s = Summary::of(&mut sorted).expect("not empty");
        prop_assert!(sorted.windows(2).all(|w| w[0] <= w[1]), "sorted in place");
        prop_assert_eq!(s.samples, v.len());
        prop_assert_eq!(Some(s.min), v.iter().copied().min());
        prop_assert_eq!(Some(s.max), v.iter().copied().max());
        prop_assert_eq!(Some(s.median), reference(&v, 50));
        prop_assert_eq!(Some(s.p90), reference(&v, 90));
        prop_assert_eq!(Some(s.p99), reference(&v, 99));
        let mut again = v.clone();
        prop_assert_eq!(summarize(&mut again), [s.min, s.median, s.p99, s.max]);
    }

    #[test]
    fn lower_median_f64_is_the_50th_percentile(v in prop::collection::vec(-1e6_f64..1e6, 0..200)) {
        // Finite values map to integers in the same order, so the integer reference applies.
        let keys: Vec<i64> = v.iter().map(|x| (x * 1000.0) as i64).collect();
        let mut w = v.clone();
        let got = lower_median_f64(&mut w).map(|x| (x * 1000.0) as i64);
        prop_assert_eq!(got, reference(&keys, 50));
    }

    #[test]
    fn median_of_finite_has_half_on_each_side(
        v in prop::collection::vec(-1e6_f64..1e6, 1..200),
        nans in 0_usize..3,
    ) {
        let mut with_nans = v.clone();
        with_nans.extend(std::iter::repeat_n(f64::NAN, nans));
        let m = median_of_finite(&with_nans);
        let below = v.iter().filter(|&&x| x < m).count();
        let above = v.iter().filter(|&&x| x > m).count();
        prop_assert!(below * 2 <= v.len() && above * 2 <= v.len(), "{m} of {v:?}");
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        prop_assert!(lo <= m && m <= hi);
    }
}

#[test]
fn empty_series_have_no_statistics() {
    assert_eq!(percentile::<u64>(&[], 50), None);
    assert_eq!(nearest_rank::<u64>(&[], 0.5), None);
    assert!(Summary::<u64>::of(&mut []).is_none());
    assert_eq!(summarize::<i64>(&mut []), [0; 4]);
    assert_eq!(lower_median_f64(&mut []), None);
    assert!(median_of_finite(&[]).is_nan());
}

/// The float quantile and the integer percentile pick the same rank for every whole percent
/// and every sample count up to 100 000 (the loop's health window and the benchmarks' series
/// are far shorter).
#[test]
fn nearest_rank_and_percentile_agree_on_whole_percents() {
    let ranks: Vec<u32> = (1..=100_000).collect();
    for n in 1..=ranks.len() {
        let v = &ranks[..n];
        for p in 0..=100 {
            assert_eq!(
                nearest_rank(v, f64::from(p) / 100.0),
                percentile(v, p),
                "n {n}, p {p}"
            );
        }
    }
}
