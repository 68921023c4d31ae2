//! `epirank`: geometry-aware object-instance retrieval (Bhalgat, Henriques,
//! Zisserman, "A Light Touch Approach to Teaching Transformers Multi-view
//! Geometry", CVPR 2023). Each subcommand is a thin wrapper over a library
//! function; see `epirank --help`.

mod alloc;
mod cmd;
mod device;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "epirank",
    version,
    about = "Geometry-aware object-instance retrieval (Light Touch, CVPR 2023)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Epipolar geometry of a camera pair: fundamental matrix, epipolar guides.
    Geometry(cmd::geometry::GeometryArgs),
    /// Build manifests: CO3D-Retrieve from CO3Dv2, Stanford Online Products, image folders.
    Dataset(cmd::dataset::DatasetArgs),
    /// Evaluate a descriptor store or a ranking file: R@1/10/50 and mAP.
    Eval(cmd::eval::EvalArgs),
    /// The end-to-end demo: synth → frozen features → global head → RRT without/with the Epipolar Loss.
    Demo(cmd::demo::DemoArgs),
    /// Train one stage (global head or RRT) in a resumable run folder, then evaluate it.
    Train(cmd::train::TrainArgs),
    /// Train and evaluate the rows of the paper's Table 1.
    Experiment(cmd::experiment::ExperimentArgs),
    /// Extract global (and local) descriptors of a manifest's images into a store.
    Extract(cmd::extract::ExtractArgs),
    /// Index a collection (an image folder or a manifest) for search: global descriptors and local tokens.
    Index(cmd::index::IndexArgs),
    /// Search an index: global top-K, reranked by the RRT; results as JSONL.
    Search(cmd::search::SearchArgs),
    /// The HTML report of an experiment folder: table, PR curves, R@1 by Overlap Score, learning curves.
    Report(cmd::report::ReportArgs),
    /// Model inspection: run the RRT on given tokens (parity checks).
    Model(cmd::model::ModelArgs),
    /// Benchmarks of the hot paths (compare with the PyTorch references in benches/).
    Bench(cmd::bench::BenchArgs),
    /// Synthetic multi-view object benchmark in the CO3Dv2 layout: generate, check, contact sheet.
    Synth(cmd::synth::SynthArgs),
}

fn main() {
    alloc::tune();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Geometry(args) => cmd::geometry::run(args),
        Command::Dataset(args) => cmd::dataset::run(args),
        Command::Eval(args) => cmd::eval::run(args),
        Command::Demo(args) => cmd::demo::run(args),
        Command::Experiment(args) => cmd::experiment::run(args),
        Command::Train(args) => cmd::train::run(args),
        Command::Extract(args) => cmd::extract::run(args),
        Command::Model(args) => cmd::model::run(args),
        Command::Index(args) => cmd::index::run(args),
        Command::Report(args) => cmd::report::run(args),
        Command::Search(args) => cmd::search::run(args),
        Command::Synth(args) => cmd::synth::run(args),
        Command::Bench(args) => cmd::bench::run(args),
    };
    if let Err(e) = result {
        eprintln!("error: {}", chain_text(&e));
        std::process::exit(1);
    }
}

/// An error and its causes, `outer: inner: …`, leaving out a cause whose
/// text an outer message already quotes (typed errors that print their
/// source, e.g. `path: {source}`, would otherwise say it twice).
fn chain_text(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !text.contains(&c) {
            text.push_str(": ");
            text.push_str(&c);
        }
    }
    text
}

#[cfg(test)]
mod tests {
    use super::chain_text;

    /// Like the crates' typed errors: prints its source and names it.
    #[derive(Debug)]
    struct Quoting {
        path: String,
        source: std::io::Error,
    }

    impl std::fmt::Display for Quoting {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "{}: {}", self.path, self.source)
        }
    }

    impl std::error::Error for Quoting {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            Some(&self.source)
        }
    }

    #[test]
    fn a_quoted_cause_is_said_once_and_others_are_kept() {
        let io = || std::io::Error::new(std::io::ErrorKind::NotFound, "No such file");
        let e = anyhow::Error::new(Quoting {
            path: "a.jsonl".into(),
            source: io(),
        })
        .context("loading the manifest");
        assert_eq!(
            chain_text(&e),
            "loading the manifest: a.jsonl: No such file"
        );
        let e = anyhow::Error::new(io()).context("reading b.json");
        assert_eq!(chain_text(&e), "reading b.json: No such file");
    }
}
