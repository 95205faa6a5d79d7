//! Clock fitting: one [`ClockModel`] per stream mapping its device clock onto the case's
//! reference clock (the console host), estimated from the stream's own evidence and
//! recorded as a [`ClockFit`] with its residuals and uncertainty for the case's provenance.
//!
//! Evidence per stream (docs/case-format.md §3 "Clocks", §7–§9):
//!
//! | Stream | Evidence | Physics | Estimator |
//! |---|---|---|---|
//! | console | — | it *is* the reference clock | identity |
//! | tracker | console `sync` events naming an NDI frame | logged ≥ `tracker_sync_min_delay_ns` after the frame's `Time [sec]` | lower envelope |
//! | robot | console `sync` commands ↔ digital-output edges in the RTDE log; skew also from the MCAP joint states' `log_time` against `header.stamp` | the edge shows in the first row at or after command + [min, max] delay; a message arrives after its stamp | posterior mean over the feasible set (with the arrivals' lower-envelope skew as a prior), else upper envelope |
//! | robot_mcap | `header.stamp` is the controller clock | same clock as the RTDE log | copied from `robot` |
//! | camera | `hw_timestamp` paired with `arrival_unix_ns` | arrival ≥ capture + `camera_min_arrival_delay_ns` | lower envelope |
//!
//! Why envelopes and not least squares: every delay here is one-sided (a message cannot
//! arrive before it is sent), so the observations scatter on one side of the true line.
//! Least squares would land in the middle of the delay distribution — biased by its mean
//! and dragged by every late message. The line under all points (Moon, Skelly & Towsley
//! 1999: maximise the line at the mean device time subject to lying below every point, an
//! edge of the lower convex hull) converges like 1/n instead of 1/√n and ignores late
//! outliers. Points *below* the envelope are impossible physically (a mis-associated sync);
//! they are gated first against a Theil–Sen fit (|residual − median| > `gate_mads` · 1.4826 ·
//! MAD on the low side) and reported as outliers.
//!
//! The known minimum delays are options ([`ClockFitOptions`]); their defaults are the values
//! docs/case-format.md states. A minimum delay that is wrong shifts the offset by the error
//! and nothing in the data can tell (the same holds for librealsense's global time).
//!
//! Arithmetic is centred: device times relative to the evidence's mean device time, offsets
//! relative to their median, in f64 — never 1.7e18 ns times a skew.

use std::path::Path;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::ingest::case_streams::{Case, Streams};
use crate::ingest::console::{ConsoleEvent, ConsoleLog};
use crate::ingest::stream::{RgbdIndex, RobotStream, TimeSource, TrackingLog};
use crate::time::{ClockModel, NS_PER_S};

/// Options of the clock fits. The defaults are the delays docs/case-format.md documents.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClockFitOptions {
    /// Least delay between a tracker frame's `Time [sec]` and the console logging its
    /// `sync` event, ns (§9: 0.4 ms).
    pub tracker_sync_min_delay_ns: i64,
    /// Least delay between a console digital-output command and the controller applying
    /// it, ns (§9: 0.6 ms).
    pub robot_output_min_delay_ns: i64,
    /// Greatest such delay, ns (§9: 1.8 ms); `None` when unknown (one-sided fit).
    pub robot_output_max_delay_ns: Option<i64>,
    /// Least delay between an RGB-D capture and its host arrival, ns (§8: 4 ms).
    pub camera_min_arrival_delay_ns: i64,
    /// Least delay between a robot sample's controller stamp and its host arrival (MCAP
    /// `log_time`), ns (§7: 0.3 ms). Sets the robot's offset when it has no output syncs.
    pub robot_arrival_min_delay_ns: i64,
    /// How well that least arrival delay is known (1 σ), ns (default 0.1 ms): weighs the
    /// arrivals' offset against the output syncs'.
    pub robot_arrival_delay_sd_ns: i64,
    /// The robot log's own latency: a row stamped `t` holds the state of `robot(t) − it`, ns
    /// (default 0).
    pub robot_log_latency_ns: i64,
    /// The tracker latency assumed when no shared event separates it from the tracker
    /// clock's offset, ns (default 0).
    pub tracker_latency_ns: i64,
    /// Largest span uncertainty (offset 1 σ + skew 1 σ over half the span) a build accepts
    /// without opting in, ns (default 1 ms).
    pub max_uncertainty_ns: i64,
    /// The motion-based tracker–robot calibration.
    pub motion: super::motion::MotionOptions,
    /// Modulus at which the camera's hardware timestamp wraps, ns: a fall by more than half
    /// of it is unwrapped, any other fall is an error. RealSense hardware timestamps are
    /// 32-bit µs counters (2^32 µs ≈ 71.6 min). `None`: every fall is an error.
    pub camera_timestamp_modulus_ns: Option<i64>,
    /// Fewest evidence pairs (sync events, frames) a fit accepts.
    pub min_pairs: usize,
    /// Outlier gate, in robust standard deviations (1.4826 · MAD) from the median residual.
    pub gate_mads: f64,
    /// Fits on the first and on the second half of a stream's evidence that differ by more
    /// than this at the boundary mean the clock stepped: an error, ns.
    pub max_step_ns: i64,
}

impl Default for ClockFitOptions {
    fn default() -> Self {
        ClockFitOptions {
            tracker_sync_min_delay_ns: 400_000,
            robot_output_min_delay_ns: 600_000,
            robot_output_max_delay_ns: Some(1_800_000),
            camera_min_arrival_delay_ns: 4_000_000,
            robot_arrival_min_delay_ns: 300_000,
            robot_arrival_delay_sd_ns: 100_000,
            robot_log_latency_ns: 0,
            tracker_latency_ns: 0,
            max_uncertainty_ns: 1_000_000,
            motion: super::motion::MotionOptions::default(),
            camera_timestamp_modulus_ns: Some((1i64 << 32) * 1_000),
            min_pairs: 3,
            gate_mads: 5.0,
            max_step_ns: 5_000_000,
        }
    }
}

impl ClockFitOptions {
    /// The defaults with every `[clock]` setting of `case.toml` applied.
    pub fn from_hints(h: &crate::ingest::case::ClockHints) -> Self {
        let ns = |ms: f64| (ms * 1e6).round() as i64;
        let mut o = ClockFitOptions::default();
        if let Some(v) = h.tracker_sync_min_delay_ms {
            o.tracker_sync_min_delay_ns = ns(v);
        }
        if let Some(d) = &h.robot_output_delay_ms {
            o.robot_output_min_delay_ns = d.first().copied().map_or(0, ns);
            o.robot_output_max_delay_ns = d.get(1).copied().map(ns);
        }
        if let Some(v) = h.robot_arrival_min_delay_ms {
            o.robot_arrival_min_delay_ns = ns(v);
        }
        if let Some(v) = h.robot_log_latency_ms {
            o.robot_log_latency_ns = ns(v);
        }
        if let Some(v) = h.camera_min_arrival_delay_ms {
            o.camera_min_arrival_delay_ns = ns(v);
        }
        if let Some(v) = h.tracker_latency_ms {
            o.tracker_latency_ns = ns(v);
        }
        if let Some(v) = h.max_uncertainty_ms {
            o.max_uncertainty_ns = ns(v);
        }
        if let Some(v) = h.motion_search_s {
            o.motion.search_ns = ns(v * 1e3);
        }
        if let Some([mm, deg]) = h.tracker_noise {
            o.motion.translation_sigma_mm = mm;
            o.motion.rotation_sigma_deg = deg;
        }
        o
    }
}

/// What a clock fit was made from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Evidence {
    /// The stream is on the reference clock.
    Reference,
    /// Console `sync` events naming tracker frames.
    TrackerSyncs,
    /// Console digital-output commands matched to output edges in the robot log.
    RobotOutputSyncs,
    /// Those output syncs (the offset) combined with the MCAP joint states' `log_time`
    /// arrivals against their `header.stamp` (the skew, from their lower envelope).
    RobotOutputSyncsAndArrivals,
    /// Device timestamps paired with host arrival times (RGB-D `frames.csv`).
    ArrivalTimes,
    /// Another stream's fit, because both are stamped by the same clock.
    SameClockAsRobot,
    /// Host arrivals of the robot's samples (MCAP `log_time` against `header.stamp`): offset
    /// and skew from their lower envelope, no output syncs.
    RobotArrivals,
    /// The tracker's skew (and its measurement time) from the motion-based calibration
    /// against the robot, its offset from the console sync events: the two together
    /// separate the tracker's latency from its clock.
    TrackerSyncsAndMotion,
    /// The motion-based calibration against the robot alone (separately logged streams):
    /// the fit is the measurement time plus the assumed latency (`clock.tracker_latency_ms`).
    Motion,
}

/// The estimator that produced a fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FitMethod {
    /// No fit: the identity.
    Identity,
    /// Median of pairwise slopes, median intercept (symmetric noise).
    TheilSen,
    /// The line under every point (one-sided positive delays).
    LowerEnvelope,
    /// The line over every point (the device event follows the reference one).
    UpperEnvelope,
    /// The centroid of the set of (offset, skew) consistent with two-sided delay bounds.
    FeasibleSet,
    /// The posterior mean over that set for output edges (uniform delay, uniform row phase).
    OutputEdgePosterior,
    /// Copied from another stream's fit.
    Copied,
    /// Gauss–Newton on pose residuals (motion-based calibration), offset from the lower
    /// envelope of the syncs against it when there are syncs.
    PoseResiduals,
}

/// The outcome of one estimator on (device, reference) pairs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LineFit {
    /// The fitted map (device epoch = the evidence's mean device time).
    pub model: ClockModel,
    /// Pairs (constraints) given.
    pub pairs: usize,
    /// Pairs used after gating outliers.
    pub inliers: usize,
    /// RMS of the inliers' residuals, ns. Theil–Sen: `t_ref − model(t_dev)`; envelope and
    /// feasible-set fits: each constraint's slack (≥ 0; the delay beyond the minimum).
    pub residual_rms_ns: f64,
    /// Largest |residual| among the inliers, ns.
    pub residual_max_ns: i64,
    /// Uncertainty of the offset at the device epoch, ns: Theil–Sen 1 σ (from the MAD);
    /// envelope: the larger of the split-half spread (even/odd half fits against the full
    /// fit) and the rms error an exponential delay tail of the observed mean slack gives
    /// (2.4·m/n; skew 8·m/(n·span), from simulation); feasible set: half its extent (a
    /// bound when the delay bounds hold); output edges: the posterior standard deviation.
    pub offset_uncertainty_ns: f64,
    /// Uncertainty of the skew, ppm, in the same sense.
    pub skew_uncertainty_ppm: f64,
}

/// One stream's clock, for the case's provenance.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClockFit {
    /// `console`, `tracker`, `robot`, `robot_mcap` or `camera`.
    pub stream: String,
    /// What the fit was made from.
    pub evidence: Evidence,
    /// How.
    pub method: FitMethod,
    /// Device clock → reference clock.
    pub model: ClockModel,
    /// Evidence pairs (constraints) found.
    pub pairs: usize,
    /// Pairs used after gating.
    pub inliers: usize,
    /// See [`LineFit::residual_rms_ns`].
    pub residual_rms_ns: f64,
    /// See [`LineFit::residual_max_ns`].
    pub residual_max_ns: i64,
    /// See [`LineFit::offset_uncertainty_ns`].
    pub offset_uncertainty_ns: f64,
    /// See [`LineFit::skew_uncertainty_ppm`].
    pub skew_uncertainty_ppm: f64,
    /// Minimum delay subtracted from the evidence, ns.
    pub assumed_min_delay_ns: i64,
    /// Maximum delay assumed, ns (feasible-set fits only).
    pub assumed_max_delay_ns: Option<i64>,
    /// Device-time range of the evidence `[first, last]`: where the model is measured
    /// rather than extrapolated.
    pub device_span_ns: [i64; 2],
    /// What else the fit found (association, counter rate, fallbacks, skipped events).
    pub notes: Vec<String>,
    /// The evidence pairs `(device, reference − min delay)` the fit was made from, for a
    /// later stage that combines them with other evidence (not serialised).
    #[serde(skip)]
    pub evidence_pairs: Vec<(i64, i64)>,
}

impl ClockFit {
    /// 1 σ of the model over its evidence: the offset's plus the skew's over half the
    /// device span, ns.
    pub fn span_uncertainty_ns(&self) -> f64 {
        let half = (self.device_span_ns[1] - self.device_span_ns[0]).max(0) as f64 / 2.0;
        self.offset_uncertainty_ns + self.skew_uncertainty_ppm * 1e-6 * half
    }
}

