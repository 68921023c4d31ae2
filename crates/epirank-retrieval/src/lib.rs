//! Retrieval metrics for epirank (in progress).
