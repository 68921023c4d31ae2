//! `epirank`: geometry-aware object-instance retrieval (Bhalgat, Henriques,
//! Zisserman, "A Light Touch Approach to Teaching Transformers Multi-view
//! Geometry", CVPR 2023). Each subcommand is a thin wrapper over a library
//! function; see `epirank --help`.

mod cmd;
mod output;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "epirank", version, about = "Geometry-aware object-instance retrieval (Light Touch, CVPR 2023)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Epipolar geometry of a camera pair: fundamental matrix, epipolar guides.
    Geometry(cmd::geometry::GeometryArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Geometry(args) => cmd::geometry::run(args),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
