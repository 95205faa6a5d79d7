//! `cargo bench --bench build_all`: wall time and CPU use of `build-all` over four `small`
//! synthetic cases with one and with two jobs (the "uses both cores" check).
//! `ARTHROCUT_BENCH_PROFILE=tiny` gives a quick run.

use arthrocut::export::build_all::{BuildAllOptions, build_all};
use arthrocut::synth::{Profile, SynthOptions, generate};
use std::path::PathBuf;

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
        let report = build_all(&cases, &dataset, &options, &|_| {}).expect("build-all");
        let (wall, cpu) = (report.wall_s, report.cpu_s.unwrap_or(f64::NAN));
        assert_eq!(report.built, cases.len(), "every case built");
        println!(
            "build-all --jobs {jobs} over {} {profile:?} cases: {wall:.2} s wall, {cpu:.2} s CPU = {:.2} cores busy",
            cases.len(),
            cpu / wall
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
