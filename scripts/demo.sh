#!/usr/bin/env bash
# The main job on the bundled demo: installs what is missing, builds dstyle-vk in
# release mode, and runs it. Until the stylisation pipeline lands this shows the
# devices and runs the on-device kernel self-check.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if ! command -v cargo >/dev/null 2>&1; then
  echo "cargo not found: install a Rust toolchain (rustup, Rust >= 1.80)" >&2
  exit 1
fi
cargo build --release -p dstyle-vk
./target/release/dstyle-vk info
./target/release/dstyle-vk selfcheck
