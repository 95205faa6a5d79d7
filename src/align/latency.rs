//! Residual tracker–robot latency by cross-correlating a frame-invariant motion signal: the
//! angular speed of the end-effector, seen by the tracker (marker rotation) and by the robot
//! (TCP rotation). Both are the same rigid body, so the magnitudes agree whatever the frames
//! and lever arms. The search is coarse-to-fine as in PLUS temporal calibration: 10 ms steps
//! over ±0.5 s, then 1 ms steps around the coarse peak, then a parabola through the best
//! three lags. Too little motion is refused, not guessed.

use nalgebra::{Quaternion, UnitQuaternion};
use rayon::prelude::*;
use serde::Serialize;

/// Search options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatencyOptions {
    /// Largest latency searched, either sign, ns (default 0.5 s).
    pub search_ns: i64,
    /// Smallest total rotation of the end-effector over the overlap, degrees (default 90°).
    pub min_motion_deg: f64,
    /// Smallest peak correlation accepted (default 0.8).
    pub min_correlation: f64,
    /// Refine to 1 ms and measure the spread over quarters (default); `false` stops at the
    /// 10 ms level with a parabolic peak (a seed for the motion-based calibration).
    pub fine: bool,
}

impl Default for LatencyOptions {
    fn default() -> Self {
        LatencyOptions {
            search_ns: 500_000_000,
            min_motion_deg: 90.0,
            min_correlation: 0.8,
            fine: true,
        }
    }
}

/// The estimate and the evidence for it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LatencyEstimate {
    /// A tracker sample at reference time `t` (clock model applied) was measured at
    /// `t − latency_ns`, relative to the robot's own time stamps.
    pub latency_ns: i64,
    /// Normalised cross-correlation at the peak.
    pub peak_correlation: f64,
    /// Standard error of the lag from the spread of the lags found in each quarter of the
    /// recording, ns (at least 0.5 ms).
    pub uncertainty_ns: i64,
    /// Total end-effector rotation seen in the overlap, degrees.
    pub motion_deg: f64,
    /// The coarse correlation curve: `(lag_ns, correlation)`.
    pub coarse_curve: Vec<(i64, f64)>,
}

/// An angular-speed signal: rotation samples in reference time.
#[derive(Debug, Clone, Copy)]
pub struct RotationSignal<'a> {
    /// Sample times, reference clock, increasing.
    pub t_ns: &'a [i64],
    /// Whether each sample is usable.
    pub valid: &'a [bool],
    /// Unit quaternions `[w, x, y, z]`.
    pub rotation_wxyz: &'a [[f64; 4]],
}

