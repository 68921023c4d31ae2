//! Datasets for epirank (in progress).