impl ClockFit {
    fn new(stream: &str, evidence: Evidence, method: FitMethod, fit: &LineFit) -> Self {
        ClockFit {
            stream: stream.into(),
            evidence,
            method,
            model: fit.model,
            pairs: fit.pairs,
            inliers: fit.inliers,
            residual_rms_ns: fit.residual_rms_ns,
            residual_max_ns: fit.residual_max_ns,
            offset_uncertainty_ns: fit.offset_uncertainty_ns,
            skew_uncertainty_ppm: fit.skew_uncertainty_ppm,
            assumed_min_delay_ns: 0,
            assumed_max_delay_ns: None,
            device_span_ns: [0, 0],
            notes: Vec::new(),
            evidence_pairs: Vec::new(),
        }
    }
}

/// The clocks of a case: the reference and one fit per stream present.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClockFits {
    /// Name of the reference clock (`console`).
    pub reference: String,
    /// Options the fits were made with.
    pub options: ClockFitOptions,
    /// One fit per stream, in the order console, tracker, robot, robot_mcap, camera (the
    /// tracker last when the align stage completed it from the motion).
    pub fits: Vec<ClockFit>,
    /// Streams with no fit from their own evidence, and why: the align stage completes the
    /// tracker from the motion-based calibration, or refuses.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub pending: Vec<(String, String)>,
}

impl ClockFits {
    /// The fits whose span uncertainty is over their limit, as `(stream, uncertainty ns,
    /// limit ns)`: `max_uncertainty_ns` for every stream but the camera, whose frames are
    /// matched within half a capture period: its limit is the larger of that and a
    /// twentieth of the period.
    pub fn over_limit(&self, camera_period_ns: Option<i64>) -> Vec<(String, f64, f64)> {
        let max = self.options.max_uncertainty_ns as f64;
        self.fits
            .iter()
            .filter_map(|f| {
                let limit = if f.stream == "camera" {
                    max.max(camera_period_ns.unwrap_or(0) as f64 / 20.0)
                } else {
                    max
                };
                let u = f.span_uncertainty_ns();
                (u > limit).then(|| (f.stream.clone(), u, limit))
            })
            .collect()
    }

    /// The fit of `stream`.
    pub fn get(&self, stream: &str) -> Option<&ClockFit> {
        self.fits.iter().find(|f| f.stream == stream)
    }
}

/// Why an estimator could not fit.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// Fewer pairs than needed.
    #[error("{have} evidence pairs, at least {need} needed")]
    TooFewPairs {
        /// Pairs given (after gating).
        have: usize,
        /// Pairs needed.
        need: usize,
    },
    /// All pairs at the same device time: no slope.
    #[error("all evidence is at one device time, so the skew is undetermined")]
    Degenerate,
    /// The delay bounds contradict each other.
    #[error("no clock model satisfies every delay bound")]
    Infeasible,
    /// The constraints leave the offset or skew unbounded.
    #[error("the evidence does not bound the offset and the skew")]
    Unbounded,
}

// --- Counter wrap-around -------------------------------------------------------------------

/// A counter or timestamp that fell by less than half its modulus: it went backwards.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error(
    "value {value} at index {index} is below the previous value {previous} (not a wrap of modulus {modulus})"
)]
pub struct BackwardsError {
    /// Index of the offending value.
    pub index: usize,
    /// The value before it.
    pub previous: i64,
    /// The offending (raw) value.
    pub value: i64,
    /// The modulus.
    pub modulus: i64,
}

/// Unwraps a wrapping counter or timestamp into a non-decreasing sequence: a fall by more
/// than half of `modulus` is a wrap (the unwrapped value gains `modulus`); a smaller fall is
/// an error. Equal consecutive values are kept. `modulus` must be positive.
pub fn unwrap_wrapping(raw: &[i64], modulus: i64) -> Result<(Vec<i64>, usize), BackwardsError> {
    let mut out = Vec::with_capacity(raw.len());
    let mut add = 0i64;
    let mut wraps = 0usize;
    for (i, &v) in raw.iter().enumerate() {
        if i > 0 {
            let prev = raw[i - 1];
            if v < prev {
                if prev - v > modulus / 2 {
                    add += modulus;
                    wraps += 1;
                } else {
                    return Err(BackwardsError {
                        index: i,
                        previous: prev,
                        value: v,
                        modulus,
                    });
                }
            }
        }
        out.push(v + add);
    }
    Ok((out, wraps))
}

/// [`unwrap_wrapping`] for unsigned counters (e.g. `modulus = 1 << 32` for a u32 frame
/// counter, `1 << 16` for a 16-bit one).
pub fn unwrap_counter(raw: &[u64], modulus: u64) -> Result<Vec<u64>, BackwardsError> {
    let signed: Vec<i64> = raw.iter().map(|&v| v as i64).collect();
    unwrap_wrapping(&signed, modulus as i64).map(|(v, _)| v.into_iter().map(|x| x as u64).collect())
}

// --- Estimators ----------------------------------------------------------------------------

/// Centring of a set of pairs: device times relative to `t0`, offsets relative to `y0`.
#[derive(Debug, Clone, Copy)]
struct Frame {
    t0: i64,
    y0: i64,
}

/// A line `y = c + b·u` with `y` the offset (ns, relative to `y0`) and `u` the device time
/// (s, relative to `t0`): `b` is the skew in ns/s (= 1000 × ppm).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Line {
    c: f64,
    b: f64,
}

impl Line {
    fn at(&self, u: f64) -> f64 {
        self.c + self.b * u
    }
}

impl Frame {
    fn of(pairs: &[(i64, i64)]) -> Frame {
        let n = pairs.len().max(1) as i128;
        let t0 = (pairs.iter().map(|p| p.0 as i128).sum::<i128>() / n) as i64;
        let mut y: Vec<i64> = pairs.iter().map(|p| p.1 - p.0).collect();
        y.sort_unstable();
        let y0 = y.get(y.len() / 2).copied().unwrap_or(0);
        Frame { t0, y0 }
    }

    fn point(&self, (t, r): (i64, i64)) -> (f64, f64) {
        (
            (t - self.t0) as f64 / NS_PER_S as f64,
            ((r - t) - self.y0) as f64,
        )
    }

    fn model(&self, l: Line) -> ClockModel {
        ClockModel {
            device_epoch_ns: self.t0,
            reference_epoch_ns: self.t0 + self.y0 + l.c.round() as i64,
            skew_ppm: l.b * 1e-3,
        }
    }
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_unstable_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Median and MAD of `v`.
fn median_mad(v: &[f64]) -> (f64, f64) {
    let mut w = v.to_vec();
    let m = median(&mut w);
    let mut d: Vec<f64> = v.iter().map(|x| (x - m).abs()).collect();
    (m, median(&mut d))
}

/// Theil–Sen on centred points: all pairwise slopes for up to 400 points, else the pairs
/// `(i, i + n/2)` in device-time order (long baselines, deterministic).
fn theil_sen_line(pts: &[(f64, f64)]) -> Option<Line> {
    let mut s: Vec<(f64, f64)> = pts.to_vec();
    s.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
    let n = s.len();
    let mut slopes = Vec::new();
    if n <= 400 {
        for i in 0..n {
            for j in i + 1..n {
                let du = s[j].0 - s[i].0;
                if du > 0.0 {
                    slopes.push((s[j].1 - s[i].1) / du);
                }
            }
        }
    } else {
        let lag = n / 2;
        for i in 0..n - lag {
            let du = s[i + lag].0 - s[i].0;
            if du > 0.0 {
                slopes.push((s[i + lag].1 - s[i].1) / du);
            }
        }
    }
    if slopes.is_empty() {
        return None;
    }
    let b = median(&mut slopes);
    let mut icpt: Vec<f64> = s.iter().map(|p| p.1 - b * p.0).collect();
    Some(Line {
        c: median(&mut icpt),
        b,
    })
}

/// Least squares on centred points.
fn least_squares_line(pts: &[(f64, f64)]) -> Option<Line> {
    let n = pts.len() as f64;
    let mu = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mu).powi(2)).sum();
    if pts.len() < 2 || sxx <= 0.0 {
        return None;
    }
    let sxy: f64 = pts.iter().map(|p| (p.0 - mu) * (p.1 - my)).sum();
    let b = sxy / sxx;
    Some(Line { c: my - b * mu, b })
}

/// The line under every point that is highest at the points' mean `u` (an edge of the lower
/// convex hull; at a hull vertex, the mean of the two adjacent slopes).
fn lower_hull_line(pts: &[(f64, f64)]) -> Option<Line> {
    let mut s: Vec<(f64, f64)> = pts.to_vec();
    s.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    s.dedup_by(|later, earlier| later.0 == earlier.0);
    if s.len() < 2 {
        return None;
    }
    let mean_u = pts.iter().map(|p| p.0).sum::<f64>() / pts.len() as f64;
    let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| {
        (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
    };
    let mut hull: Vec<(f64, f64)> = Vec::new();
    for &p in &s {
        while hull.len() >= 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
            hull.pop();
        }
        hull.push(p);
    }
    let slope = |i: usize| (hull[i + 1].1 - hull[i].1) / (hull[i + 1].0 - hull[i].0);
    let last = hull.len() - 2;
    let mut i = hull
        .windows(2)
        .position(|w| w[1].0 >= mean_u)
        .unwrap_or(last);
    let b = if i > 0 && hull[i].0 == mean_u {
        0.5 * (slope(i - 1) + slope(i))
    } else if hull[i + 1].0 == mean_u && i < last {
        i += 1;
        0.5 * (slope(i - 1) + slope(i))
    } else {
        slope(i)
    };
    Some(Line {
        c: hull[i].1 - b * hull[i].0,
        b,
    })
}

/// How residuals of a fit are signed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Side {
    /// `t_ref − model(t_dev)`, either sign.
    Signed,
    /// The model lies below: slack `t_ref − model(t_dev)` ≥ 0.
    Below,
    /// The model lies above: slack `model(t_dev) − t_ref` ≥ 0.
    Above,
}

/// Residual statistics of `model` over the pairs where `keep` is true.
fn residual_stats(
    model: &ClockModel,
    pairs: &[(i64, i64)],
    keep: &[bool],
    side: Side,
) -> (f64, i64) {
    let mut sq = 0.0;
    let mut max = 0i64;
    let mut n = 0usize;
    for (p, _) in pairs.iter().zip(keep).filter(|(_, k)| **k) {
        let r = p.1 - model.to_reference(p.0);
        let r = if side == Side::Above { -r } else { r };
        sq += (r as f64).powi(2);
        max = max.max(r.abs());
        n += 1;
    }
    ((sq / n.max(1) as f64).sqrt(), max)
}

fn check_len(pairs: &[(i64, i64)], need: usize) -> Result<(), FitError> {
    if pairs.len() < need {
        return Err(FitError::TooFewPairs {
            have: pairs.len(),
            need,
        });
    }
    Ok(())
}

/// Least-squares line through (device, reference) pairs — for comparison only: it is
/// neither robust nor unbiased under one-sided delays.
pub fn fit_least_squares(pairs: &[(i64, i64)]) -> Result<LineFit, FitError> {
    check_len(pairs, 2)?;
    let f = Frame::of(pairs);
    let pts: Vec<_> = pairs.iter().map(|&p| f.point(p)).collect();
    let l = least_squares_line(&pts).ok_or(FitError::Degenerate)?;
    let model = f.model(l);
    let keep = vec![true; pairs.len()];
    let (rms, max) = residual_stats(&model, pairs, &keep, Side::Signed);
    let sd_u = (pts.iter().map(|p| p.0 * p.0).sum::<f64>() / pts.len() as f64).sqrt();
    let n = pairs.len() as f64;
    Ok(LineFit {
        model,
        pairs: pairs.len(),
        inliers: pairs.len(),
        residual_rms_ns: rms,
        residual_max_ns: max,
        offset_uncertainty_ns: rms / n.sqrt(),
        skew_uncertainty_ppm: rms / (n.sqrt() * sd_u) * 1e-3,
    })
}

/// Theil–Sen fit of (device, reference) pairs with symmetric noise: residuals beyond
/// `gate_mads` robust standard deviations of the median are gated and the fit is redone
/// on the inliers. Uncertainties are 1 σ estimated from the inliers' MAD.
pub fn fit_theil_sen(pairs: &[(i64, i64)], gate_mads: f64) -> Result<LineFit, FitError> {
    check_len(pairs, 2)?;
    let f = Frame::of(pairs);
    let pts: Vec<_> = pairs.iter().map(|&p| f.point(p)).collect();
    let l = theil_sen_line(&pts).ok_or(FitError::Degenerate)?;
    let r: Vec<f64> = pts.iter().map(|p| p.1 - l.at(p.0)).collect();
    let (med, mad) = median_mad(&r);
    let sigma = 1.4826 * mad;
    let keep: Vec<bool> = r
        .iter()
        .map(|x| sigma == 0.0 || (x - med).abs() <= gate_mads * sigma)
        .collect();
    let inl: Vec<(f64, f64)> = pts
        .iter()
        .zip(&keep)
        .filter(|(_, k)| **k)
        .map(|(p, _)| *p)
        .collect();
    let l = theil_sen_line(&inl).ok_or(FitError::Degenerate)?;
    let model = f.model(l);
    let (rms, max) = residual_stats(&model, pairs, &keep, Side::Signed);
    let r: Vec<f64> = inl.iter().map(|p| p.1 - l.at(p.0)).collect();
    let sigma = 1.4826 * median_mad(&r).1;
    let n = inl.len() as f64;
    let mu = inl.iter().map(|p| p.0).sum::<f64>() / n;
    let sd_u = (inl.iter().map(|p| (p.0 - mu).powi(2)).sum::<f64>() / n).sqrt();
    Ok(LineFit {
        model,
        pairs: pairs.len(),
        inliers: inl.len(),
        residual_rms_ns: rms,
        residual_max_ns: max,
        offset_uncertainty_ns: sigma * (1.0 / n + (mu / sd_u).powi(2) / n).sqrt(),
        skew_uncertainty_ppm: sigma / (n.sqrt() * sd_u) * 1e-3,
    })
}

