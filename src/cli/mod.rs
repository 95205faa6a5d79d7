//! The command-line layer: parses arguments with clap, calls the library, prints results.
//! Errors are printed once, with their whole chain, and give a non-zero exit status.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context as _;
use clap::{Parser, Subcommand};

use crate::ingest::case::CaseManifest;
use crate::synth::{self, Profile, SynthOptions, SynthReport};

/// Seed of the embedded default case that `demo` generates.
pub const DEMO_SEED: u64 = 20_261_214;

/// arthrocut: robotic knee-arthroplasty cases → training datasets.
#[derive(Debug, Parser)]
#[command(name = "arthrocut", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Write a synthetic case folder with ground truth.
    Synth {
        /// Output case folder (must not exist or be empty).
        #[arg(long)]
        out: PathBuf,
        /// Seed of every random choice.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Size preset.
        #[arg(long, value_enum, default_value_t = Profile::Small)]
        profile: Profile,
        /// Write the noise-free variant (no tracking, image or depth noise).
        #[arg(long)]
        noise_free: bool,
        /// Replace the output folder if it exists.
        #[arg(long)]
        force: bool,
    },
    /// Run the pipeline on the embedded default case and summarize it.
    Demo {
        /// Working folder; the case goes to `<DIR>/case`.
        #[arg(long, default_value = "arthrocut-demo")]
        dir: PathBuf,
    },
}

/// Entry point of the `arthrocut` binary.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("arthrocut: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Runs one parsed command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Synth {
            out,
            seed,
            profile,
            noise_free,
            force,
        } => {
            if force && out.exists() {
                std::fs::remove_dir_all(&out)
                    .with_context(|| format!("removing {}", out.display()))?;
            }
            let opts = SynthOptions {
                profile,
                seed,
                noise: !noise_free,
            };
            let start = Instant::now();
            let report = synth::generate(&out, &opts)?;
            print_summary(&report, start.elapsed().as_secs_f64());
            Ok(())
        }
        Command::Demo { dir } => demo(dir),
    }
}

fn demo(dir: PathBuf) -> anyhow::Result<()> {
    let case = dir.join("case");
    if case.exists() {
        std::fs::remove_dir_all(&case)
            .with_context(|| format!("removing the previous demo case {}", case.display()))?;
    }
    println!("arthrocut demo: synthesizing the default case (profile small, seed {DEMO_SEED})");
    let start = Instant::now();
    let report = synth::generate(&case, &SynthOptions::new(Profile::Small, DEMO_SEED))?;
    print_summary(&report, start.elapsed().as_secs_f64());
    let manifest = CaseManifest::read(&case)?;
    println!(
        "case contract: {} validated (case {}, {:?} knee)",
        case.join("case.toml").display(),
        manifest.case_id,
        manifest.knee_side
    );
    println!("\nfiles:");
    for (key, rel) in manifest.files.entries() {
        let path = case.join(rel);
        println!("  {key:<13} {rel:<26} {:>10}", human_bytes(du(&path)));
    }
    println!(
        "  {:<13} {:<26} {:>10}",
        "ground truth",
        "ground_truth/",
        human_bytes(du(&case.join("ground_truth")))
    );
    println!(
        "\nNext stages (align, tokenize, export) arrive with their issues; the case is at {}",
        case.display()
    );
    Ok(())
}

fn print_summary(r: &SynthReport, seconds: f64) {
    println!(
        "wrote case {} ({:?} knee, {:.1} s of surgery) to {} in {seconds:.1} s",
        r.case_id,
        r.knee_side,
        r.duration_s,
        r.case_dir.display()
    );
    println!("  CT: {} DICOM slices + NIfTI; MR: NIfTI", r.ct_slices);
    println!(
        "  tracker: {} frames × 3 tools, {} dropouts",
        r.tracker_frames, r.tracker_dropouts
    );
    println!(
        "  robot: {} controller samples (RTDE CSV + ROS 2 MCAP)",
        r.robot_samples
    );
    println!(
        "  RGB-D: {} frame pairs written, {} dropped",
        r.rgbd_frames, r.rgbd_dropped
    );
    println!(
        "  console: {} events, {} motion commands",
        r.console_events, r.commands
    );
}

fn du(path: &std::path::Path) -> u64 {
    match std::fs::metadata(path) {
        Ok(m) if m.is_file() => m.len(),
        Ok(m) if m.is_dir() => std::fs::read_dir(path)
            .map(|it| it.filter_map(|e| e.ok()).map(|e| du(&e.path())).sum())
            .unwrap_or(0),
        _ => 0,
    }
}

fn human_bytes(b: u64) -> String {
    match b {
        b if b >= 1 << 20 => format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64),
        b if b >= 1 << 10 => format!("{:.1} KiB", b as f64 / 1024.0),
        b => format!("{b} B"),
    }
}
