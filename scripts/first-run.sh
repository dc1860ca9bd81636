#!/usr/bin/env bash
# First run vs second run on a CPU Vulkan driver (lavapipe), in one run of this script:
# each measurement starts from empty caches (Mesa's shader cache and dstyle-vk's
# pipeline cache both point into a fresh folder), runs once cold, then once more warm.
#
#   demo      `dstyle-vk run --demo` (the bundled random model, 128², DEMO_ITERS iterations)
#   probe-mv  the multi-view probe of the tiny random fixture model (tests/fixtures/sd),
#             64², 4 views
#
# Usage: scripts/first-run.sh            (after `cargo build --release -p dstyle-vk`)
#   COMPARE=1   also runs each first run with DSTYLE_WARMUP=off (the engine's kernel
#               warm-up at graph build, on by default on CPU devices), for a comparison
#   WARMUP=off  runs the first and second runs with the warm-up off (COMPARE then runs it on)
#   DEMO_ITERS  iterations of the demo run (default 40, the demo's own)
#   KEEP=1      keeps the work folder (logs, outputs)
# Each log has DSTYLE_TRACE_PIPELINES=1 lines: with the warm-up, per kernel its compile time.
set -uo pipefail
cd "$(dirname "$0")/.."
bin=${BIN:-./target/release/dstyle-vk}
[ -x "$bin" ] || { echo "build first: cargo build --release -p dstyle-vk" >&2; exit 2; }
work=$(mktemp -d "${TMPDIR:-/tmp}/dstyle-first-run.XXXXXX")
[ "${KEEP:-0}" = 1 ] || trap 'rm -rf "$work"' EXIT
echo "work folder: $work; device: $("$bin" info 2>/dev/null | grep -m1 -i 'llvmpipe\|device' || true)"
echo "cores: $(nproc); load: $(cut -d' ' -f1-3 /proc/loadavg)"

# timed NAME CACHE [ENV=V...] -- CMD...: runs CMD with caches under $work/CACHE.
timed() {
  local name=$1 cache=$2; shift 2
  local envs=()
  while [ "$1" != "--" ]; do envs+=("$1"); shift; done
  shift
  mkdir -p "$work/$cache/mesa"
  local t0 t1 rc
  t0=$(date +%s%N)
  env MESA_SHADER_CACHE_DIR="$work/$cache/mesa" XDG_CACHE_HOME="$work/$cache" DSTYLE_TRACE_PIPELINES=1 "${envs[@]}" "$@" \
    >"$work/$name.log" 2>&1
  rc=$?
  t1=$(date +%s%N)
  local s
  s=$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.1f", (b - a) / 1e9 }')
  printf '%-34s %8s s  (exit %d)\n' "$name" "$s" "$rc"
  eval "T_${name//[-.]/_}=$s"
}

ratio() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1fx", a / b }'; }

iters=${DEMO_ITERS:-40}
warm=${WARMUP:-on}
other=off
[ "$warm" = off ] && other=on
export DSTYLE_WARMUP=$warm
echo "DSTYLE_WARMUP=$warm (COMPARE runs $other)"
demo=(run --demo --iters "$iters")
timed demo.first demo -- "$bin" "${demo[@]}" --out "$work/demo1"
timed demo.second demo -- "$bin" "${demo[@]}" --out "$work/demo2"
if [ "${COMPARE:-0}" = 1 ]; then
  timed demo.first.warmup-$other demo-other DSTYLE_WARMUP=$other -- "$bin" "${demo[@]}" --out "$work/demo3"
fi

style="$work/demo1/contact_sheet.png"
[ -f "$style" ] || { echo "no $style (see $work/demo.first.log)" >&2; KEEP=1; exit 1; }
"$bin" demo-scene --out "$work/scene" --gaussians 6000 --cameras 8 --size 64x64 >/dev/null
probe=(probe --model tests/fixtures/sd --scene "$work/scene" --views 0,1,2,3 --size 64 --style "$style")
timed probe-mv.first probe -- "$bin" "${probe[@]}" --out "$work/p1.safetensors"
timed probe-mv.second probe -- "$bin" "${probe[@]}" --out "$work/p2.safetensors"
if [ "${COMPARE:-0}" = 1 ]; then
  timed probe-mv.first.warmup-$other probe-other DSTYLE_WARMUP=$other -- "$bin" "${probe[@]}" --out "$work/p3.safetensors"
fi

echo
echo "first / second: demo $(ratio "$T_demo_first" "$T_demo_second"), probe-mv $(ratio "$T_probe_mv_first" "$T_probe_mv_second")"
for f in "$work"/*.first*.log; do
  n=$(grep -c '^dstyle-vk warm-up .* compiled in' "$f" || true)
  echo "$(basename "$f" .log): $n kernels warmed; slowest:"
  grep '^dstyle-vk warm-up .* compiled in' "$f" | sed 's/.* \(nn\|core\|method\|render\|optim\|engine\)/\1/' |
    awk '{ for (i = 1; i <= NF; i++) if ($i == "in") { print $(i + 1), $0; break } }' | sort -rn | head -5 | cut -d' ' -f2- | sed 's/^/    /'
done
