//! `swslam`: thin entry point; see `swslam::cli`.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = swslam::cli::Cli::parse();
    match swslam::cli::main_with(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::from(if e.is_input() { 2 } else { 1 })
        }
    }
}
