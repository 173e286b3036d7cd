//! `swslam`: thin entry point over the library's command line.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = swslam::Cli::parse();
    match swslam::main_with(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::from(if e.is_input() { 2 } else { 1 })
        }
    }
}
