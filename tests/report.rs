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

/// (action_index, window_first_step, anchor_step) of every sample of case `id`.
fn sample_windows(ds: &Path, id: &str) -> Vec<(usize, usize, usize)> {
    use arrow_array::{Array, Int32Array, Int64Array};
    let f = std::fs::File::open(ds.join(format!("shards/samples/{id}.parquet"))).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap();
    let mut out = Vec::new();
    for b in reader {
        let b = b.unwrap();
        let col = |n: &str| b.column_by_name(n).unwrap().clone();
        let a = col("action_index");
        let a = a.as_any().downcast_ref::<Int32Array>().unwrap();
        let w0 = col("window_first_step");
        let w0 = w0.as_any().downcast_ref::<Int64Array>().unwrap();
        let w1 = col("anchor_step");
        let w1 = w1.as_any().downcast_ref::<Int64Array>().unwrap();
        for i in 0..a.len() {
            out.push((
                a.value(i) as usize,
                w0.value(i) as usize,
                w1.value(i) as usize,
            ));
        }
    }
    out
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_long_occlusion_during_a_cut_is_flagged_on_exactly_its_steps_and_shown_in_the_report() {
    let dir = tempdir();
    let case = dir.path().join("case");
    let ds = dir.path().join("ds");
    synth_tiny(&case, &["--bad-occlusion"]);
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
    // The real sample windows: built again with --exclude-failing and only the tracking
    // rules active, exactly the samples whose window touches the occluded steps are dropped,
    // and the manifest says why (rule, scope, measured value, threshold, windows).
    let windows = sample_windows(&ds, id);
    let by_hand: Vec<(usize, usize, usize)> = windows
        .iter()
        .copied()
        .filter(|w| occluded.iter().any(|k| (w.1..=w.2).contains(k)))
        .collect();
    assert!(!by_hand.is_empty() && by_hand.len() < windows.len());
    let only_tracking = dir.path().join("curation.toml");
    std::fs::write(
        &only_tracking,
        "max_oor_tokens_per_step = 1000000\nmax_oor_per_case = 1000000\n",
    )
    .unwrap();
    let ds2 = dir.path().join("ds-curated");
    let r = arthrocut(&[
        "build",
        case.to_str().unwrap(),
        "--out",
        ds2.to_str().unwrap(),
        "--exclude-failing",
        "--curation",
        only_tracking.to_str().unwrap(),
    ]);
    assert!(r.ok, "build --exclude-failing: {}", r.stderr);
    let m2 = json(&ds2.join("manifest.json"));
    let ex = m2["exclusions"].as_array().unwrap();
    let gap: Vec<&serde_json::Value> = ex
        .iter()
        .filter(|e| {
            e["rule"] == "cut_tracking_gap" && e["scope"] == serde_json::to_value(expected).unwrap()
        })
        .collect();
    assert_eq!(gap.len(), 1, "{ex:#?}");
    let dropped: Vec<(usize, usize, usize)> = gap[0]["actions"]
        .as_array()
        .unwrap()
        .iter()
        .zip(gap[0]["windows"].as_array().unwrap())
        .map(|(a, w)| {
            (
                a.as_u64().unwrap() as usize,
                w[0].as_u64().unwrap() as usize,
                w[1].as_u64().unwrap() as usize,
            )
        })
        .collect();
    assert_eq!(dropped, by_hand, "exactly the windows over the occlusion");
    assert_eq!(gap[0]["measured"].as_f64().unwrap(), f.measured);
    assert_eq!(gap[0]["threshold"].as_f64().unwrap(), 200.0);
    // Every other drop is explained by another flag of the curated build, and nothing else
    // is dropped (this seed also has a real 425 ms saw-marker gap in a later cut).
    let record2 = json(&ds2.join(format!("cases/{id}.json")));
    let flags2: Vec<Flag> = serde_json::from_value(record2["curation"]["flags"].clone()).unwrap();
    let touched: Vec<(usize, usize, usize)> = windows
        .iter()
        .copied()
        .filter(|w| flags2.iter().any(|f| f.scope.intersects(w.1, w.2)))
        .collect();
    let kept = sample_windows(&ds2, id);
    let kept_actions: Vec<usize> = kept.iter().map(|w| w.0).collect();
    let expected_kept: Vec<usize> = windows
        .iter()
        .filter(|w| !touched.contains(w))
        .map(|w| w.0)
        .collect();
    assert_eq!(kept_actions, expected_kept, "nothing else dropped");
    assert!(by_hand.iter().all(|w| touched.contains(w)));
    assert_eq!(
        m2["case_info"][id]["samples_excluded"].as_u64().unwrap() as usize,
        touched.len()
    );
    let (excluded, windows) = (by_hand, windows);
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