/// Envelope fit (`sign` +1: under every point; −1: over every point), with low-side (for
/// −1 high-side) outliers gated against Theil–Sen, and split-half uncertainties.
fn envelope(pairs: &[(i64, i64)], gate_mads: f64, sign: f64) -> Result<LineFit, FitError> {
    check_len(pairs, 2)?;
    let f = Frame::of(pairs);
    let pts: Vec<(f64, f64)> = pairs
        .iter()
        .map(|&p| {
            let (u, y) = f.point(p);
            (u, sign * y)
        })
        .collect();
    let ts = theil_sen_line(&pts).ok_or(FitError::Degenerate)?;
    let r: Vec<f64> = pts.iter().map(|p| p.1 - ts.at(p.0)).collect();
    let (med, mad) = median_mad(&r);
    let sigma = 1.4826 * mad;
    let keep: Vec<bool> = r
        .iter()
        .map(|x| sigma == 0.0 || *x >= med - gate_mads * sigma)
        .collect();
    let mut inl: Vec<(f64, f64)> = pts
        .iter()
        .zip(&keep)
        .filter(|(_, k)| **k)
        .map(|(p, _)| *p)
        .collect();
    let l = lower_hull_line(&inl).ok_or(FitError::Degenerate)?;
    // Split-half: the envelopes of the even and odd points (in device-time order).
    inl.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
    let half = |parity: usize| -> Vec<(f64, f64)> {
        inl.iter()
            .enumerate()
            .filter(|(i, _)| i % 2 == parity)
            .map(|(_, p)| *p)
            .collect()
    };
    let (mut dc, mut db, mut halves) = (0.0f64, 0.0f64, 0);
    for parity in 0..2 {
        if let Some(h) = lower_hull_line(&half(parity)) {
            dc += (h.c - l.c).abs();
            db = db.max((h.b - l.b).abs());
            halves += 1;
        }
    }
    // The same errors for an exponential delay tail of the observed mean slack, from
    // simulation: offset ≈ 2.4·m/n, skew ≈ 8·m/(n·span).
    let n = inl.len() as f64;
    let m = inl.iter().map(|p| p.1 - l.at(p.0)).sum::<f64>() / n;
    let span_s = inl.last().map_or(0.0, |p| p.0) - inl.first().map_or(0.0, |p| p.0);
    let tail_c = 2.4 * m / n;
    let tail_b = if span_s > 0.0 {
        8.0 * m / (n * span_s)
    } else {
        f64::INFINITY
    };
    let line = Line {
        c: sign * l.c,
        b: sign * l.b,
    };
    let model = f.model(line);
    let side = if sign > 0.0 { Side::Below } else { Side::Above };
    let (rms, max) = residual_stats(&model, pairs, &keep, side);
    Ok(LineFit {
        model,
        pairs: pairs.len(),
        inliers: inl.len(),
        residual_rms_ns: rms,
        residual_max_ns: max,
        offset_uncertainty_ns: if halves > 0 {
            (dc / halves as f64).max(tail_c)
        } else {
            tail_c
        },
        skew_uncertainty_ppm: db.max(tail_b) * 1e-3,
    })
}

/// The line under every (device, reference) point — for evidence whose reference time is
/// late by a positive delay (subtract the known minimum delay from the reference times
/// first). Points far below the bulk (a Theil–Sen residual more than `gate_mads` robust
/// standard deviations under the median) are gated as outliers first.
pub fn fit_lower_envelope(pairs: &[(i64, i64)], gate_mads: f64) -> Result<LineFit, FitError> {
    envelope(pairs, gate_mads, 1.0)
}

/// The line over every (device, reference) point — for evidence whose reference time is
/// early: the device event follows the reference event by a positive delay.
pub fn fit_upper_envelope(pairs: &[(i64, i64)], gate_mads: f64) -> Result<LineFit, FitError> {
    envelope(pairs, gate_mads, -1.0)
}

/// Clips the convex polygon `poly` (in (c, b)) by the half-plane `a_c·c + a_b·b ≤ g`.
fn clip(poly: &[(f64, f64)], a_c: f64, a_b: f64, g: f64) -> Vec<(f64, f64)> {
    let f = |p: (f64, f64)| a_c * p.0 + a_b * p.1 - g;
    let mut out = Vec::with_capacity(poly.len() + 1);
    for i in 0..poly.len() {
        let p = poly[i];
        let q = poly[(i + 1) % poly.len()];
        let (fp, fq) = (f(p), f(q));
        if fp <= 0.0 {
            out.push(p);
        }
        if (fp < 0.0 && fq > 0.0) || (fp > 0.0 && fq < 0.0) {
            let t = fp / (fp - fq);
            out.push((p.0 + t * (q.0 - p.0), p.1 + t * (q.1 - p.1)));
        }
    }
    out
}

const C_BOX: f64 = 1e10; // ±10 s
const B_BOX: f64 = 1e6; // ±1000 ppm

/// The convex polygon of lines `(c, b)` with `model(t) ≥ t_ref` for every `lower` pair and
/// `model(t) ≤ t_ref` for every `upper` pair, in the centring `f`.
fn feasible_polygon(
    f: &Frame,
    lower: &[(i64, i64)],
    upper: &[(i64, i64)],
) -> Result<Vec<(f64, f64)>, FitError> {
    let mut poly = vec![
        (-C_BOX, -B_BOX),
        (C_BOX, -B_BOX),
        (C_BOX, B_BOX),
        (-C_BOX, B_BOX),
    ];
    for &p in lower {
        let (u, y) = f.point(p);
        poly = clip(&poly, -1.0, -u, -y);
    }
    for &p in upper {
        let (u, y) = f.point(p);
        poly = clip(&poly, 1.0, u, y);
    }
    if poly.len() < 3 {
        return Err(FitError::Infeasible);
    }
    if poly
        .iter()
        .any(|p| p.0.abs() >= 0.999 * C_BOX || p.1.abs() >= 0.999 * B_BOX)
    {
        return Err(FitError::Unbounded);
    }
    Ok(poly)
}

/// Half the extent of `poly` along coordinate `k`.
fn half_extent(poly: &[(f64, f64)], k: fn(&(f64, f64)) -> f64) -> f64 {
    let lo = poly.iter().map(k).fold(f64::INFINITY, f64::min);
    let hi = poly.iter().map(k).fold(f64::NEG_INFINITY, f64::max);
    0.5 * (hi - lo)
}

/// Residual statistics over lower pairs (model above) and upper pairs (model below).
fn two_sided_stats(model: &ClockModel, lower: &[(i64, i64)], upper: &[(i64, i64)]) -> (f64, i64) {
    let (rms_l, max_l) = residual_stats(model, lower, &vec![true; lower.len()], Side::Above);
    let (rms_u, max_u) = residual_stats(model, upper, &vec![true; upper.len()], Side::Below);
    let n = (lower.len() + upper.len()).max(1) as f64;
    let rms =
        ((rms_l.powi(2) * lower.len() as f64 + rms_u.powi(2) * upper.len() as f64) / n).sqrt();
    (rms, max_l.max(max_u))
}

/// Fit from two-sided bounds: every `lower` pair says `model(t_dev) ≥ t_ref`, every `upper`
/// pair says `model(t_dev) ≤ t_ref`. The (offset, skew) set satisfying all of them is a
/// convex polygon; the fit is its centroid and the uncertainties are half its extent.
/// No gating: the caller removes outliers (an inconsistent pair makes the set empty).
pub fn fit_feasible_set(lower: &[(i64, i64)], upper: &[(i64, i64)]) -> Result<LineFit, FitError> {
    let all: Vec<(i64, i64)> = lower.iter().chain(upper).copied().collect();
    check_len(&all, 2)?;
    let f = Frame::of(&all);
    let poly = feasible_polygon(&f, lower, upper)?;
    // Area-weighted centroid, relative to the first vertex for precision.
    let o = poly[0];
    let (mut a2, mut cx, mut cy) = (0.0, 0.0, 0.0);
    for i in 1..poly.len() - 1 {
        let (p, q) = (
            (poly[i].0 - o.0, poly[i].1 - o.1),
            (poly[i + 1].0 - o.0, poly[i + 1].1 - o.1),
        );
        let w = p.0 * q.1 - q.0 * p.1;
        a2 += w;
        cx += w * (p.0 + q.0) / 3.0;
        cy += w * (p.1 + q.1) / 3.0;
    }
    let centre = if a2.abs() > 0.0 {
        (o.0 + cx / a2, o.1 + cy / a2)
    } else {
        let n = poly.len() as f64;
        (
            poly.iter().map(|p| p.0).sum::<f64>() / n,
            poly.iter().map(|p| p.1).sum::<f64>() / n,
        )
    };
    let model = f.model(Line {
        c: centre.0,
        b: centre.1,
    });
    let (rms, max) = two_sided_stats(&model, lower, upper);
    Ok(LineFit {
        model,
        pairs: all.len(),
        inliers: all.len(),
        residual_rms_ns: rms,
        residual_max_ns: max,
        offset_uncertainty_ns: half_extent(&poly, |p| p.0),
        skew_uncertainty_ppm: half_extent(&poly, |p| p.1) * 1e-3,
    })
}

/// One output edge: the first device row showing the new value, the row before it, and
/// the reference time of the command that caused it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct OutputEdge {
    /// Device time of the first row with the new value, ns.
    pub row_ns: i64,
    /// Device time of the row before, ns.
    pub row_before_ns: i64,
    /// Reference time of the command, ns.
    pub command_ref_ns: i64,
}

/// Posterior mean of the clock line given output edges: the output changes at
/// `command + d`, `d` uniform in `[dmin, dmax]`, and shows in the first row at or after it
/// (the row phase uniform over one period). So `x = model(row) − command − dmin` has the
/// trapezoid density `U[0, dmax − dmin] ∗ U[0, period]`; its product over the edges is
/// integrated on a grid over the feasible polygon (flat prior). Uncertainties are the
/// posterior standard deviations. `dmax > dmin` is required.
pub fn fit_output_edges(edges: &[OutputEdge], dmin: i64, dmax: i64) -> Result<LineFit, FitError> {
    fit_output_edges_with_skew_prior(edges, dmin, dmax, None)
}

/// [`fit_output_edges`] with an independent Gaussian measurement of the skew
/// `(mean_ppm, sd_ppm)` multiplied into the posterior (e.g. from the lower envelope of the
/// MCAP arrival times, which pins the rate far better than ~30 edges but not the offset:
/// its transport delay is not bounded by the case format). The grid is restricted to
/// `mean ± 6 sd` of the skew, so a measurement the edges exclude is [`FitError::Infeasible`].
pub fn fit_output_edges_with_skew_prior(
    edges: &[OutputEdge],
    dmin: i64,
    dmax: i64,
    skew_prior_ppm: Option<(f64, f64)>,
) -> Result<LineFit, FitError> {
    fit_output_edges_with_priors(edges, dmin, dmax, skew_prior_ppm, None)
}