fn uq(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// Angular speed (deg/s) at the midpoints of consecutive valid samples, computed once per
/// signal and resampled for each search step by [`AngularSpeed::resample`].
struct AngularSpeed {
    t_mid: Vec<i64>,
    w: Vec<f64>,
    /// Total rotation, degrees.
    total_deg: f64,
}

impl AngularSpeed {
    fn of(s: &RotationSignal) -> AngularSpeed {
        let mut t_mid = Vec::with_capacity(s.t_ns.len());
        let mut w = Vec::with_capacity(s.t_ns.len());
        let mut total_deg = 0.0;
        for k in 1..s.t_ns.len() {
            if !(s.valid[k] && s.valid[k - 1]) {
                continue;
            }
            let dt = (s.t_ns[k] - s.t_ns[k - 1]) as f64 * 1e-9;
            if dt <= 0.0 || dt > 0.1 {
                continue;
            }
            let a = uq(s.rotation_wxyz[k - 1])
                .angle_to(&uq(s.rotation_wxyz[k]))
                .to_degrees();
            total_deg += a;
            t_mid.push(s.t_ns[k - 1] + (s.t_ns[k] - s.t_ns[k - 1]) / 2);
            w.push(a / dt);
        }
        AngularSpeed {
            t_mid,
            w,
            total_deg,
        }
    }

    /// The speed resampled linearly onto `start + k·step`, `k < len` (NaN where no two
    /// midpoints at most 100 ms apart bracket the time).
    fn resample(&self, start: i64, step: i64, len: usize) -> Vec<f64> {
        let (t_mid, w) = (&self.t_mid, &self.w);
        let mut out = vec![f64::NAN; len];
        let mut j = 0usize;
        for (k, o) in out.iter_mut().enumerate() {
            let t = start + k as i64 * step;
            while j + 1 < t_mid.len() && t_mid[j + 1] < t {
                j += 1;
            }
            if j + 1 < t_mid.len()
                && t_mid[j] <= t
                && t <= t_mid[j + 1]
                && t_mid[j + 1] - t_mid[j] <= 100_000_000
            {
                let f = (t - t_mid[j]) as f64 / (t_mid[j + 1] - t_mid[j]) as f64;
                *o = w[j] + (w[j + 1] - w[j]) * f;
            }
        }
        out
    }
}

/// Normalised correlation of `a[k]` with `b[k − lag]` over the samples where both exist.
fn correlation(a: &[f64], b: &[f64], lag: isize) -> f64 {
    correlation_in(a, b, lag, 0..a.len())
}

/// [`correlation`] over the samples `k ∈ range` of `a` only.
fn correlation_in(a: &[f64], b: &[f64], lag: isize, range: std::ops::Range<usize>) -> f64 {
    let (mut n, mut sa, mut sb, mut saa, mut sbb, mut sab) = (0f64, 0f64, 0f64, 0f64, 0f64, 0f64);
    // The part of `range` where `b[k − lag]` exists, as two aligned slices.
    let lo = range.start.max(lag.max(0) as usize);
    let hi = range
        .end
        .min(a.len())
        .min((b.len() as isize + lag).max(0) as usize);
    if lo < hi {
        let (xs, ys) = (
            &a[lo..hi],
            &b[(lo as isize - lag) as usize..(hi as isize - lag) as usize],
        );
        for (&x, &y) in xs.iter().zip(ys) {
            if x.is_nan() || y.is_nan() {
                continue;
            }
            n += 1.0;
            sa += x;
            sb += y;
            saa += x * x;
            sbb += y * y;
            sab += x * y;
        }
    }
    if n < 100.0 {
        return f64::NAN;
    }
    let cov = sab / n - sa / n * (sb / n);
    let va = saa / n - (sa / n).powi(2);
    let vb = sbb / n - (sb / n).powi(2);
    if va <= 0.0 || vb <= 0.0 {
        f64::NAN
    } else {
        cov / (va * vb).sqrt()
    }
}

/// Sub-step shift (ns) of the peak at `lag` of a 1 ms curve: the vertex of the parabola
/// through the peak and its neighbours, within ±0.5 ms.
fn refine(curve: &[(i64, f64)], lag: i64) -> i64 {
    let Some(i) = curve.iter().position(|p| p.0 == lag) else {
        return 0;
    };
    if i == 0 || i + 1 >= curve.len() {
        return 0;
    }
    let (ym, y0, yp) = (curve[i - 1].1, curve[i].1, curve[i + 1].1);
    let denom = ym - 2.0 * y0 + yp;
    if denom < 0.0 && denom.is_finite() {
        ((0.5 * (ym - yp) / denom).clamp(-0.5, 0.5) * 1e6).round() as i64
    } else {
        0
    }
}

/// Estimates the latency of `tracker` relative to `robot` (both in reference time, the
/// tracker without any latency correction).
pub fn estimate_latency(
    tracker: &RotationSignal,
    robot: &RotationSignal,
    options: &LatencyOptions,
) -> Result<LatencyEstimate, String> {
    let first = |s: &RotationSignal| s.t_ns.first().copied();
    let last = |s: &RotationSignal| s.t_ns.last().copied();
    let (Some(a0), Some(a1), Some(b0), Some(b1)) =
        (first(tracker), last(tracker), first(robot), last(robot))
    else {
        return Err("a stream is empty".into());
    };
    let start = a0.max(b0);
    let end = a1.min(b1);
    if end - start < 4 * options.search_ns {
        return Err(format!(
            "the tracker and robot streams overlap for {:.1} s; at least {:.1} s are needed",
            (end - start).max(0) as f64 * 1e-9,
            (4 * options.search_ns) as f64 * 1e-9
        ));
    }
    type Searched = (Vec<(i64, f64)>, Vec<f64>, Vec<f64>);
    let (tracker_speed, robot_speed) = (AngularSpeed::of(tracker), AngularSpeed::of(robot));
    let search = |step: i64, centre: i64, half: i64| -> Result<Searched, String> {
        let len = ((end - start) / step) as usize;
        let a = tracker_speed.resample(start, step, len);
        let b = robot_speed.resample(start, step, len);
        let lags = (centre - half) / step..=(centre + half) / step;
        let curve: Vec<(i64, f64)> = lags
            .into_par_iter()
            .map(|l| (l * step, correlation(&a, &b, l as isize)))
            .collect();
        Ok((curve, a, b))
    };
    let motion_deg = tracker_speed.total_deg;
    // Coarse steps of a hundredth of the search (at least 10 ms), then 10 ms, then 1 ms: a
    // search over seconds costs about as much as one over half a second.
    let coarse_step = (options.search_ns / 100).max(10_000_000);
    let (coarse, _, _) = search(coarse_step, 0, options.search_ns)?;
    if motion_deg < options.min_motion_deg {
        return Err(format!(
            "too little motion to estimate the latency: the end-effector turns {motion_deg:.1}° in total (at least {}° needed)",
            options.min_motion_deg
        ));
    }
    let best = |c: &[(i64, f64)]| {
        c.iter()
            .copied()
            .filter(|p| p.1.is_finite())
            .max_by(|x, y| x.1.total_cmp(&y.1))
    };
    let (mut coarse_lag, _) = best(&coarse).ok_or("no overlap at any lag")?;
    if coarse_step > 10_000_000 {
        let (mid, _, _) = search(10_000_000, coarse_lag, 2 * coarse_step)?;
        coarse_lag = best(&mid).ok_or("no overlap at any lag")?.0;
    }
    if !options.fine {
        let (mid, _, _) = search(10_000_000, coarse_lag, 30_000_000)?;
        let (lag, peak) = best(&mid).ok_or("no overlap at any lag")?;
        if peak < options.min_correlation {
            return Err(format!(
                "the angular speeds correlate only {peak:.3} at the best lag (at least {} needed): the streams may not show the same motion",
                options.min_correlation
            ));
        }
        // The parabola through the 10 ms neighbours, in 10 ms units.
        let refine10 = {
            let i = mid.iter().position(|p| p.0 == lag).unwrap_or(0);
            if i == 0 || i + 1 >= mid.len() {
                0
            } else {
                let (ym, y0, yp) = (mid[i - 1].1, mid[i].1, mid[i + 1].1);
                let den = ym - 2.0 * y0 + yp;
                if den < 0.0 && den.is_finite() {
                    ((0.5 * (ym - yp) / den).clamp(-0.5, 0.5) * 1e7).round() as i64
                } else {
                    0
                }
            }
        };
        return Ok(LatencyEstimate {
            latency_ns: lag + refine10,
            peak_correlation: peak,
            uncertainty_ns: 5_000_000,
            motion_deg,
            coarse_curve: coarse,
        });
    }
    let (fine, a, b) = search(1_000_000, coarse_lag, 15_000_000)?;
    let (mut lag, peak) = best(&fine).ok_or("no overlap at any fine lag")?;
    if peak < options.min_correlation {
        return Err(format!(
            "the angular speeds correlate only {peak:.3} at the best lag (at least {} needed): the streams may not show the same motion",
            options.min_correlation
        ));
    }
    lag += refine(&fine, lag);
    // Uncertainty: the spread of the lag found in each quarter of the recording (σ of the
    // mean of four independent estimates), at least 0.5 ms.
    let quarter = a.len() / 4;
    let mut lags = Vec::new();
    for q in 0..4 {
        let range = q * quarter..(q + 1) * quarter;
        let curve: Vec<(i64, f64)> = fine
            .par_iter()
            .map(|&(l, _)| {
                (
                    l,
                    correlation_in(&a, &b, (l / 1_000_000) as isize, range.clone()),
                )
            })
            .collect();
        if let Some((l, _)) = best(&curve) {
            lags.push((l + refine(&curve, l)) as f64);
        }
    }
    let uncertainty_ns = if lags.len() >= 2 {
        let m = lags.iter().sum::<f64>() / lags.len() as f64;
        let var = lags.iter().map(|l| (l - m).powi(2)).sum::<f64>() / (lags.len() - 1) as f64;
        ((var / lags.len() as f64).sqrt().round() as i64).max(500_000)
    } else {
        options.search_ns
    };
    Ok(LatencyEstimate {
        latency_ns: lag,
        peak_correlation: peak,
        uncertainty_ns,
        motion_deg,
        coarse_curve: coarse,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn signal(t0: i64, period: i64, n: usize, delay: i64) -> (Vec<i64>, Vec<bool>, Vec<[f64; 4]>) {
        // A rotation about a fixed axis whose angle follows a sum of sines: a known rotation
        // at physical time s is reported at s + delay.
        let t: Vec<i64> = (0..n as i64).map(|k| t0 + k * period).collect();
        let rot = t
            .iter()
            .map(|&ti| {
                let s = (ti - delay) as f64 * 1e-9;
                let a = 0.6 * (1.3 * s).sin() + 0.3 * (3.7 * s + 1.0).sin() + 0.2 * (0.4 * s).cos();
                let q = UnitQuaternion::from_axis_angle(&nalgebra::Vector3::y_axis(), a);
                [q.w, q.i, q.j, q.k]
            })
            .collect();
        (t, vec![true; n], rot)
    }

    #[test]
    fn recovers_a_known_delay_to_a_millisecond() {
        for delay in [-37_400_000i64, 0, 12_300_000, 230_000_000] {
            let (ta, va, ra) = signal(0, 16_666_667, 3600, delay);
            let (tb, vb, rb) = signal(5_000_000, 8_000_000, 7500, 0);
            let a = RotationSignal {
                t_ns: &ta,
                valid: &va,
                rotation_wxyz: &ra,
            };
            let b = RotationSignal {
                t_ns: &tb,
                valid: &vb,
                rotation_wxyz: &rb,
            };
            let e = estimate_latency(&a, &b, &LatencyOptions::default()).unwrap();
            assert!((e.latency_ns - delay).abs() <= 1_000_000, "{delay}: {e:?}");
            assert!(e.peak_correlation > 0.99);
        }
    }

    #[test]
    fn refuses_without_motion_or_overlap() {
        let t: Vec<i64> = (0..3000).map(|k| k * 10_000_000).collect();
        let v = vec![true; t.len()];
        let still = vec![[1.0, 0.0, 0.0, 0.0]; t.len()];
        let s = RotationSignal {
            t_ns: &t,
            valid: &v,
            rotation_wxyz: &still,
        };
        let e = estimate_latency(&s, &s, &LatencyOptions::default()).unwrap_err();
        assert!(e.contains("too little motion"), "{e}");
        let late: Vec<i64> = t.iter().map(|x| x + 40_000_000_000).collect();
        let s2 = RotationSignal {
            t_ns: &late,
            valid: &v,
            rotation_wxyz: &still,
        };
        let e = estimate_latency(&s, &s2, &LatencyOptions::default()).unwrap_err();
        assert!(e.contains("overlap"), "{e}");
    }
}
