//! One module per subcommand.

pub mod bench;
pub mod dataset;
pub mod demo;
pub mod eval;
pub mod experiment;
pub mod extract;
pub mod geometry;
pub mod index;
pub mod model;
pub mod report;
pub mod search;
pub mod synth;
pub mod train;
pub mod zero_shot;
