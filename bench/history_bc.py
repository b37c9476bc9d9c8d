"""Does a short history of observed states tell the data's action better than the current
state alone? A diagnostic for issue #30's "history conditioning": an MLP classifier (2 x 256,
Mish, Adam 1e-3, 6000 steps of 256) reads the dataset's effective action from the current
state and its `n` predecessors (repeated at an episode's start), trained on 80 % of the
episodes (a seeded shuffle) and scored on the other 20 %. Features are standardised raw
observations. Usage:

    bench/.venv/bin/python bench/history_bc.py RUN_DIR/data/dataset.safetensors [N ...]

Prints the held-out accuracy at the last and best of six checkpoints per history length
(default 0 1 3), with always-IDLE's share beside it.
"""
import sys

import numpy as np
import torch
from safetensors.numpy import load_file


def features(obs, act, starts, lengths, held, n):
    """(inputs, action labels, held-out flags) of every transition."""
    x, y, h = [], [], []
    for e, (s, ln) in enumerate(zip(starts, lengths)):
        for t in range(ln):
            rows = [obs[s + max(t - j, 0)] for j in range(n, -1, -1)]
            x.append(np.concatenate(rows))
            y.append(act[s + t])
            h.append(e in held)
    return np.array(x), torch.tensor(np.array(y)), np.array(h)


def main():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    d = load_file(sys.argv[1])
    obs = d["observations"].astype(np.float32)
    obs = (obs - obs.mean(0)) / (obs.std(0) + 1e-6)
    act = d["effective_actions"].astype(np.int64)
    starts, lengths = d["episode_starts"], d["episode_lengths"]
    order = np.random.default_rng(0).permutation(len(starts))
    held = set(order[: len(starts) // 5].tolist())
    for n in [int(a) for a in sys.argv[2:]] or [0, 1, 3]:
        x, labels, is_held = features(obs, act, starts, lengths, held, n)
        xt, yt = torch.tensor(x[~is_held]), labels[~is_held]
        xv, yv = torch.tensor(x[is_held]), labels[is_held]
        m = torch.nn.Sequential(
            torch.nn.Linear(x.shape[1], 256), torch.nn.Mish(),
            torch.nn.Linear(256, 256), torch.nn.Mish(), torch.nn.Linear(256, 5),
        )
        opt = torch.optim.Adam(m.parameters(), 1e-3)
        best = acc = 0.0
        for it in range(6000):
            i = torch.randint(0, len(xt), (256,))
            loss = torch.nn.functional.cross_entropy(m(xt[i]), yt[i])
            opt.zero_grad()
            loss.backward()
            opt.step()
            if it % 1000 == 999:
                with torch.no_grad():
                    acc = (m(xv).argmax(1) == yv).float().mean().item()
                best = max(best, acc)
        idle = (yv == 1).float().mean().item()
        print(f"history {n}: held-out accuracy last {acc:.3f}, best {best:.3f}; always IDLE {idle:.3f}")


if __name__ == "__main__":
    main()
