//! `aerograsp check-config [FILE]`: loads a config file the way `run` does and prints every
//! problem as `FILE:LINE: FIELD: message`, or `ok`.

use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Clone, clap::Args)]
pub struct CheckConfigArgs {
    /// The file to check (default: ./config.toml, then /etc/aerograsp/config.toml).
    pub file: Option<PathBuf>,
}

pub fn run(args: CheckConfigArgs) -> ExitCode {
    let result =
        super::find(args.file.as_deref()).and_then(|path| super::load(&path).map(|_| path));
    match result {
        Ok(path) => {
            println!("{}: ok", path.display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprint!("{}", e.report());
            ExitCode::FAILURE
        }
    }
}
