#!/usr/bin/env bash
# The GPU check: one prepared command for a machine with an NVIDIA GPU (README, "GPU check").
#
#   scripts/gpu-check.sh prepare   here (x86-64 Debian 12, Rust toolchain): builds the release
#                                  binary and gathers what must travel into .gpu/ (ignored by
#                                  git): the stripped dstyle-vk binary and the .debs of the
#                                  Vulkan loader and the Khronos validation layer; checks that
#                                  .gpu/ stays within 64 MiB.
#   scripts/gpu-check.sh run       there (no Rust, no Vulkan loader; root): unpacks the .debs
#                                  into a private prefix, finds the NVIDIA driver, runs
#                                  `info`, `selfcheck --validate`, `bench` per kernel tier
#                                  (kernels, and one full iteration at 512², N = 4 with a
#                                  full-size SD1.5-layout random-weight model, f16 where
#                                  supported), the PyTorch peer of the iteration if PyTorch
#                                  with CUDA is there, writes a JSON report to $OUT (default
#                                  ./gpu-report) and prints a summary.
#
# Environment (run): OUT (report folder), GPU_CHECK_ALLOW_CPU=1 (accept a CPU Vulkan device
# such as lavapipe and use --quick shapes: for testing this script without a GPU),
# GPU_CHECK_QUICK=1 (--quick shapes on a GPU too), GPU_CHECK_PYTHON (default python3),
# GPU_CHECK_LIMITS="info selfcheck kernels iteration peer" seconds per step (default
# "15 100 60 160 60": 395 s in all, so that a 400 s device-tool timeout leaves room for a
# rerun in a 15-minute device budget; a step over its limit is killed and reported as
# failed with exit 124, and the report so far is kept).
# Exit status: 0 when every step passed, 1 when any failed (the report says which), 2 on
# bad usage or a missing .gpu/.
set -uo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
GPU="$ROOT/.gpu"
LIMIT_MIB=64
# The .debs that travel. Their remaining dependencies (libc6, libgcc-s1, libstdc++6) are
# part of every glibc distribution the NVIDIA driver supports.
DEBS=(libvulkan1 vulkan-validationlayers)

die() {
    echo "gpu-check: $*" >&2
    exit 2
}

prepare() {
    command -v cargo >/dev/null || die "prepare needs cargo (run it on the build machine)"
    command -v apt-get >/dev/null || die "prepare needs apt-get (Debian/Ubuntu) to download the Vulkan .debs"
    (cd "$ROOT" && cargo build --release -p dstyle-vk) || die "cargo build --release failed"
    rm -rf "$GPU"
    mkdir -p "$GPU/debs"
    cp "$ROOT/target/release/dstyle-vk" "$GPU/dstyle-vk"
    # Symbols are not needed there, and the binary must fit the 64 MiB carry.
    if command -v strip >/dev/null; then strip "$GPU/dstyle-vk"; fi
    # apt-get download writes into the current directory; as root it warns that _apt cannot
    # write there, which is harmless.
    (cd "$GPU/debs" && apt-get download "${DEBS[@]}" 2>&1 | grep -v "^W: Download is performed unsandboxed") ||
        die "apt-get download ${DEBS[*]} failed"
    for d in "${DEBS[@]}"; do
        ls "$GPU/debs/${d}"_*.deb >/dev/null 2>&1 || die "missing ${d}_*.deb after apt-get download"
    done
    git -C "$ROOT" rev-parse HEAD >"$GPU/commit" 2>/dev/null || echo unknown >"$GPU/commit"
    local bytes
    bytes=$(du -sb "$GPU" | cut -f1)
    echo "gpu-check prepare: .gpu/ holds"
    (cd "$GPU" && find . -type f -printf '  %-60p %10s bytes\n' | sort)
    awk -v b="$bytes" -v l="$LIMIT_MIB" 'BEGIN { printf "gpu-check prepare: %.1f MiB in all (limit %d MiB)\n", b / 1048576, l }'
    if [ "$bytes" -gt $((LIMIT_MIB * 1024 * 1024)) ]; then
        die ".gpu/ is over $LIMIT_MIB MiB"
    fi
    echo "gpu-check prepare: done; carry .gpu and run: scripts/gpu-check.sh run"
}

# Extracts a .deb without dpkg if need be (ar + tar, or Python's tarfile on the ar member).
unpack_deb() {
    local deb="$1" dest="$2"
    if command -v dpkg-deb >/dev/null; then
        dpkg-deb -x "$deb" "$dest"
    elif command -v ar >/dev/null; then
        local tmp
        tmp=$(mktemp -d)
        (cd "$tmp" && ar x "$deb" && tar -xf data.tar.* -C "$dest")
        rm -rf "$tmp"
    else
        die "neither dpkg-deb nor ar is available to unpack $deb"
    fi
}

