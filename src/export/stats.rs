//! Per-field statistics of the numeric columns (min, max, mean, std, q01, q99), as trainers
//! normalise with them: exact per case, merged over the dataset from each case's moments
//! and percentile sketch (101 points) — min, max, mean and std exactly, q01/q99 by
//! inverting the count-weighted mixture of the cases' piecewise-linear CDFs.

use std::collections::BTreeMap;

use arrow_array::{Array, FixedSizeListArray, Float64Array, Int32Array, Int64Array, RecordBatch};
use serde::{Deserialize, Serialize};

/// Statistics of one field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldStats {
    /// Non-null values.
    pub count: u64,
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
    /// Mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
    /// 1st percentile.
    pub q01: f64,
    /// 99th percentile.
    pub q99: f64,
}

/// A field's statistics with the sketch they merge from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldSketch {
    /// The exact statistics.
    pub stats: FieldStats,
    /// Percentiles 0, 1, …, 100 (linear interpolation between order statistics).
    pub percentiles: Vec<f64>,
}

/// Columns that are keys or indices, not measurements.
fn is_key(name: &str) -> bool {
    name == "step"
        || name.ends_with("_step")
        || name.ends_with("t_ns")
        || name.ends_with("_index")
        || name.ends_with("_id")
        || name == "rgbd_frame"
        || name == "counter"
}

/// `a + (b − a)·t` for `t ∈ [0, 1]` without overflow (`b − a` overflows for values near
/// ±f64::MAX of opposite signs).
fn lerp(a: f64, b: f64, t: f64) -> f64 {
    if t <= 0.0 || a == b {
        a
    } else if t >= 1.0 {
        b
    } else if (b - a).is_finite() {
        a + (b - a) * t
    } else {
        a * (1.0 - t) + b * t
    }
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    lerp(sorted[lo], sorted[hi], pos - lo as f64)
}

/// A power of two at least the largest magnitude of `v` (within 2^-1022 … 2^1023): moments
/// are computed on values divided by it, so no sum or square overflows and the statistics
/// of finite values are finite by construction. Dividing by a power of two is exact, so
/// ordinary values give the same bits as unscaled arithmetic.
fn scale_of(v: impl Iterator<Item = f64>) -> f64 {
    let max = v.map(f64::abs).fold(0.0, f64::max);
    let e = if max > 0.0 {
        max.log2().ceil().clamp(-1022.0, 1023.0) as i32
    } else {
        0
    };
    2f64.powi(e)
}

fn sketch(mut v: Vec<f64>) -> Option<FieldSketch> {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return None;
    }
    v.sort_unstable_by(f64::total_cmp);
    let n = v.len() as f64;
    let k = scale_of(v.iter().copied());
    let mean_k = v.iter().map(|x| x / k).sum::<f64>() / n;
    let var_k = v.iter().map(|x| (x / k - mean_k).powi(2)).sum::<f64>() / n;
    Some(FieldSketch {
        stats: FieldStats {
            count: v.len() as u64,
            min: v[0],
            max: v[v.len() - 1],
            mean: mean_k * k,
            std: var_k.sqrt() * k,
            q01: quantile(&v, 0.01),
            q99: quantile(&v, 0.99),
        },
        percentiles: (0..=100).map(|k| quantile(&v, k as f64 / 100.0)).collect(),
    })
}

