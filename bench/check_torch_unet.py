"""Checks bench/torch_unet.py (the PyTorch side of the benchmark) against U-Net fixtures made
by an independent PyTorch reference: the output y for the fixture's inputs and CFG mask, and the
fully conditional / unconditional outputs. Exit status 1 when any differs beyond tolerance.

    python3 bench/check_torch_unet.py kernels-test/fixtures/unet_{A,B,C}.safetensors
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bootstrap  # noqa: E402

bootstrap.ensure()

import torch  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

import torch_unet  # noqa: E402

REL_TOL = 1e-5


def check(path):
    d = load_file(path)
    model = torch_unet.load(path).eval()
    x, t = d["input.x"], d["input.t"]
    cond = model.returns_mlp is not None
    r = d["input.returns"] if cond else None
    b = x.shape[0]
    cases = [("y", d.get("input.mask"))]
    if cond:
        cases += [("y_cond", torch.ones(b)), ("y_uncond", torch.zeros(b))]
    ok = True
    for name, mask in cases:
        want = d[f"f64.output.{name}"]
        with torch.no_grad():
            got = model(x, t, r, mask if cond else None).double()
        err = (got - want).abs().max().item()
        rel = err / max(want.abs().max().item(), 1e-12)
        good = rel <= REL_TOL
        ok &= good
        print(f"{os.path.basename(path)} {name}: max |diff| {err:.2e}, rel {rel:.2e} "
              f"{'ok' if good else 'FAIL'}")
    return ok


if __name__ == "__main__":
    results = [check(p) for p in sys.argv[1:]]
    sys.exit(0 if results and all(results) else 1)
