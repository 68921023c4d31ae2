//! Errors of the retrieval-metric functions.

/// Everything a caller can get wrong when asking for retrieval metrics.
///
/// Each message says what was wrong and, where useful, what to do.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RetrievalError {
    /// The descriptor dimension `D` was 0.
    #[error("descriptor dimension must be at least 1 (got dim = 0)")]
    ZeroDim,
    /// A row-major `N×D` buffer whose length is not a multiple of `D`.
    #[error("{what}: buffer has {len} values, which is not a multiple of dim = {dim}")]
    RaggedDescriptors {
        /// Which buffer (e.g. "descriptors", "gallery descriptors").
        what: &'static str,
        /// Number of `f32` values in the buffer.
        len: usize,
        /// The descriptor dimension given.
        dim: usize,
    },
    /// Two inputs that must describe the same items have different lengths.
    #[error("{what}: expected {expected} entries (one per item), got {got}")]
    LengthMismatch {
        /// Which input (e.g. "labels", "categories", "overlap scores").
        what: &'static str,
        /// The length implied by the other inputs.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// A descriptor holds NaN or ±inf, or its squared norm overflows `f32`.
    #[error("{what}: descriptor {index} has a non-finite value or norm; check the model output")]
    NonFiniteDescriptor {
        /// Which buffer.
        what: &'static str,
        /// Row index of the offending descriptor.
        index: usize,
    },
    /// A score (similarity, rerank score, overlap score) is NaN or ±inf.
    #[error("{what}: value {index} is not finite (NaN or inf)")]
    NonFiniteScore {
        /// Which input.
        what: &'static str,
        /// Index of the offending value.
        index: usize,
    },
    /// A cut-off `K = 0` was requested; `R@K` needs `K ≥ 1`.
    #[error("R@K cut-offs must be at least 1 (got K = 0)")]
    ZeroK,
    /// A ranking lists a gallery index that does not exist.
    #[error("ranking of query {query} lists gallery index {index}, but the gallery has only {gallery_size} items")]
    IndexOutOfRange {
        /// The query whose ranking is wrong.
        query: usize,
        /// The offending gallery index.
        index: u32,
        /// Number of gallery items.
        gallery_size: usize,
    },
    /// A ranking lists the same gallery index twice.
    #[error("ranking of query {query} lists gallery index {index} more than once")]
    DuplicateIndex {
        /// The query whose ranking is wrong.
        query: usize,
        /// The repeated gallery index.
        index: u32,
    },
    /// A reranked list names an item that is not in the global ranking.
    #[error("reranked item {index} does not appear in the global ranking")]
    RerankedNotInGlobal {
        /// The offending gallery index.
        index: u32,
    },
    /// A reranked list names the same item twice.
    #[error("reranked list contains gallery index {index} more than once")]
    DuplicateReranked {
        /// The repeated gallery index.
        index: u32,
    },
    /// No query has a positive in its gallery, so no metric is defined.
    #[error("no query has a positive in its gallery ({n_excluded} queries excluded); check that instance labels repeat")]
    NoEvaluableQueries {
        /// Number of queries that were excluded (all of them).
        n_excluded: usize,
    },
    /// Bin edges must be finite, strictly increasing, and at least two.
    #[error(
        "overlap bin edges must be at least two finite, strictly increasing values (got {got:?})"
    )]
    BadBinEdges {
        /// The edges given.
        got: Vec<f64>,
    },
    /// More items than a `u32` gallery index can address.
    #[error("{n} items exceed the u32 gallery-index range; split the gallery")]
    TooManyItems {
        /// Number of items given.
        n: usize,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, RetrievalError>;
