//! The `nursebot` binary: parses the command line and hands each subcommand to [`nursebot_server::cli`].

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args = nursebot_server::cli::Cli::parse();
    match nursebot_server::cli::run(args) {
        Ok(code) => code,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::from(nursebot_server::cli::EXIT_USAGE)
        }
    }
}
