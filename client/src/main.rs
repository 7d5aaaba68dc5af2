//! `s2m2`: the command-line tool of the S²M² stereo network.
//!
//! Exit status: 0 on success, 1 when a check ran and found a problem
//! (`check-golden` FAIL, `inspect` on a checkpoint that does not validate),
//! 2 on any error (bad arguments, unreadable files, failed inference).

mod cli;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    cli::init_logging(args.verbose);
    match cli::run(args.command) {
        Ok(outcome) => outcome.into(),
        Err(err) => {
            tracing::debug!("{err:?}");
            eprintln!("error: {}", message(&err));
            ExitCode::from(cli::EXIT_ERROR)
        }
    }
}

/// The error and its causes, `: `-separated, leaving out a cause whose text
/// the one before it already includes (most core errors spell out their source).
fn message(err: &anyhow::Error) -> String {
    let mut out = String::new();
    let mut previous = String::new();
    for cause in err.chain() {
        let text = cause.to_string();
        if !previous.is_empty() && previous.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
        previous = text;
    }
    out
}
