#!/usr/bin/env python3
"""highway-env's policy steps per second, to set beside `adaplan sim bench`.

Same presets and action policy as the Rust bench: seeded actions with weights
[0.15, 0.35, 0.15, 0.20, 0.15], reset at the end of an episode (reset time excluded here,
reported apart). Needs highway-env: `bash bench/setup.sh` makes bench/.venv.

    bench/.venv/bin/python bench/highway_env_speed.py --preset paper --steps 10
"""
import argparse
import json
import time

PRESETS = {
    "highway-v0": ("highway-v0", {}),
    "highway-fast-v0": ("highway-fast-v0", {}),
    "paper": ("highway-v0", {"lanes_count": 4, "vehicles_count": 200, "duration": 100}),
}
WEIGHTS = [0.15, 0.35, 0.15, 0.20, 0.15]


def measure(preset, steps, seed):
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)
    import numpy as np

    env_id, config = PRESETS[preset]
    env = gym.make(env_id, config=dict(config), disable_env_checker=True)
    pick = np.random.default_rng(seed)
    env.reset(seed=seed)
    step_s = reset_s = 0.0
    resets = 0
    for _ in range(steps):
        action = int(pick.choice(5, p=WEIGHTS))
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        step_s += time.perf_counter() - t0
        if terminated or truncated:
            t0 = time.perf_counter()
            env.reset()
            reset_s += time.perf_counter() - t0
            resets += 1
    return {
        "preset": preset,
        "envs": 1,
        "threads": 1,
        "steps": steps,
        "seconds": step_s,
        "env_steps_per_s": steps / step_s,
        "resets": resets,
        "reset_ms": 1000 * reset_s / max(resets, 1),
        "impl": "highway-env",
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", action="append", choices=sorted(PRESETS))
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    rows = [measure(pr, a.steps, a.seed) for pr in (a.preset or ["paper", "highway-v0"])]
    print(f"{'preset':<16} {'steps':>6} {'seconds':>8} {'env steps/s':>12}")
    for r in rows:
        print(f"{r['preset']:<16} {r['steps']:>6} {r['seconds']:>8.2f} {r['env_steps_per_s']:>12.2f}")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