/// [`fit_output_edges_with_skew_prior`] with, besides, a Gaussian measurement of the clock
/// at one device time: `(device ns, reference ns, sd ns)` (the arrivals' lower envelope less
/// their least transport delay).
pub fn fit_output_edges_with_priors(
    edges: &[OutputEdge],
    dmin: i64,
    dmax: i64,
    skew_prior_ppm: Option<(f64, f64)>,
    offset_prior: Option<(i64, i64, f64)>,
) -> Result<LineFit, FitError> {
    check_len(&edges.iter().map(|e| (e.row_ns, 0)).collect::<Vec<_>>(), 2)?;
    let lower: Vec<(i64, i64)> = edges
        .iter()
        .map(|e| (e.row_ns, e.command_ref_ns + dmin))
        .collect();
    let upper: Vec<(i64, i64)> = edges
        .iter()
        .map(|e| (e.row_before_ns, e.command_ref_ns + dmax))
        .collect();
    let all: Vec<(i64, i64)> = lower.iter().chain(&upper).copied().collect();
    let f = Frame::of(&all);
    let mut poly = feasible_polygon(&f, &lower, &upper)?;
    // Skew prior in ns/s: (mean, sd), the polygon cut to the ±6 sd strip.
    let prior = skew_prior_ppm.map(|(m, sd)| (m * 1e3, (sd * 1e3).max(1e-3)));
    if let Some((mb, sb)) = prior {
        poly = clip(&poly, 0.0, 1.0, mb + 6.0 * sb);
        poly = clip(&poly, 0.0, -1.0, -(mb - 6.0 * sb));
        if poly.len() < 3 {
            return Err(FitError::Infeasible);
        }
    }
    let a = (dmax - dmin) as f64;
    if a <= 0.0 {
        return Err(FitError::Infeasible);
    }
    let obs: Vec<(f64, f64, f64)> = edges
        .iter()
        .zip(&lower)
        .map(|(e, &l)| {
            let (u, y) = f.point(l);
            (u, y, (e.row_ns - e.row_before_ns) as f64)
        })
        .collect();
    let ext = |k: fn(&(f64, f64)) -> f64| {
        let lo = poly.iter().map(k).fold(f64::INFINITY, f64::min);
        let hi = poly.iter().map(k).fold(f64::NEG_INFINITY, f64::max);
        (lo, hi)
    };
    let ((c_lo, c_hi), (b_lo, b_hi)) = (ext(|p| p.0), ext(|p| p.1));
    let offset_prior = offset_prior.map(|(t, r, sd)| {
        let (u, y) = f.point((t, r));
        (u, y, sd.max(1.0))
    });
    // Σ ln min(a, p) over the edges: the scale the products above are taken relative to.
    let log_scale: f64 = obs.iter().map(|&(_, _, p)| a.min(p).ln()).sum();
    const G: usize = 128;
    let mut cells = Vec::with_capacity(G * G);
    for i in 0..G {
        let c = c_lo + (c_hi - c_lo) * (i as f64 + 0.5) / G as f64;
        for j in 0..G {
            let b = b_lo + (b_hi - b_lo) * (j as f64 + 0.5) / G as f64;
            let mut ll = prior.map_or(0.0, |(mb, sb)| -0.5 * ((b - mb) / sb).powi(2));
            if let Some((u, y, sd)) = offset_prior {
                ll -= 0.5 * ((c + b * u - y) / sd).powi(2);
            }
            // Σ ln d as ln of products of 16 factors in (0, 1] (d / a_p, the ln of the
            // scale added once): one logarithm per 16 edges instead of one per edge.
            let mut prod = 1.0f64;
            for (i, &(u, y, p)) in obs.iter().enumerate() {
                let x = c + b * u - y;
                let d = x.min(a).min(p).min(a + p - x);
                if d <= 0.0 {
                    ll = f64::NEG_INFINITY;
                    break;
                }
                prod *= d / a.min(p);
                if i % 16 == 15 {
                    ll += prod.ln();
                    prod = 1.0;
                }
            }
            if ll.is_finite() {
                ll += prod.ln() + log_scale;
            }
            if ll.is_finite() {
                cells.push((c, b, ll));
            }
        }
    }
    let (c, b, sd_c, sd_b) = if cells.is_empty() {
        // A sliver thinner than the grid: its centroid.
        let n = poly.len() as f64;
        (
            poly.iter().map(|p| p.0).sum::<f64>() / n,
            poly.iter().map(|p| p.1).sum::<f64>() / n,
            half_extent(&poly, |p| p.0),
            half_extent(&poly, |p| p.1),
        )
    } else {
        let top = cells.iter().map(|x| x.2).fold(f64::NEG_INFINITY, f64::max);
        let (mut w, mut mc, mut mb, mut mcc, mut mbb) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for &(c, b, ll) in &cells {
            let p = (ll - top).exp();
            w += p;
            mc += p * c;
            mb += p * b;
            mcc += p * c * c;
            mbb += p * b * b;
        }
        let (mc, mb) = (mc / w, mb / w);
        (
            mc,
            mb,
            (mcc / w - mc * mc).max(0.0).sqrt(),
            (mbb / w - mb * mb).max(0.0).sqrt(),
        )
    };
    let model = f.model(Line { c, b });
    let (rms, max) = two_sided_stats(&model, &lower, &upper);
    Ok(LineFit {
        model,
        pairs: all.len(),
        inliers: all.len(),
        residual_rms_ns: rms,
        residual_max_ns: max,
        offset_uncertainty_ns: sd_c,
        skew_uncertainty_ppm: sd_b * 1e-3,
    })
}

// --- Per-stream evidence -------------------------------------------------------------------

/// Fits every stream's clock of `case` with the default options.
pub fn fit_clocks(streams: &Streams, case: &Case) -> Result<ClockFits> {
    fit_clocks_with(streams, case, &ClockFitOptions::default())
}

/// Fits every stream's clock of `case`: one [`ClockFit`] per stream present. Too little or
/// inconsistent evidence is an error naming the stream's file, never a guessed model.
pub fn fit_clocks_with(
    streams: &Streams,
    case: &Case,
    opts: &ClockFitOptions,
) -> Result<ClockFits> {
    let reference = case.manifest.clock.reference.as_str();
    if reference != "console" {
        return Err(Error::invalid(
            case.path("case.toml"),
            format!(
                "clock.reference = {reference:?}: only \"console\" (the host clock) is supported"
            ),
        ));
    }
    let mut fits = Vec::new();
    let identity = LineFit {
        model: ClockModel::IDENTITY,
        pairs: 0,
        inliers: 0,
        residual_rms_ns: 0.0,
        residual_max_ns: 0,
        offset_uncertainty_ns: 0.0,
        skew_uncertainty_ppm: 0.0,
    };
    let mut console = ClockFit::new(
        "console",
        Evidence::Reference,
        FitMethod::Identity,
        &identity,
    );
    let ct: Vec<i64> = streams.console.events.iter().map(|e| e.t_ns).collect();
    console.device_span_ns = [
        ct.first().copied().unwrap_or(0),
        ct.last().copied().unwrap_or(0),
    ];
    fits.push(console);
    let mut pending = Vec::new();
    match fit_tracker(
        &streams.tracking,
        &streams.console,
        case.manifest.clock.tracker_frame_rate_hz,
        opts,
    )? {
        Ok(f) => fits.push(f),
        Err(why) => pending.push(("tracker".to_string(), why)),
    }
    let host = host_unix_to_reference(case, &streams.console);
    let arrivals = robot_arrivals(streams, &host);
    let robot = match &streams.robot {
        Some(r) => Some(fit_robot(r, &streams.console, "robot", &arrivals, opts)?),
        None => None,
    };
    if let Some(r) = &robot {
        fits.push(r.clone());
    }
    if let Some(m) = &streams.robot_mcap {
        fits.push(fit_robot_mcap(
            m,
            robot.as_ref(),
            &streams.console,
            &arrivals,
            &host,
            opts,
        )?);
    }
    if let Some((index, _)) = &streams.rgbd {
        let off = host
            .as_ref()
            .map_err(|why| Error::invalid(&index.source, format!("camera clock: {why}")))?;
        fits.push(fit_camera(index, *off, opts)?);
    }
    Ok(ClockFits {
        reference: reference.into(),
        options: opts.clone(),
        fits,
        pending,
    })
}

/// Host arrivals of the robot's controller-clock samples: `(header.stamp, log_time)` of every
/// joint-state message of the case's MCAP robot log, when it is stamped with `header.stamp`
/// (the controller clock, the same as the RTDE log's); the MCAP reader keeps them beside the
/// stamps. `Err` holds why there are none, for the notes.
/// How much the host's Unix time (RGB-D and MCAP arrival stamps) is ahead of the reference
/// clock: 0 when the console logs Unix time (`clock.console_clock = "unix"`, the default);
/// the `case_start` event's `unix_ns − t_ns` when it logs the host's monotonic clock. `Err`
/// says why it is unknown.
fn host_unix_to_reference(case: &Case, console: &ConsoleLog) -> std::result::Result<i64, String> {
    if case.manifest.clock.console_clock.as_deref() != Some("monotonic") {
        return Ok(0);
    }
    console
        .events
        .iter()
        .find_map(|e| match e.event {
            ConsoleEvent::CaseStart {
                unix_ns: Some(u), ..
            } => Some(u - e.t_ns),
            _ => None,
        })
        .ok_or_else(|| {
            format!(
                "the console is on a monotonic clock (clock.console_clock) and {} has no case_start event with `unix_ns`, so host arrival times (Unix) cannot be placed on it",
                console.source.display()
            )
        })
}

fn robot_arrivals(
    streams: &Streams,
    host: &std::result::Result<i64, String>,
) -> std::result::Result<Vec<(i64, i64)>, String> {
    let Some(mcap) = &streams.robot_mcap else {
        return Err("no MCAP robot log".into());
    };
    if mcap.time_source != Some(TimeSource::HeaderStamp) || mcap.arrival_ns.is_empty() {
        return Err("the MCAP robot log is not stamped with header.stamp".into());
    }
    let off = *host.as_ref().map_err(|e| e.clone())?;
    Ok(mcap
        .t_dev_ns
        .iter()
        .zip(&mcap.arrival_ns)
        .filter(|(s, _)| **s != 0)
        .map(|(&s, &a)| (s, a - off))
        .collect())
}

/// The skew measured by the lower envelope of robot arrivals `(stamp, log_time)` over the
/// device range `over` of the sync evidence: `(mean ppm, sd ppm, note)`; the reason as `Err`
/// when there are too few arrivals or they do not cover the sync evidence.
/// Time buckets the robot arrivals are thinned to before the lower-envelope fit.
const ARRIVAL_BUCKETS: usize = 4096;

/// The pair with the smallest `arrival − stamp` in each of `buckets` equal spans of stamp
/// time (in time order); all pairs when there are no more than `buckets`.
fn least_delayed_per_bucket(pairs: &[(i64, i64)], buckets: usize) -> Vec<(i64, i64)> {
    if pairs.len() <= buckets {
        return pairs.to_vec();
    }
    let s = span(pairs);
    let width = ((s[1] - s[0]) / buckets as i64).max(1);
    let mut best: Vec<Option<(i64, i64)>> = vec![None; buckets + 1];
    for &(t, a) in pairs {
        let b = (((t - s[0]) / width) as usize).min(buckets);
        if best[b].is_none_or(|(bt, ba)| a - t < ba - bt) {
            best[b] = Some((t, a));
        }
    }
    best.into_iter().flatten().collect()
}

/// What the robot's host arrivals say of its clock: the skew `(ppm, sd)`, the clock at one
/// device time less the least transport delay `(device, reference, sd)`, and a note.
type ArrivalEvidence = (f64, f64, (i64, i64, f64), String);

fn arrival_skew(
    arrivals: &[(i64, i64)],
    over: [i64; 2],
    opts: &ClockFitOptions,
) -> std::result::Result<ArrivalEvidence, String> {
    if arrivals.len() < opts.min_pairs.max(3) {
        return Err(format!("{} MCAP arrivals", arrivals.len()));
    }
    let s = span(arrivals);
    let overlap = s[1].min(over[1]) - s[0].max(over[0]);
    if overlap < (over[1] - over[0]) / 2 {
        return Err("the MCAP arrivals cover less than half of the sync evidence".into());
    }
    // The envelope is made of the least-delayed arrivals: keep the least-delayed one of each
    // of ARRIVAL_BUCKETS equal time buckets (over a bucket the envelope drifts by far less
    // than a microsecond), so the fit costs the same for a 2-minute or a 2-hour log.
    let thinned = least_delayed_per_bucket(arrivals, ARRIVAL_BUCKETS);
    let f = fit_lower_envelope(&thinned, opts.gate_mads).map_err(|e| e.to_string())?;
    // Floor: a transport delay whose minimum drifts by ~1.5 µs over a 150 s case.
    let sd = f.skew_uncertainty_ppm.max(0.01);
    let t_mid = over[0] / 2 + over[1] / 2;
    let offset = (
        t_mid,
        f.model.to_reference(t_mid) - opts.robot_arrival_min_delay_ns,
        (f.offset_uncertainty_ns.powi(2) + (opts.robot_arrival_delay_sd_ns as f64).powi(2)).sqrt(),
    );
    Ok((
        f.model.skew_ppm,
        sd,
        offset,
        format!(
            "skew from the lower envelope of {}/{} MCAP joint-state arrivals (log_time against header.stamp): {:+.3} ± {sd:.3} ppm",
            f.inliers, f.pairs, f.model.skew_ppm
        ),
    ))
}

fn fit_err(path: &Path, stream: &str, e: FitError, what: &str) -> Error {
    Error::invalid(path, format!("{stream} clock: cannot fit from {what}: {e}"))
}

