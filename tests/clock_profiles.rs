//! Clocks from the evidence each recording setup carries, against the generator's truth,
//! over ≥ 10 seeds of every evidence profile (issue "Clocks from the evidence real
//! recordings carry"): the tracker's measurement time and the robot clock within 0.5 ms over
//! the whole span, skews within 2 ppm, the tracker latency (when syncs separate it) within
//! 1 ms; the separately logged profile builds with no sync event at all. Each case is a
//! `--streams-only` small case (2.5 min of tracking, robot and console), generated in
//! parallel by the library.

mod common;

use std::path::{Path, PathBuf};

use arthrocut::align::clock::{ClockFitOptions, Evidence};
use arthrocut::align::run::fit_case_clocks;
use arthrocut::align::timeline::{AlignClocks, AlignOptions, build_timeline};
use arthrocut::ingest::case::read_json;
use arthrocut::ingest::case_streams::{Case, read_streams};
use arthrocut::ingest::console::ConsoleEvent;
use arthrocut::ingest::preop::{read_plan, read_registration};
use arthrocut::synth::{
    self, EvidenceProfile, MotionPace, Profile, SynthOptions, Timing, tracking::Dropout,
};
use arthrocut::time::ClockModel;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use rayon::prelude::*;

/// An evidence profile of the sweep.
struct EvidenceCase {
    name: &'static str,
    timing: Timing,
    noise: bool,
}

fn profiles() -> Vec<EvidenceCase> {
    let realistic = Some([0.15, 0.05]);
    vec![
        EvidenceCase {
            name: "polled",
            timing: Timing {
                max_skew_ppm: Some(100.0),
                tracker_noise: realistic,
                ..Timing::default()
            },
            noise: true,
        },
        EvidenceCase {
            name: "polled+robot-latency, slow",
            timing: Timing {
                robot_log_latency_ns: 1_000_000,
                pace: MotionPace::Slow,
                max_skew_ppm: Some(100.0),
                tracker_noise: realistic,
                ..Timing::default()
            },
            noise: true,
        },
        EvidenceCase {
            name: "polled, fast",
            timing: Timing {
                pace: MotionPace::Fast,
                max_skew_ppm: Some(100.0),
                tracker_noise: realistic,
                ..Timing::default()
            },
            noise: true,
        },
        EvidenceCase {
            name: "separate, slow",
            timing: Timing {
                evidence: EvidenceProfile::Separate,
                pace: MotionPace::Slow,
                max_skew_ppm: Some(100.0),
                tracker_noise: realistic,
                ..Timing::default()
            },
            noise: true,
        },
        EvidenceCase {
            name: "separate+robot-latency, fast",
            timing: Timing {
                evidence: EvidenceProfile::Separate,
                robot_log_latency_ns: 1_000_000,
                pace: MotionPace::Fast,
                max_skew_ppm: Some(100.0),
                tracker_noise: realistic,
                ..Timing::default()
            },
            noise: true,
        },
    ]
}

const SEEDS: std::ops::RangeInclusive<u64> = 1..=10;

fn generate(root: &Path, label: &str, seed: u64, timing: Timing, noise: bool) -> PathBuf {
    let dir = root.join(format!("{}-{seed}", label.replace([' ', ',', '+'], "_")));
    let opts = SynthOptions {
        noise,
        timing,
        streams_only: true,
        ..SynthOptions::new(Profile::Small, seed)
    };
    synth::generate(&dir, &opts).unwrap();
    dir
}

/// Largest |a(t) − b(t)| over `[t0, t1]` for two affine maps (at the ends).
fn worst_over(a: &ClockModel, b: &ClockModel, span: [i64; 2]) -> i64 {
    span.iter()
        .map(|&t| (a.to_reference(t) - b.to_reference(t)).abs())
        .max()
        .unwrap()
}

