#!/usr/bin/env bash
# The prepared GPU check, all output in one folder, within 10 minutes:
#   1. the adapter (`adaplan info`), 2. the kernel tests (every shader against its references),
#   3. `adaplan bench all` at the GPU sizes (the paper's U-Net, K = 100; PyTorch on CUDA where
#      the machine's Python has it), 4. summary.txt: each step's exit status and seconds.
#
#   bash scripts/gpu-check.sh [--small] [--out DIR] [--prebuilt DIR]
#   bash scripts/gpu-check.sh --package DIR    # build here, put the binaries in DIR
#
# --small     tiny bench shapes: runs end to end on the software adapter (lavapipe) too.
# --prebuilt  use DIR/adaplan and DIR/kernels (made by --package) instead of building: for a
#             GPU machine without cargo or network. Carry DIR there with the checkout.
# --out       the folder (default results/gpu-check-<UTC time>); it holds info.txt,
#             kernels.log, bench.log, bench.md, bench.json, summary.txt.
# Vulkan: a `.gl/` folder of .deb files (libvulkan1, ...) beside the checkout is unpacked
# first where the machine has no Vulkan loader.
set -uo pipefail
cd "$(dirname "$0")/.."
small=() out="" prebuilt="" package=""
while [ $# -gt 0 ]; do
  case "$1" in
    --small) small=(--small) ;;
    --out) out="$2"; shift ;;
    --prebuilt) prebuilt="$2"; shift ;;
    --package) package="$2"; shift ;;
    *) echo "gpu-check: unknown argument $1 (see the header of $0)" >&2; exit 2 ;;
  esac
  shift
done
budget=570  # seconds for the whole check, under the 10 minutes it must fit in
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
  cp "$ADAPLAN" "$package/adaplan" && cp "$KERNELS" "$package/kernels"
  strip "$package/adaplan" "$package/kernels" 2>/dev/null || true
  # the kernel tests find their fixtures under the checkout they were built in
  pwd > "$package/manifest_dir"
  ls -l "$package"
  exit 0
fi

out=${out:-results/gpu-check-$(date -u +%Y%m%dT%H%M%SZ)}
mkdir -p "$out"
summary="$out/summary.txt"
: > "$summary"
note() { echo "$*" | tee -a "$summary" >&2; }
# step NAME LOG CMD...: runs within the time left, records status and seconds
step() {
  local name=$1 log=$2 t0=$SECONDS rc
  shift 2
  timeout --signal=TERM --kill-after=10 "$(left)" "$@" > "$log" 2>&1
  rc=$?
  note "$name: exit $rc, $((SECONDS - t0)) s$([ $rc = 124 ] && echo ' (out of time)')"
  return $rc
}

note "gpu-check $(date -u '+%Y-%m-%d %H:%M UTC') on $(hostname), args: ${small[*]:-} ${prebuilt:+--prebuilt $prebuilt}"
if ! ldconfig -p 2>/dev/null | grep -q libvulkan.so.1 && [ -d .gl ]; then
  for f in .gl/*.deb; do dpkg -x "$f" /; done
  ldconfig
fi
nv_icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
if [ -e "$nv_icd" ] && [ -z "${VK_DRIVER_FILES:-}" ]; then
  export VK_DRIVER_FILES=$nv_icd
  export __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
fi
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
  export XDG_RUNTIME_DIR="${TMPDIR:-/tmp}/adaplan-xdg-$(id -u)"
  mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
fi

if [ -n "$prebuilt" ]; then
  ADAPLAN=$prebuilt/adaplan KERNELS=$prebuilt/kernels
  built_in=$(cat "$prebuilt/manifest_dir" 2>/dev/null || true)
  if [ -n "$built_in" ] && [ ! -e "$built_in/kernels-test/fixtures" ]; then
    mkdir -p "$(dirname "$built_in")" && ln -sfn "$PWD" "$built_in"
  fi
  note "build: prebuilt binaries from $prebuilt"
else
  command -v cargo >/dev/null || { note "build: no cargo here; use --prebuilt (see --package)"; exit 1; }
  t0=$SECONDS
  build > "$out/build.log" 2>&1 || { note "build: failed (see build.log)"; exit 1; }
  note "build: release, $((SECONDS - t0)) s"
fi

step info "$out/info.txt" "$ADAPLAN" info --selftest
note "adapter: $(grep -m1 '^adapter:' "$out/info.txt" | sed 's/^adapter: *//' || head -1 "$out/info.txt")"
software=0
grep -q 'Cpu' "$out/info.txt" && software=1
if [ $software = 1 ] && [ ${#small[@]} = 0 ]; then
  note "note: a software adapter, not a GPU: the bench picks its software sizes (add --small for a quick run)"
fi

step kernels "$out/kernels.log" "$KERNELS"
note "kernel tests: $(grep -E '^test result' "$out/kernels.log" | tail -1)"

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
elif [ $software = 0 ] && [ ${#small[@]} = 0 ]; then
  # PyTorch on the CPU at the paper's sizes would outrun the 10 minutes
  py=(--no-python)
fi
note "reference: ${py[*]}, torch device $dev"
step bench "$out/bench.log" "$ADAPLAN" bench all "${small[@]}" --out "$out" "${py[@]}" --torch-device "$dev"
rc=$?
note "total: $((SECONDS - start)) s; folder $out"
exit $rc
