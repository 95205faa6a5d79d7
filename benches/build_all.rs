//! `cargo bench --bench build_all`: wall time and CPU use of `build-all` over four `small`
//! synthetic cases with one and with two jobs (the "uses both cores" check).
//! `ARTHROCUT_BENCH_PROFILE=tiny` gives a quick run.

use std::path::PathBuf;
use std::time::Instant;

use arthrocut::export::build_all::{BuildAllOptions, build_all};
use arthrocut::synth::{Profile, SynthOptions, generate};

/// CPU seconds this process has used (user + system), from `/proc/self/stat`.
fn cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat
        .rsplit_once(')')
        .map_or(Vec::new(), |(_, r)| r.split_whitespace().collect());
    // utime and stime are fields 14 and 15 of stat(5), i.e. 11 and 12 after the name.
    let ticks: f64 = [11, 12]
        .iter()
        .filter_map(|&i| fields.get(i)?.parse::<f64>().ok())
        .sum();
    ticks / 100.0 // USER_HZ
}

fn main() {
    let profile = match std::env::var("ARTHROCUT_BENCH_PROFILE").as_deref() {
        Ok("tiny") => Profile::Tiny,
        _ => Profile::Small,
    };
    let dir =
        std::env::temp_dir().join(format!("arthrocut-bench-build-all-{}", std::process::id()));
    let cases: Vec<PathBuf> = (21..25)
        .map(|seed| {
            let out = dir.join(format!("cases/case-{seed}"));
            std::fs::create_dir_all(out.parent().expect("parent")).expect("cases folder");
            generate(&out, &SynthOptions::new(profile, seed)).expect("synth");
            out
        })
        .collect();
    for jobs in [1, 2] {
        let dataset = dir.join(format!("ds-{jobs}"));
        let options = BuildAllOptions {
            jobs,
            force: false,
            build: Default::default(),
        };
        let (wall, cpu) = (Instant::now(), cpu_s());
        let report = build_all(&cases, &dataset, &options, &|_| {}).expect("build-all");
        let (wall, cpu) = (wall.elapsed().as_secs_f64(), cpu_s() - cpu);
        assert_eq!(report.built, cases.len(), "every case built");
        println!(
            "build-all --jobs {jobs} over {} {profile:?} cases: {wall:.2} s wall, {cpu:.2} s CPU = {:.2} cores busy",
            cases.len(),
            cpu / wall
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