/// Sketches of every numeric column of `batch` (Float64, Int32, Int64 and each component
/// `name[i]` of a fixed-size list), key columns excepted; nulls are skipped.
pub fn batch_sketches(batch: &RecordBatch) -> BTreeMap<String, FieldSketch> {
    let mut out = BTreeMap::new();
    let schema = batch.schema();
    for (f, col) in schema.fields().iter().zip(batch.columns()) {
        if is_key(f.name()) {
            continue;
        }
        let any = col.as_any();
        let values: Option<Vec<f64>> = if let Some(a) = any.downcast_ref::<Float64Array>() {
            Some(a.iter().flatten().collect())
        } else if let Some(a) = any.downcast_ref::<Int64Array>() {
            Some(a.iter().flatten().map(|x| x as f64).collect())
        } else if let Some(a) = any.downcast_ref::<Int32Array>() {
            Some(a.iter().flatten().map(|x| x as f64).collect())
        } else if let Some(a) = any.downcast_ref::<FixedSizeListArray>() {
            let n = a.value_length() as usize;
            if let Some(items) = a.values().as_any().downcast_ref::<Float64Array>() {
                for c in 0..n {
                    let v: Vec<f64> = (0..a.len())
                        .filter(|&r| a.is_valid(r) && items.is_valid(r * n + c))
                        .map(|r| items.value(r * n + c))
                        .collect();
                    if let Some(s) = sketch(v) {
                        out.insert(format!("{}[{c}]", f.name()), s);
                    }
                }
            }
            None
        } else {
            None
        };
        if let Some(s) = values.and_then(sketch) {
            out.insert(f.name().clone(), s);
        }
    }
    out
}

/// The mixture CDF of the cases at `x`.
fn mixture_cdf(parts: &[&FieldSketch], x: f64) -> f64 {
    let total: f64 = parts.iter().map(|p| p.stats.count as f64).sum();
    parts
        .iter()
        .map(|p| {
            let q = &p.percentiles;
            let f = if x < q[0] {
                0.0
            } else if x >= q[100] {
                1.0
            } else {
                let k = q.partition_point(|&v| v <= x).clamp(1, 100);
                let (a, b) = (q[k - 1], q[k]);
                // Halved: a difference of values near ±f64::MAX must not overflow.
                let frac = if b > a {
                    (x * 0.5 - a * 0.5) / (b * 0.5 - a * 0.5)
                } else {
                    1.0
                };
                ((k - 1) as f64 + frac) / 100.0
            };
            f * p.stats.count as f64
        })
        .sum::<f64>()
        / total
}