fn span(pairs: &[(i64, i64)]) -> [i64; 2] {
    [
        pairs.iter().map(|p| p.0).min().unwrap_or(0),
        pairs.iter().map(|p| p.0).max().unwrap_or(0),
    ]
}

/// Fits the first and the second half of `pairs` (in device-time order) separately and
/// compares them where they meet: a difference beyond `max_step_ns` is a clock step.
fn check_no_step(
    path: &Path,
    stream: &str,
    pairs: &[(i64, i64)],
    opts: &ClockFitOptions,
    fit: impl Fn(&[(i64, i64)]) -> Result<LineFit, FitError>,
) -> Result<()> {
    let mut s = pairs.to_vec();
    s.sort_unstable();
    let h = s.len() / 2;
    if h < opts.min_pairs.max(2) || s.len() - h < opts.min_pairs.max(2) {
        return Ok(());
    }
    let (Ok(a), Ok(b)) = (fit(&s[..h]), fit(&s[h..])) else {
        return Ok(());
    };
    let t = s[h - 1].0 / 2 + s[h].0 / 2;
    let d = a.model.to_reference(t) - b.model.to_reference(t);
    if d.abs() > opts.max_step_ns {
        return Err(Error::invalid(
            path,
            format!(
                "{stream} clock: the evidence does not fit one clock model: fits on the first \
                 and the second half differ by {:.3} ms at device time {t} ns (a clock step?)",
                d as f64 * 1e-6
            ),
        ));
    }
    Ok(())
}

/// The tracker clock maps `Time [sec]` (the moment the tracker stamps a frame) onto the
/// reference clock: each console `sync` naming frame `f` was logged at least
/// `tracker_sync_min_delay_ns` after `Time(f)` on the reference clock, so the model is the
/// lower envelope of `(Time(f), t_sync − min delay)`. It does **not** include the tracker's
/// measurement latency (pose measured `latency_ns` before `Time`): that needs a temporal
/// calibration against the robot and is applied separately.
///
/// A sync frame missing from the log (logs may keep every n-th frame) is placed from the
/// nearest logged frame at the frame period measured from `Frame` against `Time [sec]`
/// (checked against the nominal rate), if it is within one second of it.
///
/// `Ok(Err(why))`: too few sync events to fit from (separately logged streams); the align
/// stage then fits the tracker from the motion. Inconsistent evidence is an `Err`.
fn fit_tracker(
    log: &TrackingLog,
    console: &ConsoleLog,
    rate_hz: f64,
    opts: &ClockFitOptions,
) -> Result<std::result::Result<ClockFit, String>> {
    let path = log.source.as_path();
    let syncs = console
        .events
        .iter()
        .filter(|e| matches!(e.event, ConsoleEvent::SyncTracker { .. }))
        .count();
    let no_syncs = || {
        format!(
            "{syncs} tracker sync events in {} (at least {} needed)",
            console.source.display(),
            opts.min_pairs
        )
    };
    let Some(tool) = log
        .tools
        .iter()
        .filter(|t| t.counter.len() == t.t_dev_ns.len())
        .max_by_key(|t| t.len())
        .filter(|t| t.len() >= 2)
    else {
        if syncs < opts.min_pairs {
            return Ok(Err(no_syncs()));
        }
        return Err(Error::invalid(
            path,
            "tracker clock: no tool has a frame counter for every sample; the console \
             sync events name frames, so they cannot be placed",
        ));
    };
    for (i, w) in tool.counter.windows(2).enumerate() {
        if w[1] <= w[0] || tool.t_dev_ns[i + 1] <= tool.t_dev_ns[i] {
            return Err(Error::at_record(
                path,
                format!("frame {}", w[1]),
                format!(
                    "tracker clock: frame counter or time does not increase after frame {} \
                     (tool {})",
                    w[0], tool.name
                ),
            ));
        }
    }
    // Frame counter against its nominal rate.
    let counter_pairs: Vec<(i64, i64)> = tool
        .counter
        .iter()
        .zip(&tool.t_dev_ns)
        .map(|(&c, &t)| (c as i64, t))
        .collect();
    let nominal_ns = NS_PER_S as f64 / rate_hz;
    let period_ns = {
        let n = counter_pairs.len();
        let lag = (n / 2).max(1);
        let mut s: Vec<f64> = (0..n - lag)
            .map(|i| {
                let (a, b) = (counter_pairs[i], counter_pairs[i + lag]);
                (b.1 - a.1) as f64 / (b.0 - a.0) as f64
            })
            .collect();
        median(&mut s)
    };
    // `Time [sec]` is locked to the frame counter: a jump against it is a clock step.
    let (c0, t0) = counter_pairs[0];
    let off = |(c, t): (i64, i64)| (t - t0) as f64 - (c - c0) as f64 * period_ns;
    for w in counter_pairs.windows(2) {
        let jump = off(w[1]) - off(w[0]);
        if jump.abs() > 0.5 * period_ns {
            return Err(Error::at_record(
                path,
                format!("frame {}", w[1].0),
                format!(
                    "tracker clock: `Time [sec]` jumps by {:+.3} ms against the frame counter \
                     after frame {} (a clock step)",
                    jump * 1e-6,
                    w[0].0
                ),
            ));
        }
    }
    let rate_ppm = (period_ns / nominal_ns - 1.0) * 1e6;
    if rate_ppm.is_nan() || rate_ppm.abs() > 1000.0 {
        return Err(Error::invalid(
            path,
            format!(
                "tracker clock: `Time [sec]` advances {period_ns:.1} ns per frame, {rate_ppm:+.0} ppm \
                 from the nominal {rate_hz} Hz (clock.tracker_frame_rate_hz): the frame counter \
                 and the time column disagree"
            ),
        ));
    }
    let max_gap = rate_hz.round().max(1.0) as u64;
    let mut pairs = Vec::new();
    let mut outside = 0usize;
    for e in &console.events {
        let ConsoleEvent::SyncTracker { frame } = e.event else {
            continue;
        };
        let k = tool.counter.partition_point(|&c| c < frame);
        let t_dev = if tool.counter.get(k) == Some(&frame) {
            Some(tool.t_dev_ns[k])
        } else {
            let near = [k.checked_sub(1), (k < tool.len()).then_some(k)]
                .into_iter()
                .flatten()
                .min_by_key(|&j| tool.counter[j].abs_diff(frame));
            near.filter(|&j| tool.counter[j].abs_diff(frame) <= max_gap)
                .map(|j| {
                    let df = frame as f64 - tool.counter[j] as f64;
                    tool.t_dev_ns[j] + (df * period_ns).round() as i64
                })
        };
        match t_dev {
            Some(t) => pairs.push((t, e.t_ns - opts.tracker_sync_min_delay_ns)),
            None => outside += 1,
        }
    }
    let what = format!("the tracker sync events of {}", console.source.display());
    if pairs.len() < opts.min_pairs {
        return Ok(Err(format!(
            "{} ({} of them name a logged frame)",
            no_syncs(),
            pairs.len()
        )));
    }
    let fit = fit_lower_envelope(&pairs, opts.gate_mads)
        .map_err(|e| fit_err(path, "tracker", e, &what))?;
    if fit.inliers < opts.min_pairs {
        return Err(fit_err(
            path,
            "tracker",
            FitError::TooFewPairs {
                have: fit.inliers,
                need: opts.min_pairs,
            },
            &what,
        ));
    }
    check_no_step(path, "tracker", &pairs, opts, |p| {
        fit_lower_envelope(p, opts.gate_mads)
    })?;
    let mut out = ClockFit::new(
        "tracker",
        Evidence::TrackerSyncs,
        FitMethod::LowerEnvelope,
        &fit,
    );
    out.assumed_min_delay_ns = opts.tracker_sync_min_delay_ns;
    out.device_span_ns = span(&pairs);
    out.notes.push(format!(
        "frame counter: {period_ns:.3} ns per frame in `Time [sec]`, {rate_ppm:+.2} ppm from the nominal {rate_hz} Hz (tool {})",
        tool.name
    ));
    if outside > 0 {
        out.notes.push(format!(
            "{outside} tracker sync events name frames more than 1 s from any logged frame (not used)"
        ));
    }
    out.evidence_pairs = pairs;
    Ok(Ok(out))
}

/// Console digital-output commands matched to the output edges they caused.
struct OutputSyncs {
    /// `(t_dev of the first row showing the new value, t_dev of the row before, console t)`.
    matched: Vec<(i64, i64, i64)>,
    notes: Vec<String>,
}

/// Matches console `sync` (robot) commands to edges of the same output bit in the robot
/// log. The association is the shift between the two sequences under which the most
/// consecutive intervals agree (device vs reference, within two controller periods + 5 ms
/// + 200 ppm) and the values agree; a tie is an error.
fn match_output_syncs(robot: &RobotStream, console: &ConsoleLog) -> Result<OutputSyncs, String> {
    if robot.digital_out.len() != robot.len() || robot.is_empty() {
        return Err(
            "the log has no digital-output column, so the console robot sync \
                    events cannot be matched"
                .into(),
        );
    }
    let mut steps: Vec<i64> = robot.t_dev_ns.windows(2).map(|w| w[1] - w[0]).collect();
    steps.sort_unstable();
    let period = steps.get(steps.len() / 2).copied().unwrap_or(0);
    let mut bits: Vec<u32> = Vec::new();
    let mut cmds: Vec<(u32, i64, u8)> = Vec::new();
    for e in &console.events {
        if let ConsoleEvent::SyncRobot { signal, value } = &e.event {
            let bit = signal
                .strip_prefix("digital_out_")
                .and_then(|b| b.parse::<u32>().ok())
                .filter(|b| *b < 32)
                .ok_or_else(|| format!("console sync signal {signal:?} is not digital_out_<n>"))?;
            if !bits.contains(&bit) {
                bits.push(bit);
            }
            cmds.push((bit, e.t_ns, *value));
        }
    }
    let mut out = OutputSyncs {
        matched: Vec::new(),
        notes: Vec::new(),
    };
    for bit in bits {
        // Commands that change the commanded value (a repeat causes no edge).
        let mut syncs: Vec<(i64, u8)> = Vec::new();
        for &(b, t, v) in &cmds {
            if b == bit && syncs.last().is_none_or(|s| s.1 != v) {
                syncs.push((t, v));
            }
        }
        let dout = robot.digital_out.as_slice();
        let value = |k: usize| ((dout[k] >> bit) & 1) as u8;
        let edges: Vec<(usize, u8)> = (1..robot.len())
            .filter(|&k| value(k) != value(k - 1))
            .map(|k| (k, value(k)))
            .collect();
        let tol = |dt: i64| 2 * period + 5_000_000 + dt.abs() / 5_000;
        let mut best: Option<(usize, i64)> = None;
        let mut tie = false;
        let (ne, ns) = (edges.len() as i64, syncs.len() as i64);
        for shift in -(ne - 1)..ns {
            let pair = |i: i64| -> Option<(usize, i64)> {
                let j = i + shift;
                (j >= 0 && j < ns && i >= 0 && i < ne)
                    .then(|| (edges[i as usize], syncs[j as usize]))
                    .filter(|(e, s)| e.1 == s.1)
                    .map(|(e, s)| (e.0, s.0))
            };
            let score = (0..ne - 1)
                .filter(|&i| match (pair(i), pair(i + 1)) {
                    (Some(a), Some(b)) => {
                        let dd = robot.t_dev_ns[b.0] - robot.t_dev_ns[a.0];
                        let dr = b.1 - a.1;
                        (dd - dr).abs() <= tol(dr)
                    }
                    _ => false,
                })
                .count();
            match best {
                Some((s, _)) if score < s => {}
                Some((s, _)) if score == s => tie = true,
                _ => {
                    best = Some((score, shift));
                    tie = false;
                }
            }
        }
        let Some((score, shift)) = best.filter(|b| b.0 > 0) else {
            out.notes.push(format!(
                "digital_out_{bit}: {} console commands, {} edges, no consistent association",
                syncs.len(),
                edges.len()
            ));
            continue;
        };
        if tie {
            return Err(format!(
                "digital_out_{bit}: the {} console commands match the {} output edges equally \
                 well under several shifts (ambiguous association)",
                syncs.len(),
                edges.len()
            ));
        }
        let mut used = 0;
        for i in 0..ne {
            let j = i + shift;
            if j < 0 || j >= ns {
                continue;
            }
            let (e, s) = (edges[i as usize], syncs[j as usize]);
            if e.1 != s.1 {
                continue;
            }
            // Keep the pair when one of its intervals is consistent.
            let consistent = |i2: i64| -> bool {
                let j2 = i2 + shift;
                if i2 < 0 || i2 >= ne || j2 < 0 || j2 >= ns {
                    return false;
                }
                let (e2, s2) = (edges[i2 as usize], syncs[j2 as usize]);
                if e2.1 != s2.1 {
                    return false;
                }
                let dd = robot.t_dev_ns[e2.0] - robot.t_dev_ns[e.0];
                let dr = s2.0 - s.0;
                (dd - dr).abs() <= tol(dr)
            };
            if consistent(i - 1) || consistent(i + 1) {
                out.matched
                    .push((robot.t_dev_ns[e.0], robot.t_dev_ns[e.0 - 1], s.0));
                used += 1;
            }
        }
        out.notes.push(format!(
            "digital_out_{bit}: {} console commands, {} edges, {used} matched (shift {shift}, {score} consistent intervals)",
            syncs.len(),
            edges.len()
        ));
    }
    Ok(out)
}

