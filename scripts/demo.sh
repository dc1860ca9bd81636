#!/usr/bin/env bash
# The main job on the bundled demo: installs what is missing, builds dstyle-vk in
# release mode, and runs what the pipeline has so far: the device report, the kernel
# self-check, the procedural demo scene rendered from its ring of cameras, and the
# single-view Attention-Aware Loss probe on two of those renders.
#
# The probe uses the small random-weight model of the SD1.5 layout from
# tests/fixtures/sd: the numbers show the machinery (loss, gradient, timings), not
# artistic quality. Point `dstyle-vk probe --model` at real SD1.5 weights for that.
# Outputs land in demo-out/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if ! command -v cargo >/dev/null 2>&1; then
  echo "cargo not found: install a Rust toolchain (rustup, Rust >= 1.80)" >&2
  exit 1
fi
cargo build --release -p dstyle-vk
bin=./target/release/dstyle-vk
out=demo-out
$bin info
$bin selfcheck
$bin demo-scene --out "$out/scene"
$bin render --scene "$out/scene" --out "$out/render"
echo "note: the probe below runs a small RANDOM-WEIGHT model of the SD1.5 layout; it shows the machinery, not artistic quality"
$bin probe --model tests/fixtures/sd --image "$out/render/view_000.png" --content "$out/render/view_006.png" \
  --style "$out/render/contact_sheet.png" --size 128 --out "$out/probe.safetensors"
echo "demo outputs in $out/ (contact sheet: $out/render/contact_sheet.png)"
