#!/usr/bin/env bash
# The prepared GPU check: one call on a bare, short-lived GPU machine, <= 6 minutes, at most 8
# files in one folder. Steps, most valuable first, each bounded; a failing step is recorded and
# the next one runs; every file is written as its step goes, so a killed run keeps what it had:
#   1. facts.txt      the machine's Vulkan facts and every adapter wgpu finds (refuses here,
#                     within seconds, when there is no GPU on Vulkan, unless --small)
#   2. kernels.log    the kernel tests: every shader against its references, on this adapter
#   3. bench-kernels.md  `bench kernels` at the paper's U-Net (dim 128, mults 1,4,8, H 32,
#                     batch 64, K 100), kernel by kernel
#   4. bench.md, bench.json, bench.log  `bench all`: U-Net and ensemble beside PyTorch (on CUDA
#                     where this machine's Python has it), then the simulator and end to end
#   summary.txt       each step's exit status and seconds, as it ends (build.log when building)
#
#   bash scripts/gpu-check.sh [--small] [--out DIR] [--prebuilt DIR] [--budget SECONDS]
#   bash scripts/gpu-check.sh --package DIR    # build here, put the two binaries in DIR
#
# --small     tiny shapes, and a software adapter is accepted: the dry run for this machine.
# --prebuilt  DIR/adaplan and DIR/kernels (from --package) instead of cargo: for a machine
#             without cargo or network. Carry DIR there with the checkout.
# --out       the folder; default $OUT/gpu-check where OUT is set (the device machine brings
#             back only $OUT), else results/gpu-check-<UTC time>.
# --budget    seconds for the whole check (default 360).
# Vulkan: a `.gl/` folder of .deb files (libvulkan1, ...) beside the checkout is unpacked
# first where the machine has no Vulkan loader.
set -uo pipefail
cd "$(dirname "$0")/.."
small=0 out="" prebuilt="" package="" budget=360
while [ $# -gt 0 ]; do
  case "$1" in
    --small) small=1 ;;
    --out) out="$2"; shift ;;
    --prebuilt) prebuilt="$2"; shift ;;
    --package) package="$2"; shift ;;
    --budget) budget="$2"; shift ;;
    *) echo "gpu-check: unknown argument $1 (see the header of $0)" >&2; exit 2 ;;
  esac
  shift
done
start=$SECONDS
left() { echo $(( budget - (SECONDS - start) )); }

# release binaries: adaplan and the kernel-test executable
build() {
  cargo build --release --quiet || return 1
  local exe
  exe=$(cargo test --release --test kernels --no-run 2>&1 | grep -o 'target/release/deps/kernels-[0-9a-f]*' | tail -1)
  [ -n "$exe" ] || { echo "gpu-check: no kernel-test executable from cargo" >&2; return 1; }
  ADAPLAN=target/release/adaplan KERNELS=$exe
}

if [ -n "$package" ]; then
  build || exit 1
  mkdir -p "$package"
  cp "$ADAPLAN" "$package/adaplan" && cp "$KERNELS" "$package/kernels" || exit 1
  strip "$package/adaplan" "$package/kernels" 2>/dev/null || true
  ls -l "$package"
  exit 0
fi

if [ -z "$out" ]; then
  if [ -n "${OUT:-}" ]; then out="$OUT/gpu-check"; else out="results/gpu-check-$(date -u +%Y%m%dT%H%M%SZ)"; fi
fi
mkdir -p "$out" || exit 2
summary="$out/summary.txt"
: > "$summary"
note() { echo "$*" | tee -a "$summary" >&2; }
# step NAME SECONDS LOG CMD...: runs for at most SECONDS (less if the budget has less left),
# records its status; skipped when no time is left (timeout 0 would mean no limit at all).
step() {
  local name=$1 cap=$2 log=$3 t0=$SECONDS rc limit
  shift 3
  limit=$(left)
  [ "$cap" -lt "$limit" ] && limit=$cap
  if [ "$limit" -lt 5 ]; then
    note "$name: skipped, no time left"
    return 124
  fi
  timeout --signal=TERM --kill-after=10 "$limit" "$@" >> "$log" 2>&1
  rc=$?
  note "$name: exit $rc, $((SECONDS - t0)) s$([ $rc = 124 ] && echo " (out of time after $limit s)")"
  return $rc
}

