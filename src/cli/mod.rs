//! The command-line layer: parses arguments with clap and calls the library.

use std::process::ExitCode;

/// Entry point of the `arthrocut` binary.
pub fn main() -> ExitCode {
    ExitCode::SUCCESS
}
