#!/usr/bin/env bash
# The test command: installs what the tests need (idempotent; the first run
# downloads the torch wheel), then runs every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# The test binaries run libtorch too: give them the heap setting that the
# epirank binary applies at start (crates/epirank/src/alloc.rs), unless the
# caller chose their own.
export GLIBC_TUNABLES=${GLIBC_TUNABLES:-glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=2147483647}
cargo test --workspace