note "gpu-check $(date -u '+%Y-%m-%d %H:%M UTC') on $(hostname), budget $budget s, small=$small${prebuilt:+, prebuilt $prebuilt}"
# ldconfig's list goes to a file first: `ldconfig -p | grep -q` under pipefail can die of
# SIGPIPE and read as "no loader".
ldlist=$(mktemp)
ldconfig -p > "$ldlist" 2>/dev/null
if ! grep -q 'libvulkan\.so\.1' "$ldlist" && [ -d .gl ]; then
  note "vulkan: no loader; unpacking .gl/*.deb"
  for f in .gl/*.deb; do dpkg -x "$f" /; done
  ldconfig
  ldconfig -p > "$ldlist" 2>/dev/null
fi
# Pin Vulkan, and NVIDIA's driver where it is installed, so neither GL nor lavapipe can stand in.
export WGPU_BACKEND=${WGPU_BACKEND:-vulkan}
if [ -z "${VK_DRIVER_FILES:-}${VK_ICD_FILENAMES:-}" ]; then
  for icd in /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json /usr/share/vulkan/icd.d/nvidia_icd.json \
             /etc/vulkan/icd.d/nvidia_icd.json; do
    if [ -e "$icd" ]; then export VK_DRIVER_FILES=$icd; break; fi
  done
fi
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
  export XDG_RUNTIME_DIR="${TMPDIR:-/tmp}/adaplan-xdg-$(id -u)"
  mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
fi
export RUST_BACKTRACE=1

facts="$out/facts.txt"
{
  echo "== nvidia-smi"
  if command -v nvidia-smi >/dev/null; then timeout 20 nvidia-smi 2>&1; else echo "not found"; fi
  echo "== Vulkan ICD files"
  for d in /usr/local/nvidia/share/vulkan/icd.d /usr/share/vulkan/icd.d /etc/vulkan/icd.d; do
    [ -d "$d" ] || continue
    for f in "$d"/*.json; do [ -e "$f" ] && { echo "-- $f"; cat "$f"; echo; }; done
  done
  echo "== ldconfig -p (Vulkan)"
  grep -i vulkan "$ldlist" || echo "no libvulkan"
  echo "== environment (VK_*, WGPU_*)"
  env | grep -E '^(VK_|WGPU_)' | sort
} > "$facts" 2>&1
rm -f "$ldlist"

if [ -n "$prebuilt" ]; then
  ADAPLAN=$prebuilt/adaplan KERNELS=$prebuilt/kernels
  for b in "$ADAPLAN" "$KERNELS"; do
    [ -x "$b" ] || { note "build: $b missing or not executable (make it with --package)"; exit 2; }
  done
  note "build: prebuilt binaries from $prebuilt"
else
  command -v cargo >/dev/null || { note "build: no cargo here; use --prebuilt (see --package)"; exit 2; }
  t0=$SECONDS
  build > "$out/build.log" 2>&1 || { note "build: failed (see build.log)"; exit 2; }
  note "build: release, $((SECONDS - t0)) s"
fi
# the kernel tests read fixtures and shaders from this checkout and run this adaplan
export ADAPLAN_ROOT=$PWD ADAPLAN_BIN=$ADAPLAN

need=(--require-gpu); [ $small = 1 ] && need=()
echo "== adaplan info --selftest ${need[*]:-}" >> "$facts"
step adapter 60 "$facts" "$ADAPLAN" info --selftest "${need[@]}"
ok=$?
note "adapter: $(grep -m1 '^adapter:' "$facts" | sed 's/^adapter: *//')"
gpu=1
grep -q '^software: *no' "$facts" && grep -q '^backend: *Vulkan' "$facts" && gpu=0
if [ $gpu != 0 ] && [ $small = 0 ]; then
  note "refused: no GPU on Vulkan here (every adapter and the Vulkan facts are in facts.txt); --small runs on it anyway"
  sed -n '/^adapters found/,/^adapter:/p' "$facts" >&2
  exit 3
fi
[ $ok != 0 ] && note "adapter: the selftest failed (facts.txt); going on"
[ $gpu != 0 ] && note "adapter: not a GPU; going on (--small)"

step kernels 90 "$out/kernels.log" "$KERNELS"
note "kernel tests: $(grep -E '^test result' "$out/kernels.log" | tail -1)"

if [ $small = 1 ]; then
  kb=(--dim 8 --mults 1,2 --horizon 8 --batch 2 --k 100)
else
  # the baseline side (first conv kernels, loop counters) would double the step's time
  kb=(--dim 128 --mults 1,4,8 --horizon 32 --batch 64 --k 100 --no-baseline)
fi
step bench-kernels 120 "$out/bench.log" "$ADAPLAN" bench kernels "${kb[@]}" --out "$out/bench-kernels.md"

# The reference side: bench/.venv (highway-env + torch) where it was made; else the machine's
# own Python if it has torch (no highway-env: the simulator rows run adaplan alone).
py=(--no-python)
if [ -x bench/.venv/bin/python ]; then
  py=(--python bench/.venv/bin/python)
elif python3 -c 'import torch, numpy, safetensors' 2>/dev/null; then
  py=(--python python3)
fi
dev=cpu
if [ "${py[0]}" != --no-python ] && "${py[1]}" -c 'import torch; assert torch.cuda.is_available()' 2>/dev/null; then
  dev=cuda
elif [ $gpu = 0 ] && [ $small = 0 ]; then
  py=(--no-python)  # PyTorch on the CPU at the paper's sizes would outrun the budget
fi
note "reference: ${py[*]}, torch device $dev"
size=(); [ $small = 1 ] && size=(--small)
step bench "$(left)" "$out/bench.log" "$ADAPLAN" bench all "${size[@]}" --out "$out" "${py[@]}" \
  --torch-device "$dev" --only unet --only ensemble --only sim --only eval
rc=$?
note "total: $((SECONDS - start)) s; folder $out"
grep -q ': exit [^0]\|skipped\|out of time' "$summary" && exit 1
exit $rc
