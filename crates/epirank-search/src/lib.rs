//! Using epirank on a collection (issue #12): index folders of global
//! descriptors and the local tokens reranking needs ([`index`]), and exact
//! search with the RRT rescoring each query's global top-K ([`search`]), and
//! the self-contained HTML report of what it found and why ([`report`]).
//!
//! ```text
//! epirank index --images DIR --model models/rrt-fused-synth1000.safetensors --out INDEX
//! epirank search --index INDEX --query photo.jpg --rerank models/rrt-fused-synth1000.safetensors --out results.jsonl
//! ```

pub mod ann;
pub mod bench;
pub mod index;
pub mod report;
pub mod run_report;
pub mod search;

pub use index::{build_index, Index, IndexConfig, IndexInfo, IndexReport, Source};
pub use report::{index_and_report, write_report, ReportQuery, ReportSpec};
pub use run_report::write_run_report;
pub use search::{embed_queries, search, Hit, Query, Reranker, SearchOptions};
