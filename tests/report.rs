//! Issue 8: the QA report and curation. A tiny synthetic case with a deliberately bad
//! stretch (`--bad-occlusion`: the femur marker occluded for 1.5 s from 30 % into the first
//! femoral cut) is built; the curation flag's step range must equal the ground-truth
//! occlusion ∩ that CUT on the grid, and the report must show it. The report is opened in
//! headless Chromium: no console errors, and every expected element is in the DOM
//! (screenshot in `target/tmp/report/`). Without Chromium the browser part is skipped
//! loudly, or fails when `ARTHROCUT_REQUIRE_CHROMIUM=1` (CI).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use arthrocut::export::curation::{Flag, Scope};
use common::*;

fn chromium() -> Option<PathBuf> {
    let found = ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .find_map(|name| {
            std::env::var_os("PATH").and_then(|paths| {
                std::env::split_paths(&paths)
                    .map(|d| d.join(name))
                    .find(|p| p.is_file())
            })
        });
    if found.is_none() {
        if std::env::var("ARTHROCUT_REQUIRE_CHROMIUM").as_deref() == Ok("1") {
            panic!(
                "ARTHROCUT_REQUIRE_CHROMIUM=1 but no chromium on PATH (apt-get install -y chromium)"
            );
        }
        eprintln!(
            "\n########## SKIPPED: headless Chromium not found (apt-get install -y chromium); \
             the report was NOT checked in a browser ##########\n"
        );
    }
    found
}

