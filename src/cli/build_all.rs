//! `arthrocut build-all` and the progress display of `build`: a bar over cases (or a spinner
//! for one case) on stderr when it is a terminal, a line per case and a stage-time table on
//! stdout, or a JSON summary with `--json`.

use std::io::IsTerminal as _;
use std::path::Path;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::export::build_all::{
    self, BuildAllOptions, BuildAllReport, CaseOutcome, Event, Shard, Status,
};

/// A progress bar of `len` steps (a spinner when `None`) drawn on stderr, or hidden when
/// stderr is not a terminal.
pub(super) fn progress(len: Option<u64>) -> ProgressBar {
    let target = if std::io::stderr().is_terminal() {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    };
    let bar = match len {
        Some(n) => {
            let bar = ProgressBar::with_draw_target(Some(n), target);
            bar.set_style(
                ProgressStyle::with_template("{elapsed:>4} [{bar:30}] {pos}/{len} cases  {msg}")
                    .expect("valid template")
                    .progress_chars("=> "),
            );
            bar
        }
        None => {
            let bar = ProgressBar::with_draw_target(None, target);
            bar.set_style(
                ProgressStyle::with_template("{spinner} {elapsed:>4} {msg}")
                    .expect("valid template"),
            );
            bar
        }
    };
    bar.enable_steady_tick(Duration::from_millis(120));
    bar
}

/// Runs `build-all`.
pub(super) fn build_all_command(
    root_or_list: &Path,
    dataset: &Path,
    jobs: Option<usize>,
    shard: Option<Shard>,
    force: bool,
    json: bool,
    build: crate::export::build::BuildOptions,
) -> anyhow::Result<()> {
    let listed = build_all::list_cases(root_or_list)?;
    let n_listed = listed.len();
    let cases = build_all::select_shard(listed, shard);
    let jobs = jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    if !json {
        outln!(
            "build-all: {} cases{} → {}, {jobs} at a time",
            cases.len(),
            shard.map_or(String::new(), |s| format!(
                " (shard {s} of {n_listed} listed)"
            )),
            dataset.display()
        );
    }
    let bar = progress(Some(cases.len() as u64));
    let on_event = |e: Event<'_>| match e {
        Event::Started(dir) => bar.set_message(format!("started {}", dir.display())),
        Event::Finished(o) => {
            bar.inc(1);
            if !json {
                bar.suspend(|| outln!("{}", case_line(o)));
            }
        }
    };
    let r = build_all::build_all(
        &cases,
        dataset,
        &BuildAllOptions { jobs, force, build },
        &on_event,
    )?;
    bar.finish_and_clear();
    if json {
        outln!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print_summary(&r);
    }
    if r.failed > 0 {
        let first = r
            .cases
            .iter()
            .find(|o| o.status == Status::Failed)
            .expect("a failed case");
        anyhow::bail!(
            "{} of {} cases failed (first: {}: {})",
            r.failed,
            r.cases.len(),
            first.case_dir.display(),
            first.error.as_deref().unwrap_or("?")
        );
    }
    Ok(())
}

fn case_line(o: &CaseOutcome) -> String {
    let id = o.case_id.as_deref().unwrap_or("-");
    match o.status {
        Status::Built => format!(
            "  built    {id:<12} {}  {:.2} s",
            o.case_dir.display(),
            total_s(o)
        ),
        Status::Skipped => format!("  skipped  {id:<12} {}  up to date", o.case_dir.display()),
        Status::Failed => format!(
            "  FAILED   {id:<12} {}: {}",
            o.case_dir.display(),
            o.error.as_deref().unwrap_or("?")
        ),
    }
}

/// Stage name → seconds of one case, in pipeline order (stages the build reports later are
/// appended in name order).
fn stage_times(o: &CaseOutcome) -> Vec<(String, f64)> {
    const ORDER: [&str; 5] = ["inputs_s", "ingest_s", "align_s", "tokenize_s", "export_s"];
    let v = serde_json::to_value(&o.times).unwrap_or_default();
    let Some(map) = v.as_object() else {
        return Vec::new();
    };
    let mut keys: Vec<&String> = map.keys().collect();
    keys.sort_by_key(|k| (ORDER.iter().position(|o| o == k).unwrap_or(ORDER.len()), *k));
    keys.into_iter()
        .filter_map(|k| Some((k.trim_end_matches("_s").to_string(), map[k].as_f64()?)))
        .collect()
}

fn total_s(o: &CaseOutcome) -> f64 {
    stage_times(o).iter().map(|(_, s)| s).sum()
}

fn print_summary(r: &BuildAllReport) {
    let failed: Vec<_> = r
        .cases
        .iter()
        .filter(|o| o.status == Status::Failed)
        .collect();
    if !failed.is_empty() {
        outln!("failed:");
        for o in &failed {
            outln!(
                "  {}: {}",
                o.case_dir.display(),
                o.error.as_deref().unwrap_or("?")
            );
        }
    }
    outln!(
        "built {}, skipped {}, failed {} of {} cases into {}",
        r.built,
        r.skipped,
        r.failed,
        r.cases.len(),
        r.dataset.display()
    );
    let mut rows: Vec<(String, f64, f64)> = Vec::new();
    for o in &r.cases {
        for (name, s) in stage_times(o) {
            match rows.iter_mut().find(|(n, ..)| *n == name) {
                Some(row) => {
                    row.1 += s;
                    row.2 = row.2.max(s);
                }
                None => rows.push((name, s, s)),
            }
        }
    }
    outln!("  {:<10} {:>9} {:>9}", "stage", "sum s", "max s");
    for (name, sum, max) in &rows {
        outln!("  {name:<10} {sum:>9.3} {max:>9.3}");
    }
    match r.cpu_s {
        Some(cpu) => outln!(
            "  wall {:.2} s, CPU {cpu:.2} s (user + sys) = {:.2} cores busy, {} jobs",
            r.wall_s,
            cpu / r.wall_s.max(1e-9),
            r.jobs
        ),
        None => outln!("  wall {:.2} s, {} jobs", r.wall_s, r.jobs),
    }
}