/// Merges the cases' sketches of one field.
pub fn merge(parts: &[&FieldSketch]) -> Option<FieldStats> {
    if parts.is_empty() {
        return None;
    }
    if parts.len() == 1 {
        return Some(parts[0].stats.clone());
    }
    let n: f64 = parts.iter().map(|p| p.stats.count as f64).sum();
    // Weighted by count shares and on values divided by the largest magnitude: finite.
    let k = scale_of(
        parts
            .iter()
            .flat_map(|p| [p.stats.min, p.stats.max, p.stats.mean, p.stats.std])
            .filter(|x| x.is_finite()),
    );
    let mean_k = parts
        .iter()
        .map(|p| p.stats.mean / k * p.stats.count as f64)
        .sum::<f64>()
        / n;
    let var_k: f64 = parts
        .iter()
        .map(|p| {
            let w = p.stats.count as f64 / n;
            w * ((p.stats.std / k).powi(2) + (p.stats.mean / k - mean_k).powi(2))
        })
        .sum();
    let mean = mean_k * k;
    let min = parts
        .iter()
        .map(|p| p.stats.min)
        .fold(f64::INFINITY, f64::min);
    let max = parts
        .iter()
        .map(|p| p.stats.max)
        .fold(f64::NEG_INFINITY, f64::max);
    let inv = |q: f64| {
        let (mut lo, mut hi) = (min, max);
        for _ in 0..100 {
            let mid = 0.5 * lo + 0.5 * hi;
            if mixture_cdf(parts, mid) < q {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * lo + 0.5 * hi
    };
    Some(FieldStats {
        count: n as u64,
        min,
        max,
        mean,
        std: var_k.sqrt() * k,
        q01: inv(0.01),
        q99: inv(0.99),
    })
}

/// Per family and field, the sketches of one case.
pub type CaseSketches = BTreeMap<String, BTreeMap<String, FieldSketch>>;

/// Dataset statistics per family and field from every case's sketches.
pub fn merge_cases<'a>(
    cases: impl IntoIterator<Item = &'a CaseSketches>,
) -> BTreeMap<String, BTreeMap<String, FieldStats>> {
    let mut by: BTreeMap<&str, BTreeMap<&str, Vec<&FieldSketch>>> = BTreeMap::new();
    for c in cases {
        for (fam, fields) in c {
            for (name, s) in fields {
                by.entry(fam).or_default().entry(name).or_default().push(s);
            }
        }
    }
    by.into_iter()
        .map(|(fam, fields)| {
            (
                fam.to_string(),
                fields
                    .into_iter()
                    .filter_map(|(n, parts)| merge(&parts).map(|s| (n.to_string(), s)))
                    .collect(),
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn per_column_statistics_match_numpy_conventions() {
        let v: Vec<Option<f64>> = (0..=100).map(|i| Some(i as f64)).chain([None]).collect();
        let b = RecordBatch::try_from_iter(vec![
            ("x", Arc::new(Float64Array::from(v)) as _),
            ("step", Arc::new(Int64Array::from_iter_values(0..102)) as _),
        ])
        .unwrap();
        let s = batch_sketches(&b);
        assert!(!s.contains_key("step"), "keys are not statistics");
        let x = &s["x"].stats;
        assert_eq!((x.count, x.min, x.max, x.mean), (101, 0.0, 100.0, 50.0));
        // numpy.std(range(101)) = 29.154759…; numpy.quantile(…, 0.01) = 1.0
        assert!((x.std - 29.154_759_474_226_5).abs() < 1e-9);
        assert_eq!((x.q01, x.q99), (1.0, 99.0));
    }

    #[test]
    fn extreme_values_give_finite_statistics() {
        // Issue 18 finding 1: 1e308 overflowed the sums and squares to inf (JSON null).
        let v = vec![1e308, -1e308, 0.0, 1.5, f64::MAX];
        let s = sketch(v.clone()).unwrap();
        let all = [
            s.stats.mean,
            s.stats.std,
            s.stats.q01,
            s.stats.q99,
            s.stats.min,
            s.stats.max,
        ];
        assert!(all.iter().all(|x| x.is_finite()), "{s:?}");
        assert!(s.percentiles.iter().all(|x| x.is_finite()));
        let other = sketch(vec![-f64::MAX, 2.0, 3.0]).unwrap();
        let m = merge(&[&s, &other]).unwrap();
        for x in [m.mean, m.std, m.q01, m.q99] {
            assert!(x.is_finite(), "{m:?}");
        }
        // Ordinary values are unchanged by the scaling (to rounding).
        let plain = sketch((0..101).map(f64::from).collect()).unwrap();
        assert!((plain.stats.std - 29.154_759_474_226_5).abs() < 1e-9);
        assert!((plain.stats.mean - 50.0).abs() < 1e-12);
        assert!(serde_json::to_string(&m).unwrap().contains("\"std\":"));
    }

    #[test]
    fn merged_statistics_agree_with_the_pooled_values() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let a: Vec<f64> = (0..5000).map(|_| rng.random_range(0.0..10.0)).collect();
        let b: Vec<f64> = (0..20000).map(|_| rng.random_range(5.0..30.0)).collect();
        let (sa, sb) = (sketch(a.clone()).unwrap(), sketch(b.clone()).unwrap());
        let m = merge(&[&sa, &sb]).unwrap();
        let pooled = sketch([a, b].concat()).unwrap().stats;
        assert_eq!(
            (m.count, m.min, m.max),
            (pooled.count, pooled.min, pooled.max)
        );
        assert!((m.mean - pooled.mean).abs() < 1e-9);
        assert!((m.std - pooled.std).abs() < 1e-9);
        // Quantiles from sketches: within 0.1 % of the range.
        assert!(
            (m.q01 - pooled.q01).abs() < 0.03,
            "{} vs {}",
            m.q01,
            pooled.q01
        );
        assert!(
            (m.q99 - pooled.q99).abs() < 0.03,
            "{} vs {}",
            m.q99,
            pooled.q99
        );
    }
}
