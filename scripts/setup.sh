#!/usr/bin/env bash
# Installs what epirank needs to build and test, idempotently.
# Today that is the Rust toolchain's own components; later stages add the
# project-local Python venv with libtorch here.
set -euo pipefail
cd "$(dirname "$0")/.."

need() { command -v "$1" >/dev/null 2>&1; }

if ! need cargo; then
  echo "error: cargo not found. Install the Rust toolchain (https://rustup.rs) and re-run." >&2
  exit 1
fi
for component in rustfmt clippy; do
  if ! cargo "${component/rustfmt/fmt}" --version >/dev/null 2>&1; then
    if need rustup; then
      rustup component add "$component"
    else
      echo "error: cargo $component is missing and rustup is not available to add it." >&2
      exit 1
    fi
  fi
done
# Fetch crates once, so that the build and tests below need no network.
cargo fetch --locked >/dev/null 2>&1 || cargo fetch
