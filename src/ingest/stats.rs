//! Per-stream statistics for `arthrocut inspect`: sample count, span, median rate and
//! jitter, gaps longer than two periods, duplicate or backwards timestamps, status counts.

use std::collections::BTreeMap;

use serde::Serialize;

/// What `inspect` reports for one stream.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StreamStats {
    /// Stream name, e.g. `tracker/SawArray-8700449`.
    pub name: String,
    /// Number of samples.
    pub samples: usize,
    /// First device timestamp, ns.
    pub first_ns: Option<i64>,
    /// Last device timestamp, ns.
    pub last_ns: Option<i64>,
    /// `last − first`, s.
    pub span_s: f64,
    /// Median sample period, ns.
    pub median_period_ns: Option<i64>,
    /// `1 / median period`, Hz.
    pub median_rate_hz: Option<f64>,
    /// 95th percentile of |period − median|, ns.
    pub jitter_p95_ns: Option<i64>,
    /// Gaps longer than two median periods: `(from_ns, to_ns)`.
    pub gaps: Vec<(i64, i64)>,
    /// Consecutive samples with the same timestamp.
    pub duplicate_timestamps: usize,
    /// Consecutive samples whose timestamp goes backwards.
    pub backwards_timestamps: usize,
    /// Samples per status (e.g. `ok`, `missing`), when the stream has statuses.
    pub status_counts: BTreeMap<String, usize>,
    /// Extra facts (dropped frames, wrapped counters, unknown event types …).
    pub notes: Vec<String>,
}

impl StreamStats {
    /// Statistics of a timestamp column.
    pub fn from_times(name: impl Into<String>, t_ns: &[i64]) -> Self {
        let mut periods: Vec<i64> = t_ns.windows(2).map(|w| w[1] - w[0]).collect();
        let duplicate_timestamps = periods.iter().filter(|&&d| d == 0).count();
        let backwards_timestamps = periods.iter().filter(|&&d| d < 0).count();
        let mut sorted = periods.clone();
        sorted.sort_unstable();
        let median = (!sorted.is_empty()).then(|| sorted[sorted.len() / 2]);
        // Jitter of the regular periods: intervals that span a drop (> 1.5 periods) are gaps.
        let jitter = median.and_then(|m| {
            let mut dev: Vec<i64> = periods
                .iter()
                .filter(|&&p| 2 * p <= 3 * m)
                .map(|p| (p - m).abs())
                .collect();
            dev.sort_unstable();
            (!dev.is_empty()).then(|| dev[((dev.len() as f64 * 0.95) as usize).min(dev.len() - 1)])
        });
        let gaps = match median {
            Some(m) if m > 0 => t_ns
                .windows(2)
                .filter(|w| w[1] - w[0] > 2 * m)
                .map(|w| (w[0], w[1]))
                .collect(),
            _ => Vec::new(),
        };
        periods.clear();
        let (first, last) = (t_ns.first().copied(), t_ns.last().copied());
        StreamStats {
            name: name.into(),
            samples: t_ns.len(),
            first_ns: first,
            last_ns: last,
            span_s: match (first, last) {
                (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
                _ => 0.0,
            },
            median_period_ns: median,
            median_rate_hz: median.filter(|&m| m > 0).map(|m| 1e9 / m as f64),
            jitter_p95_ns: jitter,
            gaps,
            duplicate_timestamps,
            backwards_timestamps,
            status_counts: BTreeMap::new(),
            notes: Vec::new(),
        }
    }

    /// Adds status counts.
    pub fn with_statuses<S: std::fmt::Debug>(
        mut self,
        statuses: impl IntoIterator<Item = S>,
    ) -> Self {
        for s in statuses {
            *self
                .status_counts
                .entry(snake(&format!("{s:?}")))
                .or_default() += 1;
        }
        self
    }

    /// Percentage of samples whose status is not `ok`.
    pub fn percent_not_ok(&self) -> f64 {
        let total: usize = self.status_counts.values().sum();
        if total == 0 {
            return 0.0;
        }
        let ok = self.status_counts.get("ok").copied().unwrap_or(0);
        100.0 * (total - ok) as f64 / total as f64
    }
}

fn snake(s: &str) -> String {
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if c.is_uppercase() {
            if i > 0 {
                out.push('_');
            }
            out.extend(c.to_lowercase());
        } else {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_jitter_gaps_and_order() {
        let t = [0, 10, 20, 30, 70, 80, 80, 75];
        let s = StreamStats::from_times("x", &t);
        assert_eq!(s.samples, 8);
        assert_eq!(s.median_period_ns, Some(10));
        assert_eq!(s.gaps, vec![(30, 70)]);
        assert_eq!((s.duplicate_timestamps, s.backwards_timestamps), (1, 1));
        use crate::ingest::stream::PoseStatus::{Ok, TooFewMarkers};
        let s = s.with_statuses([Ok, Ok, TooFewMarkers, Ok]);
        assert_eq!(s.status_counts["too_few_markers"], 1);
        assert!((s.percent_not_ok() - 25.0).abs() < 1e-12);
    }
}
