//! The `arthrocut` command: a thin shell over [`arthrocut::cli`].

use std::process::ExitCode;

fn main() -> ExitCode {
    arthrocut::cli::main()
}