# Step bookkeeping: name, exit status and seconds of each step, for the report.
STEPS=()
FAILED=0
read -r LIM_INFO LIM_SELFCHECK LIM_KERNELS LIM_ITER LIM_PEER <<<"${GPU_CHECK_LIMITS:-15 100 60 160 60}"
# step NAME LIMIT LOG CMD...: runs CMD for at most LIMIT seconds, its output shown and kept
# in LOG; records the result and rewrites the report (a killed run keeps what it had).
step() {
    local name="$1" limit="$2" log="$3"
    shift 3
    local t0=$SECONDS rc
    echo
    echo "== $name (limit ${limit} s): $*"
    if command -v timeout >/dev/null; then
        timeout --signal=INT --kill-after=10 "$limit" "$@" 2>&1 | tee "$log"
    else
        "$@" 2>&1 | tee "$log"
    fi
    rc=${PIPESTATUS[0]}
    STEPS+=("{\"step\": \"$name\", \"rc\": $rc, \"seconds\": $((SECONDS - t0))}")
    if [ "$rc" -ne 0 ]; then
        FAILED=1
        echo "== $name FAILED (exit $rc$([ "$rc" -eq 124 ] && echo ": over its ${limit} s limit"))"
    fi
    write_report
    return "$rc"
}

run_check() {
    local bin="$GPU/dstyle-vk"
    [ -x "$bin" ] || die "no $bin: run 'scripts/gpu-check.sh prepare' on the build machine and carry .gpu"
    OUT="${OUT:-$ROOT/gpu-report}"
    mkdir -p "$OUT" || die "cannot create $OUT"
    local prefix="$GPU/prefix"
    rm -rf "$prefix"
    mkdir -p "$prefix"
    for deb in "$GPU"/debs/*.deb; do
        unpack_deb "$deb" "$prefix"
    done
    export LD_LIBRARY_PATH="$prefix/usr/lib/x86_64-linux-gnu${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    # The layer manifest names its library by file name; the loader finds it through
    # LD_LIBRARY_PATH.
    export VK_LAYER_PATH="$prefix/usr/share/vulkan/explicit_layer.d"
    # The driver: the system's ICD manifests, else the NVIDIA container toolkit's location.
    if [ -z "${VK_DRIVER_FILES:-}${VK_ICD_FILENAMES:-}" ]; then
        local found=""
        for d in /etc/vulkan/icd.d /usr/share/vulkan/icd.d /usr/local/share/vulkan/icd.d; do
            if ls "$d"/*.json >/dev/null 2>&1; then found="$d"; fi
        done
        if [ -z "$found" ] && [ -f /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json ]; then
            export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
        fi
    fi
    # The NVIDIA container toolkit mounts the driver's libraries here.
    if [ -d /usr/local/nvidia/lib64 ]; then export LD_LIBRARY_PATH="$LD_LIBRARY_PATH:/usr/local/nvidia/lib64"; fi
    {
        echo "commit $(cat "$GPU/commit" 2>/dev/null || echo unknown)"
        echo "VK_DRIVER_FILES=${VK_DRIVER_FILES:-}"
        echo "VK_LAYER_PATH=$VK_LAYER_PATH"
        command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
    } >"$OUT/environment.txt" 2>&1
    cat "$OUT/environment.txt"

    if ! step info "$LIM_INFO" "$OUT/info.txt" "$bin" info; then
        echo "gpu-check: no usable Vulkan device (see $OUT/info.txt)" >&2
        write_report
        exit 1
    fi
    local quick=()
    if grep -q "^device 0: .*(CPU)$" "$OUT/info.txt" && ! grep -q "^device [0-9]*: .*(\(DISCRETE_GPU\|INTEGRATED_GPU\|VIRTUAL_GPU\))$" "$OUT/info.txt"; then
        if [ "${GPU_CHECK_ALLOW_CPU:-0}" != 1 ]; then
            echo "gpu-check: only a CPU Vulkan device was found (no NVIDIA driver?); set GPU_CHECK_ALLOW_CPU=1 to test this script on it" >&2
            write_report
            exit 1
        fi
        quick=(--quick)
        # lavapipe JIT-compiles every pipeline on first use: minutes, not seconds, when cold.
        [ -z "${GPU_CHECK_LIMITS:-}" ] && read -r LIM_INFO LIM_SELFCHECK LIM_KERNELS LIM_ITER LIM_PEER <<<"60 1800 600 1200 60"
    fi
    [ "${GPU_CHECK_QUICK:-0}" = 1 ] && quick=(--quick)

    step selfcheck "$LIM_SELFCHECK" "$OUT/selfcheck.txt" "$bin" --validate selfcheck "${quick[@]}" --tier all --report "$OUT/selfcheck.json"
    step bench-kernels "$LIM_KERNELS" "$OUT/bench-kernels.txt" "$bin" bench --what kernels "${quick[@]}" --tier all --report "$OUT/bench-kernels.json"
    local iter=(--size 512 --views 4 --model sd15-random --warmup 1 --iters 2)
    # CPU devices: the small model at 64², 500 Gaussians, one iteration without warm-up.
    [ ${#quick[@]} -gt 0 ] && iter=(--quick --f32 --size 64 --gaussians 500 --warmup 0 --iters 1)
    step bench-iteration "$LIM_ITER" "$OUT/bench-iteration.txt" "$bin" bench --what iteration "${iter[@]}" --tier all \
        --peer-dir "$OUT/peer-inputs" --report "$OUT/bench-iteration.json"
    peer
    write_report
    summary
    exit "$FAILED"
}

# The PyTorch/diffusers iteration beside ours, on CUDA, when PyTorch with CUDA is there.
PEER_STATUS="skipped"
peer() {
    local py="${GPU_CHECK_PYTHON:-python3}"
    if ! command -v "$py" >/dev/null; then
        PEER_STATUS="skipped: no $py"
    elif ! "$py" -c "import torch, diffusers, transformers, safetensors; assert torch.cuda.is_available()" >/dev/null 2>&1; then
        PEER_STATUS="skipped: PyTorch with CUDA (and diffusers, transformers, safetensors) not available"
    elif [ ! -f "$OUT/peer-inputs/meta.json" ]; then
        PEER_STATUS="skipped: the iteration benchmark wrote no peer inputs"
    else
        # bench/peers/iteration.py builds its models and tensors on the default device and
        # loads the inputs with safetensors; both are pointed at CUDA here.
        step peer-iteration "$LIM_PEER" "$OUT/peer-iteration.txt" "$py" -c '
import runpy, sys, time, torch, safetensors.torch as st
torch.set_default_device("cuda")
# The peer reads time.perf_counter between stages; CUDA runs asynchronously, so each
# reading first waits for the queued work.
pc = time.perf_counter
time.perf_counter = lambda: (torch.cuda.synchronize(), pc())[1]
orig = st.load_file
st.load_file = lambda p, device="cuda": orig(p, device=device)
sys.argv = [sys.argv[1], sys.argv[2], sys.argv[3]]
runpy.run_path(sys.argv[0], run_name="__main__")
' "$ROOT/bench/peers/iteration.py" "$OUT/peer-inputs" 2 && PEER_STATUS="ran" || PEER_STATUS="failed"
    fi
    echo "== PyTorch peer: $PEER_STATUS"
}

json_or_null() {
    if [ -s "$1" ]; then cat "$1"; else echo null; fi
}

write_report() {
    local steps
    steps=$(IFS=,; echo "${STEPS[*]:-}")
    {
        echo "{"
        echo "\"commit\": \"$(cat "$GPU/commit" 2>/dev/null || echo unknown)\","
        echo "\"steps\": [${steps}],"
        echo "\"failed\": $FAILED,"
        echo "\"peer\": \"$PEER_STATUS\","
        echo "\"selfcheck\": $(json_or_null "$OUT/selfcheck.json"),"
        echo "\"bench_kernels\": $(json_or_null "$OUT/bench-kernels.json"),"
        echo "\"bench_iteration\": $(json_or_null "$OUT/bench-iteration.json")"
        echo "}"
    } >"$OUT/gpu-check.json"
}

summary() {
    echo
    echo "== summary ($OUT/gpu-check.json)"
    grep -m1 "^device 0:" "$OUT/info.txt" || true
    grep -E "^self-check on|checks (passed|failed)" "$OUT/selfcheck.txt" || true
    grep -E "FAIL" "$OUT/selfcheck.txt" || true
    grep -E "^iteration, tier|s/iteration" "$OUT/bench-iteration.txt" || true
    [ -f "$OUT/peer-iteration.txt" ] && grep -E "^iteration_wall_ms" "$OUT/peer-iteration.txt"
    echo "PyTorch peer: $PEER_STATUS"
    for s in "${STEPS[@]}"; do echo "  $s"; done
    if [ "$FAILED" -ne 0 ]; then echo "gpu-check: FAILED"; else echo "gpu-check: all steps passed"; fi
}

case "${1:-}" in
    prepare) prepare ;;
    run) run_check ;;
    *) die "usage: scripts/gpu-check.sh prepare|run" ;;
esac
