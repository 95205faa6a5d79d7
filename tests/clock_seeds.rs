//! Fitted clocks of generated `small` cases against the generator's truth, over several
//! seeds: offsets within 1 ms at mid-evidence and skews within 5 ppm ("Align" done-when).

mod common;

use std::path::Path;

use arthrocut::align::clock::fit_clocks;
use arthrocut::ingest::case_streams::{Case, read_streams};
use arthrocut::synth;
use arthrocut::time::ClockModel;
use common::*;

/// Offset error (ns) at the middle of the fit's evidence and skew error (ppm) of `stream`.
fn clock_error(dir: &Path, stream: &str) -> (i64, f64, String) {
    let case = Case::open(dir).unwrap();
    let streams = read_streams(&case).unwrap();
    let truth = synth::read_truth(dir).unwrap();
    let fits = fit_clocks(&streams, &case).unwrap();
    let want: ClockModel = match stream {
        "tracker" => truth.tracker.clock,
        "robot" | "robot_mcap" => truth.robot.clock,
        "camera" => truth.camera.clock,
        _ => panic!("{stream}"),
    };
    let f = fits.get(stream).unwrap();
    let mid = f.device_span_ns[0] / 2 + f.device_span_ns[1] / 2;
    (
        f.model.to_reference(mid) - want.to_reference(mid),
        f.model.skew_ppm - want.skew_ppm,
        format!("{:?} ±{:.2} ppm", f.method, f.skew_uncertainty_ppm),
    )
}

/// Prints one table row per case and returns the failures.
fn table(cases: &[(String, std::path::PathBuf)]) -> Vec<String> {
    let mut failures = Vec::new();
    eprintln!(
        "{:>8} | {:>12} {:>10} | {:>12} {:>10} | robot fit",
        "case", "tracker µs", "ppm", "robot µs", "ppm"
    );
    for (label, dir) in cases {
        let (te, ts, _) = clock_error(dir, "tracker");
        let (re, rs, how) = clock_error(dir, "robot");
        eprintln!(
            "{label:>8} | {:>+12.1} {ts:>+10.3} | {:>+12.1} {rs:>+10.3} | {how}",
            te as f64 * 1e-3,
            re as f64 * 1e-3
        );
        for (s, e, k) in [("tracker", te, ts), ("robot", re, rs)] {
            if e.abs() > 1_000_000 || k.abs() > 5.0 {
                failures.push(format!("{label} {s}: {e} ns, {k:.3} ppm"));
            }
        }
    }
    failures
}

#[test]
fn small_case_clocks_meet_1_ms_and_5_ppm_over_seeds() {
    // Seed 8 had a robot skew error of 6 ppm when the robot clock came from the
    // digital-output syncs alone.
    let tmp = tempdir();
    // Generated in parallel: each small case takes a while with the debug binary.
    let cases: Vec<(String, std::path::PathBuf)> = std::thread::scope(|sc| {
        let jobs: Vec<_> = ["1", "8", "11"]
            .iter()
            .map(|s| {
                let dir = tmp.path();
                sc.spawn(move || (format!("small/{s}"), synth_case(dir, s, "small", s, false)))
            })
            .collect();
        jobs.into_iter().map(|j| j.join().unwrap()).collect()
    });
    let failures = table(&cases);
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The table over already generated cases: `ARTHROCUT_CLOCK_CASES=dir1:dir2:… cargo test
/// --release --test clock_seeds -- --ignored --nocapture`.
#[test]
#[ignore = "needs ARTHROCUT_CLOCK_CASES"]
fn clock_error_table_of_given_cases() {
    let dirs = std::env::var("ARTHROCUT_CLOCK_CASES").expect("ARTHROCUT_CLOCK_CASES");
    let cases: Vec<(String, std::path::PathBuf)> = dirs
        .split(':')
        .map(|d| {
            let p = std::path::PathBuf::from(d);
            (p.file_name().unwrap().to_string_lossy().into_owned(), p)
        })
        .collect();
    let failures = table(&cases);
    eprintln!("{failures:#?}");
}