/// The robot controller clock from console digital-output syncs. The new value shows in the
/// first row at or after command + delay, delay ∈ [min, max]: so
/// `model(t_row) ≥ t_cmd + min` and `model(t_row_before) < t_cmd + max`. With both bounds
/// the fit is [`fit_output_edges`] (after gating edges whose bracket midpoint is a
/// Theil–Sen outlier); with no maximum, or when the bounds contradict each other, the
/// upper envelope of the lower bounds (noted).
///
/// The evidence is thin: at 500 Hz with 5 s syncs a 150 s case gives ~30 edges, each
/// placing the clock only within delay spread + one period (3.2 ms), so the skew is known
/// to ~3 ppm rms (simulated) and exceeds 5 ppm on some cases (6.0 ppm on `small` seed 8).
/// So when the case has an MCAP robot log stamped with `header.stamp` (the same controller
/// clock), its joint-state messages' host `log_time` against their stamp is a second,
/// dense evidence (~75 000 arrivals, each late by a positive transport delay): the lower
/// envelope of those arrivals measures the skew to ~0.001 ppm, and that measurement
/// enters the output-edge posterior as a Gaussian prior on the skew
/// ([`fit_output_edges_with_skew_prior`]), so the output syncs still set the offset (the
/// transport delay's minimum is not bounded by the case format, the output delay is). An
/// arrival skew the edges exclude is noted and not used.
fn fit_robot(
    robot: &RobotStream,
    console: &ConsoleLog,
    stream: &str,
    arrivals: &std::result::Result<Vec<(i64, i64)>, String>,
    opts: &ClockFitOptions,
) -> Result<ClockFit> {
    let path = robot.source.as_path();
    let what = format!("the robot sync events of {}", console.source.display());
    let commands = console
        .events
        .iter()
        .filter(|e| matches!(e.event, ConsoleEvent::SyncRobot { .. }))
        .count();
    if commands < opts.min_pairs {
        // Separately logged: no output syncs. The host arrivals are the evidence.
        return fit_robot_arrivals(robot, stream, arrivals, opts).map_err(|why| {
            Error::invalid(
                path,
                format!(
                    "{stream} clock: no evidence to align it: {commands} robot sync events in {} \
                     (at least {} needed), and no host arrival times ({why}); record the console's \
                     digital-output syncs, or the robot in an MCAP with header.stamp and log_time",
                    console.source.display(),
                    opts.min_pairs
                ),
            )
        });
    }
    let syncs = match_output_syncs(robot, console)
        .map_err(|m| Error::invalid(path, format!("{stream} clock: {m}")))?;
    let m = &syncs.matched;
    let too_few = |have| {
        fit_err(
            path,
            stream,
            FitError::TooFewPairs {
                have,
                need: opts.min_pairs,
            },
            &what,
        )
    };
    if m.len() < opts.min_pairs {
        return Err(too_few(m.len()));
    }
    let dmin = opts.robot_output_min_delay_ns;
    let mut notes = syncs.notes.clone();
    let mut fit = None;
    let evidence_span = span(&m.iter().map(|p| (p.0, 0)).collect::<Vec<_>>());
    let skew_prior = match arrivals
        .as_ref()
        .map_err(|e| e.clone())
        .and_then(|a| arrival_skew(a, evidence_span, opts))
    {
        Ok(e) => Some(e),
        Err(why) => {
            notes.push(format!("skew from the output syncs alone ({why})"));
            None
        }
    };
    let mut evidence = Evidence::RobotOutputSyncs;
    if let Some(dmax) = opts.robot_output_max_delay_ns {
        // Gate on the bracket midpoints (symmetric error: delay spread and one period).
        let mids: Vec<(i64, i64)> = m
            .iter()
            .map(|&(t1, t0, c)| (t0 + (t1 - t0) / 2, c + (dmin + dmax) / 2))
            .collect();
        let ts =
            fit_theil_sen(&mids, opts.gate_mads).map_err(|e| fit_err(path, stream, e, &what))?;
        let r: Vec<f64> = mids
            .iter()
            .map(|p| (p.1 - ts.model.to_reference(p.0)) as f64)
            .collect();
        let (med, mad) = median_mad(&r);
        let sigma = 1.4826 * mad;
        let keep: Vec<usize> = (0..m.len())
            .filter(|&i| sigma == 0.0 || (r[i] - med).abs() <= opts.gate_mads * sigma)
            .collect();
        let edges: Vec<OutputEdge> = keep
            .iter()
            .map(|&i| OutputEdge {
                row_ns: m[i].0,
                row_before_ns: m[i].1,
                command_ref_ns: m[i].2,
            })
            .collect();
        let mut combined = None;
        if let Some((mean, sd, offset, note)) = &skew_prior {
            match fit_output_edges_with_skew_prior(&edges, dmin, dmax, Some((*mean, *sd))) {
                Ok(f) => {
                    // The arrivals' offset (their least delay assumed) joins the edges when
                    // the two agree within 3 σ of their difference.
                    let (t, r, osd) = *offset;
                    let gap = (f.model.to_reference(t) - r) as f64;
                    let tol = 3.0 * (osd.powi(2) + f.offset_uncertainty_ns.powi(2)).sqrt();
                    let both = (gap.abs() <= tol)
                        .then(|| {
                            fit_output_edges_with_priors(
                                &edges,
                                dmin,
                                dmax,
                                Some((*mean, *sd)),
                                Some(*offset),
                            )
                            .ok()
                        })
                        .flatten();
                    match both {
                        Some(g) => {
                            combined = Some((
                                g,
                                format!(
                                    "{note}; offset from the output syncs and the arrivals' lower envelope less {:.3} ± {:.3} ms (clock.robot_arrival_min_delay_ms), {:+.3} ms apart",
                                    opts.robot_arrival_min_delay_ns as f64 * 1e-6,
                                    osd * 1e-6,
                                    gap * 1e-6
                                ),
                            ))
                        }
                        None => {
                            notes.push(format!(
                                "the MCAP arrivals' offset is {:+.3} ms from the output syncs' (beyond {:.3} ms): the least transport delay is not {:.3} ms; offset from the syncs alone",
                                -gap * 1e-6,
                                tol * 1e-6,
                                opts.robot_arrival_min_delay_ns as f64 * 1e-6
                            ));
                            combined = Some((f, note.clone()));
                        }
                    }
                }
                Err(e) => notes.push(format!(
                    "the MCAP arrival skew {mean:+.3} ± {sd:.3} ppm contradicts the output syncs ({e}): not used"
                )),
            }
        }
        let got = match combined {
            Some((f, note)) => {
                notes.push(note);
                evidence = Evidence::RobotOutputSyncsAndArrivals;
                Ok(f)
            }
            None => fit_output_edges(&edges, dmin, dmax),
        };
        match got {
            Ok(mut f) if keep.len() >= opts.min_pairs => {
                f.pairs = 2 * m.len();
                fit = Some((f, FitMethod::OutputEdgePosterior, Some(dmax)));
            }
            Ok(_) => return Err(too_few(keep.len())),
            Err(e) => notes.push(format!(
                "two-sided fit with delays [{dmin}, {dmax}] ns failed ({e}); fell back to the one-sided fit"
            )),
        }
    }
    let fit = match fit {
        Some(f) => f,
        None => {
            let lower: Vec<(i64, i64)> = m.iter().map(|&(t1, _, c)| (t1, c + dmin)).collect();
            let f = fit_upper_envelope(&lower, opts.gate_mads)
                .map_err(|e| fit_err(path, stream, e, &what))?;
            if f.inliers < opts.min_pairs {
                return Err(too_few(f.inliers));
            }
            check_no_step(path, stream, &lower, opts, |p| {
                fit_upper_envelope(p, opts.gate_mads)
            })?;
            (f, FitMethod::UpperEnvelope, None)
        }
    };
    let (f, method, dmax) = fit;
    let mut out = ClockFit::new(stream, evidence, method, &f);
    out.assumed_min_delay_ns = dmin;
    out.assumed_max_delay_ns = dmax;
    out.device_span_ns = evidence_span;
    out.notes = notes;
    Ok(out)
}

/// The robot clock from its host arrivals alone: the lower envelope of
/// `(header.stamp, log_time − robot_arrival_min_delay_ns)`. `Err` says why there are none.
fn fit_robot_arrivals(
    robot: &RobotStream,
    stream: &str,
    arrivals: &std::result::Result<Vec<(i64, i64)>, String>,
    opts: &ClockFitOptions,
) -> std::result::Result<ClockFit, String> {
    let arrivals = arrivals.as_ref().map_err(|e| e.clone())?;
    if arrivals.len() < opts.min_pairs.max(3) {
        return Err(format!("{} MCAP arrivals", arrivals.len()));
    }
    let d = opts.robot_arrival_min_delay_ns;
    let pairs: Vec<(i64, i64)> = least_delayed_per_bucket(arrivals, ARRIVAL_BUCKETS)
        .into_iter()
        .map(|(t, a)| (t, a - d))
        .collect();
    let f = fit_lower_envelope(&pairs, opts.gate_mads).map_err(|e| e.to_string())?;
    let path = robot.source.as_path();
    check_no_step(path, stream, &pairs, opts, |p| {
        fit_lower_envelope(p, opts.gate_mads)
    })
    .map_err(|e| e.to_string())?;
    let mut out = ClockFit::new(
        stream,
        Evidence::RobotArrivals,
        FitMethod::LowerEnvelope,
        &f,
    );
    // The least delay is an assumption known to `robot_arrival_delay_sd_ns`.
    out.offset_uncertainty_ns = f
        .offset_uncertainty_ns
        .hypot(opts.robot_arrival_delay_sd_ns as f64);
    out.assumed_min_delay_ns = d;
    out.device_span_ns = span(&pairs);
    out.notes.push(format!(
        "no robot sync events: offset and skew from the lower envelope of {} MCAP joint-state arrivals (least delayed of {} buckets), assuming a least transport delay of {:.3} ms (clock.robot_arrival_min_delay_ms)",
        arrivals.len(),
        ARRIVAL_BUCKETS,
        d as f64 * 1e-6
    ));
    Ok(out)
}

/// The MCAP robot stream: `header.stamp` is the controller clock (docs/case-format.md §7),
/// so it takes the RTDE log's fit; without an RTDE log it is fitted from its own digital
/// outputs if it has them. Stamps from `log_time` are host receive times: the reference.
fn fit_robot_mcap(
    mcap: &RobotStream,
    robot: Option<&ClockFit>,
    console: &ConsoleLog,
    arrivals: &std::result::Result<Vec<(i64, i64)>, String>,
    host: &std::result::Result<i64, String>,
    opts: &ClockFitOptions,
) -> Result<ClockFit> {
    let span_of = |r: &RobotStream| {
        [
            r.t_dev_ns.first().copied().unwrap_or(0),
            r.t_dev_ns.last().copied().unwrap_or(0),
        ]
    };
    match (mcap.time_source, robot) {
        (Some(TimeSource::LogTime), _) => {
            let off = *host
                .as_ref()
                .map_err(|why| Error::invalid(&mcap.source, format!("robot_mcap clock: {why}")))?;
            let mut f = ClockFit::new(
                "robot_mcap",
                Evidence::Reference,
                FitMethod::Identity,
                &LineFit {
                    model: ClockModel {
                        device_epoch_ns: 0,
                        reference_epoch_ns: -off,
                        skew_ppm: 0.0,
                    },
                    pairs: 0,
                    inliers: 0,
                    residual_rms_ns: 0.0,
                    residual_max_ns: 0,
                    offset_uncertainty_ns: 0.0,
                    skew_uncertainty_ppm: 0.0,
                },
            );
            f.device_span_ns = span_of(mcap);
            f.notes.push(
                "stamped with log_time (host receive time): on the reference clock, late by the transport delay".into(),
            );
            Ok(f)
        }
        (_, Some(r)) => {
            let s = span_of(mcap);
            let overlap = (s[1].min(r.device_span_ns[1]) - s[0].max(r.device_span_ns[0])).max(0);
            if overlap == 0 {
                return Err(Error::invalid(
                    &mcap.source,
                    format!(
                        "robot_mcap clock: header.stamp range [{}, {}] ns does not overlap the RTDE \
                         log's sync evidence [{}, {}] ns: not the same controller clock",
                        s[0], s[1], r.device_span_ns[0], r.device_span_ns[1]
                    ),
                ));
            }
            let mut f = r.clone();
            f.stream = "robot_mcap".into();
            f.evidence = Evidence::SameClockAsRobot;
            f.method = FitMethod::Copied;
            f.notes = vec![
                "header.stamp is the controller clock of the RTDE log: the robot fit is used"
                    .into(),
            ];
            Ok(f)
        }
        (_, None) => fit_robot(mcap, console, "robot_mcap", arrivals, opts),
    }
}

