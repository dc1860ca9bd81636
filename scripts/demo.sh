#!/usr/bin/env bash
# The main job on the bundled demo: installs what is missing, builds dstyle-vk in
# release mode, and stylises the bundled procedural scene after the bundled procedural
# style image with `dstyle-vk run --demo` (the whole DiffStyle3D optimisation, one
# recorded command buffer replayed per iteration).
#
# Without Stable Diffusion 1.5 weights on this machine (the Hugging Face cache, or
# DSTYLE_MODEL=path), the run uses a small RANDOMLY INITIALISED model of the SD1.5
# layout: the result shows the machinery (loss, gradients, geometry guidance, outputs),
# not artistic quality. Outputs land in demo-out/ (stylised PLY, before/after renders,
# contact sheet, loss curve, run.json); DEMO_ITERS overrides the iteration count,
# DEMO_SELFCHECK=quick|full|off the self-check before the run (default quick).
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
# Small shapes by default: the SD1.5-sized self-check of every tier takes about 11 minutes
# on a 2-core CPU device (lavapipe), against about a minute for these.
# DEMO_SELFCHECK=full runs the full-size one, DEMO_SELFCHECK=off none.
case "${DEMO_SELFCHECK:-quick}" in
  full) $bin selfcheck ;;
  off) ;;
  *) $bin selfcheck --quick ;;
esac
model=()
if [ -n "${DSTYLE_MODEL:-}" ]; then model=(--model "$DSTYLE_MODEL"); fi
$bin run --demo "${model[@]}" --iters "${DEMO_ITERS:-40}" --out "$out/run"
$bin eval --scene "$out/run/point_cloud.ply" --cameras "$out/run/cameras.json" --out "$out/run/eval.json" || true
echo "demo outputs in $out/run/ (before | after: $out/run/contact_sheet.png, loss: $out/run/loss.png)"
