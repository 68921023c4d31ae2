//! Models on libtorch (in progress).