/// The camera hardware clock from `(hw_timestamp, arrival − min delay)` pairs: the lower
/// envelope (arrival = capture + a positive transport delay). Hardware timestamps that wrap
/// at `camera_timestamp_modulus_ns` are unwrapped; any other backwards step is an error.
fn fit_camera(index: &RgbdIndex, host_off: i64, opts: &ClockFitOptions) -> Result<ClockFit> {
    let path = index.source.as_path();
    let raw: Vec<i64> = index.frames.iter().map(|f| f.t_dev_ns).collect();
    let backwards = |e: BackwardsError| {
        Error::at_record(
            path,
            format!("frame_counter {}", index.frames[e.index].counter),
            format!(
                "camera clock: hw_timestamp goes backwards from {} ns to {} ns",
                e.previous, e.value
            ),
        )
    };
    let (t_dev, wraps) = match opts.camera_timestamp_modulus_ns {
        Some(m) => unwrap_wrapping(&raw, m).map_err(backwards)?,
        None => unwrap_wrapping(&raw, i64::MAX)
            .map_err(|e| backwards(BackwardsError { modulus: 0, ..e }))?,
    };
    let pairs: Vec<(i64, i64)> = t_dev
        .iter()
        .zip(&index.frames)
        .map(|(&t, f)| {
            (
                t,
                f.arrival_ns - host_off - opts.camera_min_arrival_delay_ns,
            )
        })
        .collect();
    let what = "the hardware/arrival timestamp pairs";
    if pairs.len() < opts.min_pairs {
        return Err(fit_err(
            path,
            "camera",
            FitError::TooFewPairs {
                have: pairs.len(),
                need: opts.min_pairs,
            },
            what,
        ));
    }
    let fit =
        fit_lower_envelope(&pairs, opts.gate_mads).map_err(|e| fit_err(path, "camera", e, what))?;
    if fit.inliers < opts.min_pairs {
        return Err(fit_err(
            path,
            "camera",
            FitError::TooFewPairs {
                have: fit.inliers,
                need: opts.min_pairs,
            },
            what,
        ));
    }
    check_no_step(path, "camera", &pairs, opts, |p| {
        fit_lower_envelope(p, opts.gate_mads)
    })?;
    let mut out = ClockFit::new(
        "camera",
        Evidence::ArrivalTimes,
        FitMethod::LowerEnvelope,
        &fit,
    );
    out.assumed_min_delay_ns = opts.camera_min_arrival_delay_ns;
    out.device_span_ns = span(&pairs);
    if wraps > 0 {
        out.notes.push(format!(
            "hardware timestamp wrapped {wraps} times (unwrapped): the model maps unwrapped times, so unwrap with `unwrap_wrapping` before mapping"
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};
    use std::sync::OnceLock;

    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::ingest::case_streams::read_streams;
    use crate::ingest::console::TimedEvent;
    use crate::synth::{Profile, SynthOptions, Truth, generate, read_truth};

    const T_DEV0: i64 = 51_234_500_000_000;
    const T_REF0: i64 = 1_772_442_840_123_456_789;

    fn truth_model(skew_ppm: f64) -> ClockModel {
        ClockModel {
            device_epoch_ns: T_DEV0,
            reference_epoch_ns: T_REF0,
            skew_ppm,
        }
    }

    /// Offset error at device time `t` (ns) and skew error (ppm) of `got` against `want`.
    fn errors(got: &ClockModel, want: &ClockModel, t: i64) -> (i64, f64) {
        (
            got.to_reference(t) - want.to_reference(t),
            got.skew_ppm - want.skew_ppm,
        )
    }

    /// `n` pairs over `span_s` seconds, reference late by `min + Exp(mean)`.
    fn delayed_pairs(
        truth: &ClockModel,
        n: usize,
        span_s: f64,
        min_ns: f64,
        mean_ns: f64,
        seed: u64,
    ) -> Vec<(i64, i64)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|i| {
                let t = T_DEV0 + (i as f64 * span_s * 1e9 / n as f64) as i64;
                let d = min_ns - (1.0 - rng.random_range(0.0..1.0f64)).ln() * mean_ns;
                (t, truth.to_reference(t) + d as i64)
            })
            .collect()
    }

    #[test]
    fn unwrap_counter_handles_u32_and_16_bit_wraps() {
        let m32 = 1u64 << 32;
        let raw = [m32 - 3, m32 - 2, m32 - 1, 0, 1, 5];
        let got = unwrap_counter(&raw, m32).unwrap();
        assert_eq!(got, vec![m32 - 3, m32 - 2, m32 - 1, m32, m32 + 1, m32 + 5]);
        // Two 16-bit wraps, with a gap across the second.
        let raw = [65_530, 2, 40_000, 65_535, 10];
        let got = unwrap_counter(&raw, 1 << 16).unwrap();
        assert_eq!(got, vec![65_530, 65_538, 105_536, 131_071, 131_082]);
        // A small fall is not a wrap.
        let e = unwrap_counter(&[100, 101, 90], 1 << 16).unwrap_err();
        assert_eq!((e.index, e.previous, e.value), (2, 101, 90));
        // Signed timestamps with a µs-counter modulus.
        let m = (1i64 << 32) * 1_000;
        let (t, wraps) = unwrap_wrapping(&[m - 500_000_000, 500_000_000], m).unwrap();
        assert_eq!((t, wraps), (vec![m - 500_000_000, m + 500_000_000], 1));
    }

    #[test]
    fn lower_envelope_recovers_offset_and_skew_under_positive_delays_and_outliers() {
        let truth = truth_model(-23.7);
        let mut pairs = delayed_pairs(&truth, 80, 160.0, 0.0, 1.2e6, 1);
        // Late outliers (a console hiccup) and one impossible early one (mis-association).
        pairs[10].1 += 80_000_000;
        pairs[50].1 += 250_000_000;
        pairs[33].1 -= 16_666_667;
        let mid = T_DEV0 + 80 * NS_PER_S;
        let env = fit_lower_envelope(&pairs, 5.0).unwrap();
        let (de, ds) = errors(&env.model, &truth, mid);
        println!("envelope: offset error {de} ns, skew error {ds:.3} ppm, {env:?}");
        assert!(de.abs() < 100_000 && ds.abs() < 2.0, "{de} ns {ds} ppm");
        assert!(de >= 0, "the envelope can only err late: {de}");
        assert_eq!(env.inliers, 79, "the early point is gated");
        assert!(env.offset_uncertainty_ns > 0.0 && env.offset_uncertainty_ns < 200_000.0);
        // Least squares lands in the middle of the delays and follows the outliers.
        let ls = fit_least_squares(&pairs).unwrap();
        let (le, ls_s) = errors(&ls.model, &truth, mid);
        println!("least squares: offset error {le} ns, skew error {ls_s:.3} ppm");
        assert!(le > 1_000_000, "{le}");
    }

    #[test]
    fn theil_sen_resists_outliers_that_ruin_least_squares() {
        let truth = truth_model(41.0);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut pairs: Vec<(i64, i64)> = (0..60)
            .map(|i| {
                let t = T_DEV0 + i * 2 * NS_PER_S;
                let noise = rng.random_range(-300_000..300_000);
                (t, truth.to_reference(t) + noise)
            })
            .collect();
        // Outliers at the end, all on one side: a lever on the least-squares slope.
        for p in pairs.iter_mut().skip(54) {
            p.1 += 40_000_000;
        }
        let mid = T_DEV0 + 60 * NS_PER_S;
        let ts = fit_theil_sen(&pairs, 5.0).unwrap();
        let (te, tsk) = errors(&ts.model, &truth, mid);
        let ls = fit_least_squares(&pairs).unwrap();
        let (le, lsk) = errors(&ls.model, &truth, mid);
        println!(
            "theil-sen {te} ns {tsk:.3} ppm (inliers {}); least squares {le} ns {lsk:.3} ppm",
            ts.inliers
        );
        assert_eq!(ts.inliers, 54);
        assert!(te.abs() < 150_000 && tsk.abs() < 3.0, "{te} {tsk}");
        assert!(le.abs() > 2_000_000 && lsk.abs() > 50.0, "{le} {lsk}");
        assert!(ts.offset_uncertainty_ns > 10_000.0 && ts.offset_uncertainty_ns < 100_000.0);
    }

    #[test]
    fn output_edges_fit_a_quantised_edge_better_than_one_sided_bounds() {
        // Edges seen at the first 2 ms controller row at or after command + U(0.6, 1.8) ms.
        let truth = truth_model(17.0);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let period = 2_000_000i64;
        let mut edges = Vec::new();
        for i in 0..30 {
            let cmd = T_REF0 + i * 5 * NS_PER_S + rng.random_range(-50_000_000..50_000_000);
            let delay = rng.random_range(600_000..1_800_000);
            let applied_dev = truth.to_device(cmd + delay);
            let k = (applied_dev - T_DEV0 + period - 1).div_euclid(period);
            let row = T_DEV0 + k * period;
            edges.push(OutputEdge {
                row_ns: row,
                row_before_ns: row - period,
                command_ref_ns: cmd,
            });
        }
        let lower: Vec<(i64, i64)> = edges
            .iter()
            .map(|e| (e.row_ns, e.command_ref_ns + 600_000))
            .collect();
        let upper: Vec<(i64, i64)> = edges
            .iter()
            .map(|e| (e.row_before_ns, e.command_ref_ns + 1_800_000))
            .collect();
        let mid = T_DEV0 + 75 * NS_PER_S;
        let up = fit_upper_envelope(&lower, 5.0).unwrap();
        let (ue, us) = errors(&up.model, &truth, mid);
        let fs = fit_feasible_set(&lower, &upper).unwrap();
        let (fe, fsk) = errors(&fs.model, &truth, mid);
        let pm = fit_output_edges(&edges, 600_000, 1_800_000).unwrap();
        let (pe, psk) = errors(&pm.model, &truth, mid);
        println!(
            "upper envelope {ue} ns {us:.3} ppm; feasible-set centroid {fe} ns {fsk:.3} ppm; \
             posterior {pe} ns {psk:.3} ppm ±{:.1} µs ±{:.2} ppm",
            pm.offset_uncertainty_ns * 1e-3,
            pm.skew_uncertainty_ppm
        );
        assert!(
            ue < -100_000,
            "the upper envelope errs early by the unseen delay: {ue}"
        );
        assert!(pe.abs() < 300_000 && psk.abs() < 8.0, "{pe} {psk}");
        assert!(pe.abs() < ue.abs());
        assert!((pe.abs() as f64) < 3.0 * pm.offset_uncertainty_ns);
        assert!(psk.abs() < 3.0 * pm.skew_uncertainty_ppm);
        // The truth lies inside the feasible set.
        assert!((fe.abs() as f64) < 2.0 * fs.offset_uncertainty_ns);
        assert!(fsk.abs() < 2.0 * fs.skew_uncertainty_ppm);
        // Contradictory bounds are an error, not a model.
        let mut bad = upper.clone();
        bad[7].1 -= 20_000_000;
        assert_eq!(fit_feasible_set(&lower, &bad), Err(FitError::Infeasible));
        let mut bad = edges.clone();
        bad[7].command_ref_ns += 20_000_000;
        assert_eq!(
            fit_output_edges(&bad, 600_000, 1_800_000),
            Err(FitError::Infeasible)
        );
        // Lower bounds alone do not bound the model.
        assert_eq!(fit_feasible_set(&lower, &[]), Err(FitError::Unbounded));
    }

    #[test]
    fn a_skew_measurement_sharpens_the_output_edge_posterior() {
        // 30 edges over 150 s leave the skew at a few ppm; a measured skew (as from MCAP
        // arrivals) sharpens it, while the edges still set the offset.
        let truth = truth_model(-12.0);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let period = 2_000_000i64;
        let edges: Vec<OutputEdge> = (0..30)
            .map(|i| {
                let cmd = T_REF0 + i * 5 * NS_PER_S + rng.random_range(-50_000_000..50_000_000);
                let applied = truth.to_device(cmd + rng.random_range(600_000..1_800_000));
                let row = T_DEV0 + (applied - T_DEV0 + period - 1).div_euclid(period) * period;
                OutputEdge {
                    row_ns: row,
                    row_before_ns: row - period,
                    command_ref_ns: cmd,
                }
            })
            .collect();
        let mid = T_DEV0 + 75 * NS_PER_S;
        let alone = fit_output_edges(&edges, 600_000, 1_800_000).unwrap();
        let with = fit_output_edges_with_skew_prior(
            &edges,
            600_000,
            1_800_000,
            Some((truth.skew_ppm + 0.002, 0.01)),
        )
        .unwrap();
        let (ae, ask) = errors(&alone.model, &truth, mid);
        let (we, wsk) = errors(&with.model, &truth, mid);
        println!(
            "edges alone {ae} ns {ask:.3} ppm ±{:.2}; with the skew {we} ns {wsk:.4} ppm ±{:.3}",
            alone.skew_uncertainty_ppm, with.skew_uncertainty_ppm
        );
        assert!(wsk.abs() < 0.05, "{wsk}");
        assert!(with.skew_uncertainty_ppm < 0.02 && alone.skew_uncertainty_ppm > 0.5);
        assert!(we.abs() < 300_000 && (we.abs() as f64) < 3.0 * with.offset_uncertainty_ns);
        // A skew the edges exclude is refused, not averaged in.
        assert_eq!(
            fit_output_edges_with_skew_prior(
                &edges,
                600_000,
                1_800_000,
                Some((truth.skew_ppm + 200.0, 0.01))
            ),
            Err(FitError::Infeasible)
        );
    }

    #[test]
    fn estimators_refuse_degenerate_evidence() {
        assert!(matches!(
            fit_lower_envelope(&[(5, 10)], 5.0),
            Err(FitError::TooFewPairs { have: 1, need: 2 })
        ));
        assert_eq!(
            fit_lower_envelope(&[(5, 10), (5, 12), (5, 11)], 5.0),
            Err(FitError::Degenerate)
        );
        assert_eq!(
            fit_theil_sen(&[(5, 10), (5, 12)], 5.0),
            Err(FitError::Degenerate)
        );
    }

    // --- On generated cases ------------------------------------------------------------

    fn fixture() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny")
    }

    /// A `small` case per seed, generated once per test binary.
    fn small_case(seed: u64) -> PathBuf {
        static CASES: OnceLock<std::sync::Mutex<Vec<(u64, tempfile::TempDir)>>> = OnceLock::new();
        let cases = CASES.get_or_init(Default::default);
        let mut cases = cases.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, d)) = cases.iter().find(|(s, _)| *s == seed) {
            return d.path().join("case");
        }
        let dir = tempfile::Builder::new()
            .prefix("arthrocut-clock-")
            .tempdir()
            .unwrap();
        generate(
            &dir.path().join("case"),
            &SynthOptions::new(Profile::Small, seed),
        )
        .unwrap();
        let p = dir.path().join("case");
        cases.push((seed, dir));
        p
    }

    fn open(dir: &Path) -> (Case, Streams, Truth) {
        let case = Case::open(dir).unwrap();
        let streams = read_streams(&case).unwrap();
        (case, streams, read_truth(dir).unwrap())
    }

    /// Checks every fitted clock of a case against the generator's truth at the middle of
    /// the stream's evidence; returns (stream, offset error ns, skew error ppm).
    fn check_case(dir: &Path, label: &str, max_offset_ns: i64, max_skew_ppm: f64) {
        let (case, streams, truth) = open(dir);
        let fits = fit_clocks(&streams, &case).unwrap();
        let names: Vec<&str> = fits.fits.iter().map(|f| f.stream.as_str()).collect();
        assert_eq!(
            names,
            ["console", "tracker", "robot", "robot_mcap", "camera"]
        );
        assert_eq!(fits.get("console").unwrap().model, ClockModel::IDENTITY);
        let mut failures = Vec::new();
        for (stream, want) in [
            ("tracker", truth.tracker.clock),
            ("robot", truth.robot.clock),
            ("robot_mcap", truth.robot.clock),
            ("camera", truth.camera.clock),
        ] {
            let f = fits.get(stream).unwrap();
            let mid = f.device_span_ns[0] / 2 + f.device_span_ns[1] / 2;
            let (de, ds) = errors(&f.model, &want, mid);
            println!(
                "{label} {stream:>10}: offset error {:+8.1} µs, skew error {ds:+7.3} ppm \
                 ({:?}, {}/{} pairs, unc ±{:.1} µs ±{:.2} ppm, rms {:.1} µs)",
                de as f64 * 1e-3,
                f.method,
                f.inliers,
                f.pairs,
                f.offset_uncertainty_ns * 1e-3,
                f.skew_uncertainty_ppm,
                f.residual_rms_ns * 1e-3
            );
            // The stated uncertainty must be honest too: within 4 of it (envelope errors
            // are one-sided and heavy-tailed, so 3 σ is exceeded now and then).
            let honest = (de.abs() as f64) < 4.0 * f.offset_uncertainty_ns + 2_000.0
                && ds.abs() < 4.0 * f.skew_uncertainty_ppm + 0.05;
            if de.abs() >= max_offset_ns || ds.abs() >= max_skew_ppm || !honest {
                failures.push(format!(
                    "{label} {stream}: offset error {de} ns, skew error {ds:.3} ppm"
                ));
            }
        }
        assert!(failures.is_empty(), "{failures:#?}");
        // Provenance serialises.
        let json = serde_json::to_string(&fits).unwrap();
        assert!(
            json.contains("\"lower_envelope\"") && json.contains("\"output_edge_posterior\""),
            "{json}"
        );
    }

    #[test]
    fn clocks_of_the_tiny_fixture_match_the_truth() {
        // 30 s with 1 s syncs, 125 Hz edges and 24 camera frames: the offsets meet 1 ms, but
        // the skews are known only to ~10 (tracker), ~30 (camera) and ~60 ppm (robot) rms.
        check_case(&fixture(), "tiny/7", 1_000_000, 100.0);
    }

    #[test]
    fn clocks_of_small_cases_match_the_truth_within_1_ms_and_5_ppm() {
        for seed in [3, 11] {
            check_case(&small_case(seed), &format!("small/{seed}"), 1_000_000, 5.0);
        }
    }

    /// Run with `cargo test --lib align::clock -- --ignored --nocapture`: more seeds.
    #[test]
    #[ignore = "generates eight small cases (~1 min)"]
    fn clock_errors_over_more_small_seeds() {
        for seed in 1..=8 {
            check_case(&small_case(seed), &format!("small/{seed}"), 1_000_000, 5.0);
        }
    }

    fn sync_tracker(e: &TimedEvent) -> bool {
        matches!(e.event, ConsoleEvent::SyncTracker { .. })
    }

    #[test]
    fn too_few_sync_events_leave_the_stream_to_other_evidence() {
        // Two tracker syncs: not enough to fit from, so the tracker is left to the motion.
        let (case, mut streams, _) = open(&fixture());
        let mut kept = 0;
        streams.console.events.retain(|e| {
            if sync_tracker(e) {
                kept += 1;
                kept <= 2
            } else {
                true
            }
        });
        let fits = fit_clocks(&streams, &case).unwrap();
        assert!(fits.get("tracker").is_none());
        let (_, why) = &fits.pending[0];
        assert!(
            why.contains("2 tracker sync events") && why.contains("at least 3"),
            "{why}"
        );
        // No robot syncs: the MCAP arrivals place the robot clock.
        let (case, mut streams, truth) = open(&fixture());
        streams
            .console
            .events
            .retain(|e| !matches!(e.event, ConsoleEvent::SyncRobot { .. }));
        let fits = fit_clocks(&streams, &case).unwrap();
        let r = fits.get("robot").unwrap();
        assert_eq!(r.evidence, Evidence::RobotArrivals);
        let mid = r.device_span_ns[0] / 2 + r.device_span_ns[1] / 2;
        let (de, _) = errors(&r.model, &truth.robot.clock, mid);
        assert!(de.abs() < 500_000, "{de}");
        // Neither syncs nor arrivals: refused, naming the stream and the missing evidence.
        streams.robot_mcap = None;
        let e = fit_clocks(&streams, &case).unwrap_err().to_string();
        assert!(
            e.contains("rtde.csv")
                && e.contains("robot clock: no evidence")
                && e.contains("0 robot sync events")
                && e.contains("no MCAP robot log"),
            "{e}"
        );
    }

    #[test]
    fn a_console_on_a_monotonic_clock_is_placed_by_its_case_start() {
        // The same case with the console 1.7e18 ns behind (since boot): every fit moves with
        // it once case_start says the host's Unix time; without that, arrivals are refused.
        let (case, streams, _) = open(&fixture());
        let unix = fit_clocks(&streams, &case).unwrap();
        let (mut case, mut streams, _) = open(&fixture());
        case.manifest.clock.console_clock = Some("monotonic".into());
        let boot = 1_772_000_000_000_000_000i64;
        for e in &mut streams.console.events {
            e.t_ns -= boot;
            if let ConsoleEvent::CaseStart { unix_ns, .. } = &mut e.event {
                *unix_ns = Some(e.t_ns + boot);
            }
        }
        let mono = fit_clocks(&streams, &case).unwrap();
        for stream in ["robot", "robot_mcap", "camera"] {
            let (a, b) = (unix.get(stream).unwrap(), mono.get(stream).unwrap());
            let t = a.device_span_ns[0] / 2 + a.device_span_ns[1] / 2;
            let d = a.model.to_reference(t) - boot - b.model.to_reference(t);
            assert!(d.abs() <= 2, "{stream}: {d} ns");
        }
        for e in &mut streams.console.events {
            if let ConsoleEvent::CaseStart { unix_ns, .. } = &mut e.event {
                *unix_ns = None;
            }
        }
        let e = fit_clocks(&streams, &case).unwrap_err().to_string();
        assert!(
            e.contains("frames.csv") && e.contains("monotonic") && e.contains("unix_ns"),
            "{e}"
        );
    }

    #[test]
    fn a_clock_that_jumps_is_an_error() {
        // Camera hardware clock stepping back by 300 ms (not a wrap).
        let (case, mut streams, _) = open(&fixture());
        let (index, _) = streams.rgbd.as_mut().unwrap();
        let n = index.frames.len();
        for f in &mut index.frames[n / 2..] {
            f.t_dev_ns -= 1_300_000_000;
        }
        let counter = index.frames[n / 2].counter;
        let e = fit_clocks(&streams, &case).unwrap_err().to_string();
        assert!(
            e.contains("frames.csv")
                && e.contains(&format!("frame_counter {counter}"))
                && e.contains("backwards"),
            "{e}"
        );
        // A wrap of the 32-bit µs hardware counter is unwrapped and noted.
        let (case, mut streams, truth) = open(&fixture());
        let m = (1i64 << 32) * 1_000;
        let (index, _) = streams.rgbd.as_mut().unwrap();
        let n = index.frames.len();
        for f in &mut index.frames[n / 2..] {
            f.t_dev_ns -= m;
        }
        let fits = fit_clocks(&streams, &case).unwrap();
        let cam = fits.get("camera").unwrap();
        assert!(
            cam.notes.iter().any(|s| s.contains("wrapped 1 times")),
            "{:?}",
            cam.notes
        );
        let mid = cam.device_span_ns[0] / 2 + cam.device_span_ns[1] / 2;
        let (de, _) = errors(&cam.model, &truth.camera.clock, mid);
        assert!(de.abs() < 1_000_000, "{de}");
        // The tracker clock stepping forward by 20 ms half-way: one model cannot fit.
        let (case, mut streams, _) = open(&fixture());
        let tools = &mut streams.tracking.tools;
        let n = tools[0].t_dev_ns.len();
        for t in tools.iter_mut() {
            for x in &mut t.t_dev_ns[n / 2..] {
                *x += 20_000_000;
            }
        }
        let frame = streams.tracking.tools[0].counter[n / 2];
        let e = fit_clocks(&streams, &case).unwrap_err().to_string();
        assert!(
            e.contains("ndi_track.csv")
                && e.contains(&format!("frame {frame}"))
                && e.contains("jumps by +19.9")
                && e.contains("clock step"),
            "{e}"
        );
        // The camera clock stepping forward by 20 ms: the halves disagree.
        let (case, mut streams, _) = open(&fixture());
        let (index, _) = streams.rgbd.as_mut().unwrap();
        let n = index.frames.len();
        for f in &mut index.frames[n / 2..] {
            f.t_dev_ns += 20_000_000;
        }
        let e = fit_clocks(&streams, &case).unwrap_err().to_string();
        assert!(
            e.contains("frames.csv") && e.contains("camera clock") && e.contains("clock step"),
            "{e}"
        );
    }

    #[test]
    fn a_reference_other_than_the_console_is_refused() {
        let (mut case, streams, _) = open(&fixture());
        case.manifest.clock.reference = "tracker".into();
        let e = fit_clocks(&streams, &case).unwrap_err().to_string();
        assert!(
            e.contains("case.toml") && e.contains("clock.reference"),
            "{e}"
        );
    }
}
