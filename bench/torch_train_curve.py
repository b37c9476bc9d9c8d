"""The diffusion training loss curve of the same U-Net in PyTorch, on a run's dataset, as an
independent reference for `adaplan train diffusion`'s loss.csv: same windows (DD zero padding,
CDF normaliser tables from the run), same uniform timesteps, eps target, weight 0 on row 0,
Adam, batch, steps. Usage:

    bench/.venv/bin/python bench/torch_train_curve.py RUN_DIR DIM MULTS H K STEPS LR [BATCH [NORM]]

e.g. `... runs/quick 16 1,2,4 16 10 600 1e-3`. Prints `step,loss` rows (mean over 50 steps).
NORM `cdf` (default) uses the run's tables; `minmax` maps each dimension's data range to [-1, 1].
"""
import math
import sys

import numpy as np
import torch
from safetensors.numpy import load_file

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from torch_unet import TemporalUnet, cosine_schedule  # noqa: E402


def normaliser(path, dim):
    n = load_file(path)
    tables = [(n[f"norm.x.{j}"].astype(np.float64), n[f"norm.y.{j}"].astype(np.float64))
              for j in range(dim)]

    def f(o):
        z = np.empty_like(o, dtype=np.float64)
        for j, (xs, ys) in enumerate(tables):
            z[..., j] = o[..., j] if len(xs) == 1 else np.interp(o[..., j], xs, ys)
        return z.astype(np.float32)
    return f


def main():
    run, dim, mults, h, k, steps, lr = sys.argv[1:8]
    batch = int(sys.argv[8]) if len(sys.argv) > 8 else 32
    kind = sys.argv[9] if len(sys.argv) > 9 else "cdf"
    dim, h, k, steps, lr = int(dim), int(h), int(k), int(steps), float(lr)
    mults = [int(m) for m in mults.split(",")]
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    d = load_file(f"{run}/data/dataset.safetensors")
    obs = d["observations"]
    starts = d["episode_starts"].astype(np.int64)
    ends = np.append(starts[1:], len(obs))
    if kind == "cdf":
        norm = normaliser(f"{run}/data/normalizer.safetensors", obs.shape[1])
    else:
        lo, hi = obs.min(0), obs.max(0)
        span = np.where(hi > lo, hi - lo, 1.0)

        def norm(o):
            return np.where(hi > lo, 2 * (o - lo) / span - 1, o).astype(np.float32)
    max_len = int((ends - starts).max())
    index = [(s, e, t) for s, e in zip(starts, ends)
             for t in range(min(e - s - 1, max_len - h))]
    # rows past the episode end: raw zeros, then normalised
    pad = norm(np.zeros((1, obs.shape[1]), np.float32))[0]
    nobs = norm(obs)
    cfg = {"dim": dim, "obs_dim": obs.shape[1], "dim_mults": mults, "horizon": h,
           "returns_condition": False}
    model = TemporalUnet(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    _, ac = cosine_schedule(k)
    sa, s1a = ac.sqrt().float(), (1 - ac).sqrt().float()
    weights = torch.ones(h, obs.shape[1])
    weights[0] = 0
    acc = []
    print("step,loss")
    for step in range(1, steps + 1):
        x0 = np.empty((batch, h, obs.shape[1]), np.float32)
        for r in range(batch):
            s, e, t = index[rng.integers(len(index))]
            n = min(h, e - (s + t))
            x0[r, :n] = nobs[s + t:s + t + n]
            x0[r, n:] = pad
        x0 = torch.from_numpy(x0)
        tt = torch.from_numpy(rng.integers(0, k, batch))
        eps = torch.randn_like(x0)
        x = sa[tt][:, None, None] * x0 + s1a[tt][:, None, None] * eps
        x[:, 0] = x0[:, 0]
        opt.zero_grad()
        loss = (weights * (model(x, tt) - eps) ** 2).mean()
        loss.backward()
        opt.step()
        acc.append(loss.item())
        if step % 50 == 0:
            print(f"{step},{np.mean(acc):.6f}", flush=True)
            acc = []


if __name__ == "__main__":
    main()
