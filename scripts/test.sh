#!/usr/bin/env bash
# Runs the whole default test suite on the Vulkan device (lavapipe on CI) with the
# Khronos validation layer on. Installs what is missing first (scripts/setup.sh).
# Heavier checks: DSTYLE_HEAVY=1 scripts/test.sh (adds the #[ignore]d tests).
#
# Test binaries run DSTYLE_TEST_JOBS at a time (default: the CPU count, at most 4), each
# on its own, the way `cargo test` would run it (from its package's folder). Why not
# `cargo test` alone: it runs one binary after the other, and a binary's time on lavapipe
# is mostly the driver JIT-compiling pipelines at first dispatch on the queue's one worker
# thread, so one core compiles while the others idle. Within a binary the tests share one
# engine (and its pipelines), so the binaries, not the tests, are what runs side by side.
# Each binary's output is printed whole when it ends, then a summary with its time.
# DSTYLE_TEST_JOBS=1 gives the sequential order; extra arguments go to every binary
# (e.g. `scripts/test.sh gemm` runs the tests whose names contain "gemm").
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if ! command -v cargo >/dev/null 2>&1; then
  echo "cargo not found: install a Rust toolchain (rustup, Rust >= 1.80)" >&2
  exit 1
fi
args=("$@")
# The suite only ever runs cold on CI: the small test models' attention takes the rolled
# kernels (a tenth of the JIT; the unrolled ones are tested at SD1.5's head dims 40/80 by
# tests/tests/attention*.rs either way). See DSTYLE_ATTN_ROLLED in the README.
export DSTYLE_ATTN_ROLLED=${DSTYLE_ATTN_ROLLED:-small}
# The kernel warm-up (on by default on CPU devices) spreads a cold graph's compiles over
# the cores; here the binaries already run DSTYLE_TEST_JOBS at a time on them, so it stays
# off (tests/tests/engine.rs tests it). See DSTYLE_WARMUP in the README.
export DSTYLE_WARMUP=${DSTYLE_WARMUP:-off}
if [ "${DSTYLE_HEAVY:-0}" = "1" ]; then args+=(--include-ignored); fi
ncpu=$(nproc 2>/dev/null || echo 2)
jobs=${DSTYLE_TEST_JOBS:-$(( ncpu < 4 ? ncpu : 4 ))}

# Everything `cargo test` builds, and libdstyle.so besides: the C API test links the C
# example against it, and `cargo test` builds only the crate's rlib. One build of all the
# targets keeps one feature resolution (`cargo build -p dstyle-capi` alone resolves the
# dependencies' features differently and builds a second copy of many of them).
cargo build --workspace --all-targets
work=target/test-run
rm -rf "$work"; mkdir -p "$work"
cargo test --workspace --no-run --message-format=json > "$work/artifacts.json"

# One line per test binary: "<package folder> <executable>" (test harnesses only:
# `cargo test` also builds the examples and the binaries, and runs neither).
grep '"executable":"/' "$work/artifacts.json" | grep -E '"profile":\{[^}]*"test":true' \
  | sed -E 's/.*"manifest_path":"([^"]*)\/Cargo\.toml".*"executable":"([^"]*)".*/\1 \2/' \
  > "$work/all.txt"
# The longest-running binaries (measured on 2 cores: the attention families JIT-compile
# the most pipelines) start first, so that the short ones fill in beside them.
: > "$work/order.txt"
for t in attention attention_gga faults precision tiers bench run farm; do
  grep -E "/${t}-[0-9a-f]+\$" "$work/all.txt" >> "$work/order.txt" || true
done
grep -vxF -f "$work/order.txt" "$work/all.txt" >> "$work/order.txt" || true

