//! `aerograsp bench link` (link author fills this).

#[derive(Debug, Clone, clap::Args)]
pub struct BenchLinkArgs {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: BenchLinkArgs) -> std::process::ExitCode {
    let _ = args;
    std::process::ExitCode::FAILURE
}
