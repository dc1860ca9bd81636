#!/usr/bin/env bash
# Runs the whole default test suite on the Vulkan device (lavapipe on CI) with the
# Khronos validation layer on. Installs what is missing first (scripts/setup.sh).
# Heavier checks: DSTYLE_HEAVY=1 scripts/test.sh (adds the #[ignore]d tests).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if ! command -v cargo >/dev/null 2>&1; then
  echo "cargo not found: install a Rust toolchain (rustup, Rust >= 1.80)" >&2
  exit 1
fi
extra=()
if [ "${DSTYLE_HEAVY:-0}" = "1" ]; then extra=(-- --include-ignored); fi
# The C API test links the C example against libdstyle.so, which `cargo test` does not
# build (it builds the crate's rlib for the test only).
cargo build -p dstyle-capi
cargo test --workspace --no-fail-fast "${extra[@]}"