# The attention binaries are JIT-bound on lavapipe (their kernels at SD1.5's head dims
# are the largest pipelines; the work itself is small): with LLVM's optimisation passes
# off (GALLIVM_PERF=nopt) the guided head-dim-40 test took 170 s cold against 298 s side
# by side, and the two binaries 231 s and 317 s in a suite run (418 s and 654 s in an
# earlier one without it). The other binaries are compute-bound and got slower with it
# (faults 1169 s against 492 s),
# so only these two get it, and only when GALLIVM_PERF is not set already. It changes
# how lavapipe compiles the kernels, not what they compute (llvmpipe lowers fma to a
# multiply and an add either way).
jit_bound() { case "$(basename "$1")" in attention-*|attention_gga-*) return 0;; *) return 1;; esac; }

run_one() {
  # $1: package folder, $2: executable; the rest: arguments for the test binary.
  local dir=$1 exe=$2 name t0=$SECONDS rc=0
  shift 2
  name=$(basename "$exe")
  if jit_bound "$exe" && [ -z "${GALLIVM_PERF+x}" ]; then
    (cd "$dir" && GALLIVM_PERF=nopt exec "$exe" "$@") > "$work/$name.log" 2>&1 || rc=$?
  else
    (cd "$dir" && exec "$exe" "$@") > "$work/$name.log" 2>&1 || rc=$?
  fi
  if [ "$rc" -gt 128 ]; then
    # Killed by a signal (a crash in the driver or in our code): libtest runs the tests on
    # several threads and prints a test's name only when it ends, so the log cannot say
    # which one died. Run the binary again, one test at a time (the name comes first),
    # under gdb when there is one, for the test's name and a backtrace. The binary has
    # failed whatever the second run does.
    {
      echo "---- $name died of signal $((rc - 128)); again with --test-threads=1 to name the test"
      if command -v gdb >/dev/null 2>&1; then
        (cd "$dir" && exec gdb -q -batch -ex "handle SIGPIPE nostop noprint" -ex run -ex "thread apply all bt 12" \
          --args "$exe" "$@" --test-threads=1) 2>&1 | grep -v -E '^\[(New|Thread) .*(LWP|exited)' | tail -n 400
      else
        (cd "$dir" && exec "$exe" "$@" --test-threads=1) 2>&1 | tail -n 100
      fi
    } >> "$work/$name.log" 2>&1 || true
  fi
  local rel=${dir#"$PWD"}; rel=${rel#/}; rel=${rel:-.}
  printf '%s %s %s\n' "$rc" "$(( SECONDS - t0 ))" "$rel/$name" > "$work/$name.rc"
  { printf '==== %s %s (exit %s, %s s)\n' "$rel" "$name" "$rc" "$(( SECONDS - t0 ))"
    cat "$work/$name.log"; } | flock "$work/print.lock" cat
}

t0=$SECONDS
while read -r dir exe; do
  while [ "$(jobs -rp | wc -l)" -ge "$jobs" ]; do wait -n || true; done
  run_one "$dir" "$exe" ${args[@]+"${args[@]}"} &
done < "$work/order.txt"
wait
# Doc tests (none run on the device), through cargo as usual.
doc_rc=0
cargo test --workspace --doc ${args[@]+"${args[@]}"} > "$work/doctests.log" 2>&1 || doc_rc=$?
echo "==== doc tests (exit $doc_rc)"; grep -E "^test result|FAILED|panicked" "$work/doctests.log" || true

echo
echo "==== summary: $(wc -l < "$work/order.txt") test binaries, $jobs at a time, $(( SECONDS - t0 )) s"
failed=0
while read -r rc secs name; do
  res=$(grep -E '^test result:' "$work/$(basename "$name").log" | tail -1 | sed 's/^test result: //' || true)
  printf '%6s s  %-4s %s  %s\n' "$secs" "$([ "$rc" = 0 ] && echo ok || echo FAIL)" "$name" "$res"
  [ "$rc" = 0 ] || failed=$((failed + 1))
done < <(cat "$work"/*.rc | sort -k2 -n -r)
if [ "$failed" -gt 0 ] || [ "$doc_rc" -ne 0 ]; then
  echo "$failed test binaries failed$([ "$doc_rc" -ne 0 ] && echo ', doc tests failed')" >&2
  exit 1
fi