#[derive(Debug)]
struct Errors {
    measured_ns: i64,
    tracker_skew_ppm: f64,
    latency_ns: Option<i64>,
    robot_ns: i64,
    robot_skew_ppm: f64,
    tracker_evidence: Evidence,
    /// 1 σ the pipeline states for the measurement time over the span, ns.
    measured_sigma_ns: f64,
}

fn errors(dir: &Path) -> Errors {
    let case = Case::open(dir).unwrap();
    let streams = read_streams(&case).unwrap();
    let truth = synth::read_truth(dir).unwrap();
    let reg = read_registration(
        &case.path(&case.manifest.files.registration),
        &Default::default(),
    )
    .unwrap();
    let opts = ClockFitOptions::from_hints(&case.manifest.clock);
    let (clocks, latency, _) = fit_case_clocks(&case, &streams, &reg, &opts)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let t = clocks.get("tracker").unwrap();
    let r = clocks.get("robot").unwrap();
    // The tracker's measurement time: clock minus latency, fitted and true.
    let shift = |m: &ClockModel, l: i64| ClockModel {
        reference_epoch_ns: m.reference_epoch_ns - l,
        ..*m
    };
    let fitted = shift(&t.model, latency.latency_ns);
    let want = shift(&truth.tracker.clock, truth.tracker.latency_ns);
    let synced = t.evidence == Evidence::TrackerSyncsAndMotion;
    Errors {
        measured_ns: worst_over(&fitted, &want, t.device_span_ns),
        tracker_skew_ppm: t.model.skew_ppm - truth.tracker.clock.skew_ppm,
        latency_ns: synced.then(|| latency.latency_ns - truth.tracker.latency_ns),
        robot_ns: worst_over(&r.model, &truth.robot.clock, r.device_span_ns),
        robot_skew_ppm: r.model.skew_ppm - truth.robot.clock.skew_ppm,
        tracker_evidence: t.evidence,
        measured_sigma_ns: if synced {
            latency.uncertainty_ns as f64 + t.span_uncertainty_ns()
        } else {
            t.span_uncertainty_ns()
        },
    }
}