/// Runs headless Chromium on `page` with `extra` arguments: (stdout, stderr).
fn run_chromium(bin: &Path, page: &Path, extra: &[&str]) -> (String, String) {
    let profile = tempdir();
    let out = Command::new(bin)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--enable-logging=stderr",
            "--v=0",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .args(extra)
        .arg(format!("file://{}", page.display()))
        .output()
        .expect("chromium runs");
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Console messages Chromium logged for the page (`CONSOLE(...)` lines; `Uncaught`).
fn console_errors(stderr: &str) -> Vec<&str> {
    stderr
        .lines()
        .filter(|l| l.contains("CONSOLE") || l.contains("Uncaught") || l.contains("Refused to"))
        .collect()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_long_occlusion_during_a_cut_is_flagged_on_exactly_its_steps_and_shown_in_the_report() {
    let dir = tempdir();
    let case = dir.path().join("case");
    let ds = dir.path().join("ds");
    let r = arthrocut(&[
        "synth",
        "--out",
        case.to_str().unwrap(),
        "--profile",
        "tiny",
        "--seed",
        &FIXTURE_SEED.to_string(),
        "--bad-occlusion",
    ]);
    assert!(r.ok, "synth: {}", r.stderr);
    let r = arthrocut(&[
        "build",
        case.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(r.ok, "build: {}", r.stderr);
    assert!(
        r.stdout.contains("QA flag cut_tracking_gap"),
        "{}",
        r.stdout
    );

    // Ground truth → grid steps.
    let bad = json(&case.join("ground_truth/bad_occlusion.json"));
    let manifest = json(&ds.join("manifest.json"));
    let (id, rel) = manifest["cases"]
        .as_object()
        .unwrap()
        .iter()
        .next()
        .unwrap();
    let record = json(&ds.join(rel.as_str().unwrap()));
    let start = record["grid"]["start_ns"].as_i64().unwrap();
    let step = record["grid"]["step_ns"].as_i64().unwrap();
    let len = record["grid"]["len"].as_u64().unwrap() as usize;
    let t = |k: usize| start + k as i64 * step;
    let seen = [
        bad["last_seen_ref_ns"].as_i64().unwrap(),
        bad["seen_again_ref_ns"].as_i64().unwrap(),
    ];
    // The pipeline's clocks are estimates: the test is exact only if no grid step lies
    // within 2 ms of the occlusion's edges (true for this seed; checked, not assumed).
    for k in 0..len {
        for s in seen {
            assert!(
                (t(k) - s).abs() > 2_000_000,
                "step {k} is within 2 ms of an occlusion edge: choose another seed"
            );
        }
    }
    // A command lands on the nearest step (ties to the later one): the CUT spans from its
    // command's step to the step before the next command (the retract).
    let on_grid = |t_ns: i64| ((t_ns - start + step / 2).div_euclid(step)) as usize;
    let cut = [
        bad["cut_ref_ns"][0].as_i64().unwrap(),
        bad["cut_ref_ns"][1].as_i64().unwrap(),
    ];
    let (cut_first, cut_last) = (on_grid(cut[0]), on_grid(cut[1]) - 1);
    let occluded: Vec<usize> = (0..len)
        .filter(|&k| t(k) > seen[0] && t(k) < seen[1])
        .filter(|&k| (cut_first..=cut_last).contains(&k))
        .collect();
    let expected = Scope::Steps {
        first: occluded[0],
        last: *occluded.last().unwrap(),
    };
    assert_eq!(
        occluded.len(),
        occluded.last().unwrap() - occluded[0] + 1,
        "contiguous"
    );

    let flags: Vec<Flag> = serde_json::from_value(record["curation"]["flags"].clone()).unwrap();
    let femur = bad["dropout"]["tool"].as_str().unwrap();
    let hits: Vec<&Flag> = flags
        .iter()
        .filter(|f| f.rule == "cut_tracking_gap" && f.scope.intersects(occluded[0], cut_last))
        .collect();
    assert_eq!(hits.len(), 1, "{flags:#?}");
    let f = hits[0];
    assert_eq!(f.scope, expected, "flag {f:?} vs truth {expected:?}");
    assert!(f.subject.contains(femur), "{f:?}");
    assert_eq!(f.measured, occluded.len() as f64 * step as f64 * 1e-6);
    assert!(
        !flags.iter().any(|f| f.scope == Scope::Case),
        "no case-wide flag expected: {flags:#?}"
    );
    // Windows of 40 steps with stride 20: exactly those intersecting the range fail.
    let windows: Vec<(usize, usize)> = (0..len.saturating_sub(39))
        .step_by(20)
        .map(|a| (a, a + 39))
        .collect();
    let excluded: Vec<&(usize, usize)> = windows
        .iter()
        .filter(|w| {
            arthrocut::export::curation::window_flag(std::slice::from_ref(f), w.0, w.1).is_some()
        })
        .collect();
    let by_hand: Vec<&(usize, usize)> = windows
        .iter()
        .filter(|w| occluded.iter().any(|k| (w.0..=w.1).contains(k)))
        .collect();
    assert_eq!(excluded, by_hand);
    eprintln!(
        "bad stretch: truth frames {}..{} → steps {:?} ({} ms), {} of {} windows excluded; all flags: {}",
        bad["dropout"]["first_frame"],
        bad["dropout"]["last_frame"],
        expected,
        f.measured,
        excluded.len(),
        windows.len(),
        flags.len()
    );

    // The report.
    let html_path = ds.join("report.html");
    let r = arthrocut(&["report", ds.to_str().unwrap(), "--case", id]);
    assert!(r.ok, "report: {}", r.stderr);
    let html = std::fs::read_to_string(&html_path).unwrap();
    let Scope::Steps { first, last } = expected else {
        unreachable!()
    };
    assert!(html.contains(&format!("steps {first}–{last}")), "flag row");
    assert!(
        !html.contains("src=\"http") && !html.contains("href=\"http"),
        "the report fetches nothing"
    );
    assert!(!html.contains("plot failed"), "a plot failed to draw");
    let ids = [
        format!("timeline-{id}"),
        format!("clock-{id}"),
        format!("latency-{id}"),
        format!("tracker-{id}"),
        format!("blade-{id}-0"),
        format!("pit-{id}"),
        format!("tokens-{id}"),
        format!("actions-{id}"),
        "cases-table".into(),
        "splits-table".into(),
        "exclusions-table".into(),
    ];
    for i in &ids {
        assert!(
            html.contains(&format!("id=\"{i}\"")),
            "{i} missing in the HTML"
        );
    }
    assert!(
        html.contains("<text"),
        "plot text labels are rendered as SVG text"
    );
    assert!(
        html.contains("data:image/png;base64,"),
        "PIT thumbnails inline"
    );

    let Some(bin) = chromium() else { return };
    // The detector itself: a page with a script error must be caught.
    let broken = dir.path().join("broken.html");
    std::fs::write(
        &broken,
        "<!DOCTYPE html><html><body><script>noSuchFunction();</script></body></html>",
    )
    .unwrap();
    let (_, err) = run_chromium(&bin, &broken, &["--dump-dom"]);
    assert!(
        !console_errors(&err).is_empty(),
        "Chromium's console log is not visible: {err}"
    );

    let (dom, err) = run_chromium(&bin, &html_path, &["--dump-dom"]);
    let errors = console_errors(&err);
    assert!(errors.is_empty(), "console errors: {errors:#?}");
    for i in &ids {
        assert!(
            dom.contains(&format!("id=\"{i}\"")),
            "{i} missing in the DOM"
        );
    }
    assert!(
        dom.contains("cut_tracking_gap"),
        "exclusions table lists the flag"
    );
    let shots = Path::new(env!("CARGO_TARGET_TMPDIR")).join("report");
    std::fs::create_dir_all(&shots).unwrap();
    let shot = shots.join("bad_occlusion.png");
    let _ = std::fs::remove_file(&shot);
    let (_, err) = run_chromium(
        &bin,
        &html_path,
        &[
            &format!("--screenshot={}", shot.display()),
            "--window-size=1200,2400",
            "--hide-scrollbars",
        ],
    );
    assert!(console_errors(&err).is_empty(), "{err}");
    let png = std::fs::read(&shot).unwrap_or_default();
    assert!(png.starts_with(b"\x89PNG"), "no screenshot: {err}");
    eprintln!("screenshot: {}", shot.display());
}
