#!/usr/bin/env bash
# Alternated A/B of the CPU stages: binaries of c442979 (base) and c484493 (new), copied to /tmp;
# /tmp/pf/expert is runs/quick/expert (the main job's expert).
set -u
for r in 1 2 3; do
  for b in base new; do
    /tmp/adaplan-$b sim bench --preset paper --steps 100 > sim-$b-r$r.txt 2>&1
    rm -rf /tmp/simb/d-$b; mkdir -p /tmp/simb/d-$b
    s=$(date +%s.%N)
    /tmp/adaplan-$b data gen -c /work/main/configs/quick.toml --set data.steps=10000 --out /tmp/simb/d-$b --policy /tmp/pf/expert/policy.safetensors > /dev/null 2>&1
    e=$(date +%s.%N); echo "round $r $b data_gen_10k_s $(echo "$e - $s" | bc)"
    rm -rf /tmp/simb/x-$b
    s=$(date +%s.%N)
    /tmp/adaplan-$b train expert -c /work/main/configs/quick.toml --set expert.total_timesteps=8000 --out /tmp/simb/x-$b > /dev/null 2>&1
    e=$(date +%s.%N); echo "round $r $b expert_8k_s $(echo "$e - $s" | bc)"
  done
done
cmp d-base/data/dataset.safetensors d-new/data/dataset.safetensors && echo "dataset identical"
cmp x-base/expert/policy.safetensors x-new/expert/policy.safetensors && echo "policy identical"