#[test]
fn every_evidence_profile_meets_half_a_millisecond_over_ten_seeds() {
    let tmp = tempfile::tempdir().unwrap();
    let mut failures = Vec::new();
    for p in profiles() {
        let rows: Vec<(u64, Errors)> = SEEDS
            .into_par_iter()
            .map(|seed| {
                let dir = generate(tmp.path(), p.name, seed, p.timing, p.noise);
                let e = errors(&dir);
                std::fs::remove_dir_all(&dir).ok();
                (seed, e)
            })
            .collect();
        eprintln!(
            "{:<30} {:>4} | {:>9} {:>7} {:>8} | {:>9} | {:>9} {:>8} | tracker evidence",
            "profile", "seed", "meas µs", "±µs", "ppm", "lat µs", "robot µs", "ppm"
        );
        let mut worst = (0u64, 0i64);
        for (seed, e) in &rows {
            eprintln!(
                "{:<30} {seed:>4} | {:>+9.1} {:>7.1} {:>+8.3} | {:>9} | {:>+9.1} {:>+8.3} | {:?}",
                p.name,
                e.measured_ns as f64 * 1e-3,
                e.measured_sigma_ns * 1e-3,
                e.tracker_skew_ppm,
                e.latency_ns
                    .map_or("-".into(), |l| format!("{:+.1}", l as f64 * 1e-3)),
                e.robot_ns as f64 * 1e-3,
                e.robot_skew_ppm,
                e.tracker_evidence
            );
            let worst_here = e
                .measured_ns
                .max(e.robot_ns)
                .max(e.latency_ns.unwrap_or(0).abs());
            if worst_here >= worst.1 {
                worst = (*seed, worst_here);
            }
            // The stated uncertainty is honest: the error within 4 of it (and 20 µs).
            let honest = (e.measured_ns as f64) < 4.0 * e.measured_sigma_ns + 20_000.0;
            if !honest {
                failures.push(format!(
                    "{} seed {seed}: error {} ns beyond 4 × the stated {:.0} ns",
                    p.name, e.measured_ns, e.measured_sigma_ns
                ));
            }
            let bad = e.measured_ns >= 500_000
                || e.robot_ns >= 500_000
                || e.tracker_skew_ppm.abs() >= 2.0
                || e.robot_skew_ppm.abs() >= 2.0
                || e.latency_ns.is_some_and(|l| l.abs() >= 1_000_000);
            if bad {
                failures.push(format!("{} seed {seed}: {e:?}", p.name));
            }
            let want = match p.timing.evidence {
                EvidenceProfile::Polled => Evidence::TrackerSyncsAndMotion,
                EvidenceProfile::Separate => Evidence::Motion,
            };
            assert_eq!(e.tracker_evidence, want, "{} seed {seed}", p.name);
        }
        let max = |f: &dyn Fn(&Errors) -> f64| rows.iter().map(|(_, e)| f(e)).fold(0.0, f64::max);
        eprintln!(
            "{}: worst seed {} ({:.1} µs); max |error| over seeds: measurement time {:.1} µs, tracker skew {:.3} ppm, latency {:.1} µs, robot {:.1} µs, robot skew {:.3} ppm\n",
            p.name,
            worst.0,
            worst.1 as f64 * 1e-3,
            max(&|e| e.measured_ns as f64 * 1e-3),
            max(&|e| e.tracker_skew_ppm.abs()),
            max(&|e| e.latency_ns.map_or(0.0, |l| l.abs() as f64 * 1e-3)),
            max(&|e| e.robot_ns as f64 * 1e-3),
            max(&|e| e.robot_skew_ppm.abs()),
        );
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The end-effector on the grid with the fitted clocks against the analytic pose, noise-free:
/// within 0.05 mm / 0.02° on every valid step where the blade moves at most 100 mm/s.
#[test]
fn noise_free_end_effector_poses_match_the_truth_with_fitted_clocks() {
    let tmp = tempfile::tempdir().unwrap();
    let cases: Vec<(String, PathBuf)> = [
        ("polled", EvidenceProfile::Polled, MotionPace::Normal, 0),
        (
            "separate",
            EvidenceProfile::Separate,
            MotionPace::Fast,
            1_000_000,
        ),
    ]
    .into_par_iter()
    .flat_map(|(name, evidence, pace, lat)| {
        let tmp = tmp.path();
        (1..=3u64).into_par_iter().map(move |seed| {
            let timing = Timing {
                evidence,
                pace,
                robot_log_latency_ns: lat,
                max_skew_ppm: Some(100.0),
                ..Timing::default()
            };
            (
                format!("{name}/{seed}"),
                generate(tmp, &format!("nf-{name}"), seed, timing, false),
            )
        })
    })
    .collect();
    let mut failures = Vec::new();
    for (label, dir) in &cases {
        eprintln!("{label}: clocks {:?}", errors(dir));
        let case = Case::open(dir).unwrap();
        let streams = read_streams(&case).unwrap();
        let truth = synth::read_truth(dir).unwrap();
        let plan = read_plan(&case.path(&case.manifest.files.plan), &Default::default()).unwrap();
        let reg = read_registration(
            &case.path(&case.manifest.files.registration),
            &Default::default(),
        )
        .unwrap();
        let opts = ClockFitOptions::from_hints(&case.manifest.clock);
        let (clocks, latency, _) = fit_case_clocks(&case, &streams, &reg, &opts).unwrap();
        let tl = build_timeline(
            &case,
            &streams,
            &plan,
            &reg,
            &AlignClocks {
                tracker: clocks.get("tracker").unwrap().model,
                tracker_latency_ns: latency.latency_ns,
                robot: clocks.get("robot").unwrap().model,
                robot_latency_ns: opts.robot_log_latency_ns,
                camera: ClockModel::IDENTITY,
            },
            &AlignOptions::default(),
        )
        .unwrap();
        let dropouts: Vec<Dropout> = read_json(&dir.join("ground_truth/dropouts.json")).unwrap();
        let spec = truth
            .tools
            .iter()
            .find(|t| t.name == tl.end_effector.name)
            .unwrap();
        let (mut worst_mm, mut worst_deg, mut max_speed, mut checked) = (0f64, 0f64, 0f64, 0);
        let at = |t: i64| {
            truth
                .scenario
                .tracker_from_tool(spec.role, t - truth.reference_start_ns)
        };
        for k in 0..tl.grid.len {
            if !tl.end_effector.valid[k] {
                continue;
            }
            let t = tl.grid.t(k);
            let want = at(t);
            let speed = (at(t + 1_000_000).translation.vector
                - at(t - 1_000_000).translation.vector)
                .norm()
                / 2e-3;
            if speed > 100.0 {
                continue;
            }
            max_speed = max_speed.max(speed);
            checked += 1;
            let p = Vector3::from(tl.end_effector.translation_mm[k]);
            let q = tl.end_effector.rotation_wxyz[k];
            let got = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
            worst_mm = worst_mm.max((want.translation.vector - p).norm());
            worst_deg = worst_deg.max(got.angle_to(&want.rotation).to_degrees());
        }
        assert!(!dropouts.is_empty() || checked > 0);
        eprintln!(
            "{label}: {checked} valid steps up to {max_speed:.1} mm/s: worst {worst_mm:.4} mm, {worst_deg:.4}°"
        );
        if worst_mm > 0.05 || worst_deg > 0.02 || max_speed < 50.0 {
            failures.push(format!(
                "{label}: {worst_mm} mm, {worst_deg}°, {max_speed} mm/s"
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// A robot that never moves and no sync events: nothing can place the tracker, and the
/// refusal names the stream and the missing evidence.
#[test]
fn a_still_robot_without_syncs_is_refused_naming_the_missing_evidence() {
    let tmp = tempfile::tempdir().unwrap();
    let timing = Timing {
        evidence: EvidenceProfile::Separate,
        ..Timing::default()
    };
    let dir = generate(tmp.path(), "still", 5, timing, true);
    let case = Case::open(&dir).unwrap();
    let mut streams = read_streams(&case).unwrap();
    assert!(
        !streams
            .console
            .events
            .iter()
            .any(|e| matches!(e.event, ConsoleEvent::SyncTracker { .. }))
    );
    // Freeze the robot and the end-effector at their first pose.
    if let Some(r) = streams.robot.as_mut() {
        let (p, q) = (r.tcp_translation_mm[0], r.tcp_rotation_wxyz[0]);
        r.tcp_translation_mm.iter_mut().for_each(|x| *x = p);
        r.tcp_rotation_wxyz.iter_mut().for_each(|x| *x = q);
    }
    let name = case.manifest.tools.end_effector.clone();
    for t in streams.tracking.tools.iter_mut().filter(|t| t.name == name) {
        let (p, q) = (t.translation_mm[0], t.rotation_wxyz[0]);
        t.translation_mm.iter_mut().for_each(|x| *x = p);
        t.rotation_wxyz.iter_mut().for_each(|x| *x = q);
    }
    let reg = read_registration(
        &case.path(&case.manifest.files.registration),
        &Default::default(),
    )
    .unwrap();
    let opts = ClockFitOptions::from_hints(&case.manifest.clock);
    let e = fit_case_clocks(&case, &streams, &reg, &opts)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ndi_track.csv")
            && e.contains("tracker clock: no evidence to align it")
            && e.contains("0 tracker sync events")
            && e.contains("motion"),
        "{e}"
    );
}

/// A `robot_base_from_tracker` off by 5 mm or by 2° is found, with its size and residual.
#[test]
fn a_wrong_hand_eye_calibration_is_detected_with_its_residual() {
    let tmp = tempfile::tempdir().unwrap();
    let cases: Vec<PathBuf> = (1..=3u64)
        .into_par_iter()
        .map(|seed| {
            let timing = Timing {
                tracker_noise: Some([0.15, 0.05]),
                ..Timing::default()
            };
            generate(tmp.path(), "hand-eye", seed, timing, true)
        })
        .collect();
    for dir in &cases {
        let case = Case::open(dir).unwrap();
        let streams = read_streams(&case).unwrap();
        let reg = read_registration(
            &case.path(&case.manifest.files.registration),
            &Default::default(),
        )
        .unwrap();
        let opts = ClockFitOptions::from_hints(&case.manifest.clock);
        let (_, _, good) = fit_case_clocks(&case, &streams, &reg, &opts).unwrap();
        let c = good.check.unwrap();
        eprintln!("{}: as given {c:?}", dir.display());
        assert!(
            c.base_correction_mm < 1.0 && c.base_correction_deg < 0.2,
            "{c:?}"
        );
        let x = reg
            .robot_base_from_tracker
            .as_ref()
            .unwrap()
            .matrix
            .to_pose(1e-6)
            .unwrap();
        for (label, wrong, mm, deg) in [
            (
                "5 mm",
                nalgebra::Translation3::new(3.0, -4.0, 0.0) * x,
                5.0,
                0.0,
            ),
            (
                "2°",
                x * arthrocut::geom::rotation_deg(Vector3::new(0.3, 1.0, -0.2), 2.0),
                0.0,
                2.0,
            ),
        ] {
            let mut bad = reg.clone();
            bad.robot_base_from_tracker.as_mut().unwrap().matrix =
                arthrocut::geom::RigidJson::from_pose(&wrong);
            let (_, _, m) = fit_case_clocks(&case, &streams, &bad, &opts).unwrap();
            let c = m.check.unwrap();
            eprintln!("{label}: {c:?}");
            assert!(
                c.given_residual_rms_mm > 2.0 * c.fitted_residual_rms_mm,
                "{label}: {c:?}"
            );
            if mm > 0.0 {
                assert!((c.base_correction_mm - mm).abs() < 0.5, "{label}: {c:?}");
            }
            if deg > 0.0 {
                assert!((c.base_correction_deg - deg).abs() < 0.1, "{label}: {c:?}");
            }
        }
        // No hand–eye calibration at all: estimated from the motion, the clock unchanged.
        let mut none = reg.clone();
        none.robot_base_from_tracker = None;
        let (clocks, latency, m) = fit_case_clocks(&case, &streams, &none, &opts).unwrap();
        assert!(m.check.is_none());
        let est = m.robot_base_from_tracker.to_pose(1e-6).unwrap();
        let c = nalgebra::Point3::new(0.0, 0.0, -1700.0);
        let (d_mm, d_deg) = (
            (est * c - x * c).norm(),
            est.rotation.angle_to(&x.rotation).to_degrees(),
        );
        eprintln!("estimated hand–eye: {d_mm:.3} mm, {d_deg:.4}° from the truth");
        assert!(d_mm < 0.5 && d_deg < 0.05, "{d_mm} mm {d_deg}°");
        let truth = synth::read_truth(dir).unwrap();
        let t = clocks.get("tracker").unwrap();
        let shift = |m: &ClockModel, l: i64| ClockModel {
            reference_epoch_ns: m.reference_epoch_ns - l,
            ..*m
        };
        let err = worst_over(
            &shift(&t.model, latency.latency_ns),
            &shift(&truth.tracker.clock, truth.tracker.latency_ns),
            t.device_span_ns,
        );
        assert!(err < 500_000, "{err} ns");
    }
}

/// The separately logged setup builds end to end from the CLI with no sync event, and the
/// uncertainty gate refuses a fit over `clock.max_uncertainty_ms` unless the user opts in,
/// which the manifest records and the QA flags name.
#[test]
fn a_separately_logged_case_builds_and_the_uncertainty_gate_needs_an_opt_in() {
    let tmp = common::tempdir();
    let case = tmp.path().join("case");
    common::synth_tiny(
        &case,
        &["--evidence", "separate", "--robot-log-latency-ms", "1"],
    );
    let console = std::fs::read_to_string(case.join("console/console.jsonl")).unwrap();
    assert!(!console.contains(r#""type":"sync""#));
    let ds = tmp.path().join("ds");
    let (c, d) = (case.to_str().unwrap(), ds.to_str().unwrap());
    let r = common::arthrocut(&["build", c, "--out", d]);
    assert!(r.ok, "{}", r.stderr);
    let id = Case::open(&case).unwrap().manifest.case_id;
    let record = std::fs::read_to_string(ds.join(format!("cases/{id}.json"))).unwrap();
    assert!(record.contains(r#""evidence": "motion""#), "{record}");
    let v = common::arthrocut(&["validate", d]);
    assert!(v.ok, "{}{}", v.stdout, v.stderr);

    // A limit no fit can meet: refused, naming the setting and the flag.
    let toml = case.join("case.toml");
    let text = std::fs::read_to_string(&toml).unwrap();
    let strict = text.replace("[clock]\n", "[clock]\nmax_uncertainty_ms = 0.000001\n");
    assert_ne!(strict, text);
    std::fs::write(&toml, strict).unwrap();
    let ds2 = tmp.path().join("ds2");
    let d2 = ds2.to_str().unwrap();
    let r = common::arthrocut(&["build", c, "--out", d2]);
    assert!(!r.ok);
    assert!(
        r.stderr.contains("too uncertain")
            && r.stderr.contains("clock.max_uncertainty_ms")
            && r.stderr.contains("--accept-uncertain-clocks"),
        "{}",
        r.stderr
    );
    let r = common::arthrocut(&["build", c, "--out", d2, "--accept-uncertain-clocks"]);
    assert!(r.ok, "{}", r.stderr);
    let manifest = std::fs::read_to_string(ds2.join("manifest.json")).unwrap();
    assert!(
        manifest.contains(r#""accept_uncertain_clocks": true"#),
        "{manifest}"
    );
    let record = std::fs::read_to_string(ds2.join(format!("cases/{id}.json"))).unwrap();
    assert!(record.contains("clock_uncertainty_accepted"), "{record}");
}

/// Robot rows without a TCP pose (NaN, as an MCAP joint state with no pose message gives)
/// are skipped by the motion calibration, never propagated into a clock or its uncertainty.
#[test]
fn robot_rows_without_a_pose_do_not_poison_the_motion_calibration() {
    let case = Case::open(&common::fixture()).unwrap();
    let mut streams = read_streams(&case).unwrap();
    let reg = read_registration(
        &case.path(&case.manifest.files.registration),
        &Default::default(),
    )
    .unwrap();
    let opts = ClockFitOptions::from_hints(&case.manifest.clock);
    let (clean, _, _) = fit_case_clocks(&case, &streams, &reg, &opts).unwrap();
    let r = streams.robot.as_mut().unwrap();
    let n = r.tcp_translation_mm.len();
    for k in (n / 3..n / 3 + 40).chain([n / 2, 2 * n / 3]) {
        r.tcp_translation_mm[k] = [f64::NAN; 3];
        r.tcp_rotation_wxyz[k] = [f64::NAN; 4];
    }
    let (holed, latency, motion) = fit_case_clocks(&case, &streams, &reg, &opts).unwrap();
    let (a, b) = (clean.get("tracker").unwrap(), holed.get("tracker").unwrap());
    let t = a.device_span_ns[0] / 2 + a.device_span_ns[1] / 2;
    let d = (a.model.to_reference(t) - b.model.to_reference(t)).abs();
    assert!(d < 50_000, "{d} ns");
    assert!(b.model.skew_ppm.is_finite() && b.offset_uncertainty_ns.is_finite());
    assert!(b.offset_uncertainty_ns > 0.0 && motion.offset_uncertainty_ns > 0.0);
    assert!(latency.uncertainty_ns > 0);
}
