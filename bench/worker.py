"""The Python side of `adaplan bench all`: highway-env and eager PyTorch doing the same work as
adaplan, timed one repetition at a time so the two sides can alternate (A/B).

    python3 bench/worker.py        # makes or reuses bench/.venv, then serves stdin/stdout

Protocol: one JSON object per line each way. Requests:
  {"op": "hello"}                                -> versions, threads
  {"op": "setup", "case": ..., ...}              -> {"ok": true, ...}  (builds the case;
                                                    "device": "cuda" runs PyTorch on the GPU,
                                                    "threads": N sets its CPU threads)
  {"op": "rep"}                                  -> {"seconds": s}     (one timed repetition)
  {"op": "quit"}
Any failure answers {"error": "..."}. Cases (fields beyond "case"):
  sim           preset, envs, steps, seed     highway-env steps (envs > 1: AsyncVectorEnv)
  unet_forward  weights, inputs, output        forward over inputs' x, t, returns, mask; writes y
  unet_train    weights, inputs                weighted-MSE step (fwd + bwd + Adam); first loss
  unet_sample   weights, batch, k, guidance, seed   the full K-step CFG sampling call
  ensemble      weights, inputs, output        5 action MLPs + gate statistics; writes p_mean
"""
import contextlib
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bootstrap  # noqa: E402

bootstrap.ensure()

import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

import torch_unet  # noqa: E402

PRESETS = {
    "highway-v0": ("highway-v0", {}),
    "paper": ("highway-v0", {"lanes_count": 4, "vehicles_count": 200, "duration": 100}),
}
# Meta-action weights of the golden traces (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER).
ACTION_WEIGHTS = [0.15, 0.35, 0.15, 0.20, 0.15]


def _make_env(preset):
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    env_id, cfg = PRESETS[preset]
    return gym.make(env_id, config=dict(cfg), disable_env_checker=True)


class SimCase:
    def __init__(self, req):
        import gymnasium as gym

        self.envs, self.steps = int(req["envs"]), int(req["steps"])
        self.rng = np.random.default_rng(int(req["seed"]))
        preset = req["preset"]
        if preset not in PRESETS:
            raise ValueError(f"sim: unknown preset {preset!r}, expected one of {list(PRESETS)}")
        if self.envs == 1:
            self.env = _make_env(preset)
            self.env.reset(seed=int(req["seed"]))
        else:
            self.env = gym.vector.AsyncVectorEnv([lambda: _make_env(preset)] * self.envs)
            self.env.reset(seed=[int(req["seed"]) + i for i in range(self.envs)])

    def rep(self):
        t0 = time.perf_counter()
        for _ in range(self.steps):
            if self.envs == 1:
                a = int(self.rng.choice(5, p=ACTION_WEIGHTS))
                _, _, term, trunc, _ = self.env.step(a)
                if term or trunc:
                    self.env.reset()
            else:  # the vector env resets finished environments itself
                self.env.step(self.rng.choice(5, size=self.envs, p=ACTION_WEIGHTS))
        return time.perf_counter() - t0

    def close(self):
        self.env.close()


def _unet_inputs(path, dev):
    """x, t, returns, mask (None where absent), target."""
    d = {k: v.to(dev) for k, v in load_file(path).items()}
    return d["x"], d["t"].round().long(), d.get("returns"), d.get("mask"), d["target"]


@contextlib.contextmanager
def _full_f32():
    """TF32 off while a reference output is computed: on CUDA, cuDNN convolutions run in TF32 by
    default (~1e-3 relative), past the 1e-4 the output checks allow. Timed repetitions keep
    PyTorch's defaults, as a user of it gets them."""
    saved = (torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32)
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved


def _device(req):
    return torch.device(req.get("device", "cpu"))


def _timed(device, fn):
    """Seconds of fn(), the device's queue drained at both ends."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    sync()
    t0 = time.perf_counter()
    fn()
    sync()
    return time.perf_counter() - t0


class UnetForward:
    def __init__(self, req):
        self.dev = _device(req)
        self.model = torch_unet.load(req["weights"]).eval().to(self.dev)
        self.inp = _unet_inputs(req["inputs"], self.dev)[:4]
        with torch.no_grad(), _full_f32():
            y = self.model(*self.inp)
        save_file({"y": y.cpu().contiguous()}, req["output"])
        self.answer = {"output": req["output"]}

    @torch.no_grad()
    def rep(self):
        return _timed(self.dev, lambda: self.model(*self.inp))


class UnetTrain:
    def __init__(self, req):
        self.dev = _device(req)
        self.model = torch_unet.load(req["weights"]).train().to(self.dev)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=2e-4)
        self.inp = _unet_inputs(req["inputs"], self.dev)
        with _full_f32():
            loss = torch_unet.train_step(self.model, self.opt, *self.inp)
        self.answer = {"first_loss": float(loss)}

    def rep(self):
        return _timed(self.dev, lambda: torch_unet.train_step(self.model, self.opt, *self.inp))


class UnetSample:
    def __init__(self, req):
        self.dev = _device(req)
        self.model = torch_unet.load(req["weights"]).eval().to(self.dev)
        b, obs = int(req["batch"]), self.model.cfg["obs_dim"]
        self.k, self.w = int(req["k"]), float(req["guidance"])
        self.gen = torch.Generator(self.dev).manual_seed(int(req["seed"]))
        self.s0 = torch.rand(b, obs, generator=self.gen, device=self.dev) * 2 - 1
        self.returns = torch.full((b, 1), 0.9, device=self.dev)

    def rep(self):
        # the plans come back to the host, as adaplan's sampling call returns them
        return _timed(self.dev, lambda: torch_unet.sample_cfg(
            self.model, self.s0, self.returns, self.k, self.w, self.gen).cpu())


class Ensemble:
    """M MLPs 2obs -> h -> h -> classes as batched matmuls over the member axis, then the
    mean probabilities, their entropy, the mean member entropy and the argmax."""

    def __init__(self, req):
        self.dev = _device(req)
        p = {k: v.to(self.dev) for k, v in load_file(req["weights"]).items()}
        self.w = [p[f"lin{j}.weight"].transpose(1, 2).contiguous() for j in range(3)]
        self.b = [p[f"lin{j}.bias"][:, None, :] for j in range(3)]
        self.x = load_file(req["inputs"])["x"].to(self.dev)
        with torch.no_grad(), _full_f32():
            p_mean = self.forward()[0]
        save_file({"p_mean": p_mean.cpu().contiguous()}, req["output"])
        self.answer = {"output": req["output"]}

    def forward(self):
        h = self.x.expand(self.w[0].shape[0], *self.x.shape)
        for j in range(3):
            h = torch.baddbmm(self.b[j], h, self.w[j])
            if j < 2:
                h = torch.relu(h)
        probs = torch.softmax(h, dim=-1)
        p_mean = probs.mean(0)
        ent = -(p_mean * torch.log(p_mean.clamp_min(1e-30))).sum(-1)
        alea = -(probs * torch.log(probs.clamp_min(1e-30))).sum(-1).mean(0)
        return p_mean, ent, alea, ent - alea, p_mean.argmax(-1)

    @torch.no_grad()
    def rep(self):
        # the gate's values come back to the host, as adaplan's predict returns them
        return _timed(self.dev, lambda: [v.cpu() for v in self.forward()])


CASES = {"sim": SimCase, "unet_forward": UnetForward, "unet_train": UnetTrain,
         "unet_sample": UnetSample, "ensemble": Ensemble}


def hello():
    try:
        import highway_env

        hw = getattr(highway_env, "__version__", "?")
    except ImportError:  # a GPU machine's own Python: the simulator cases answer errors
        hw = "not installed"
    return {"python": platform.python_version(), "torch": torch.__version__,
            "highway_env": hw, "numpy": np.__version__,
            "torch_threads": torch.get_num_threads(), "cuda": torch.cuda.is_available(),
            "checks": "TF32 off (timing: PyTorch defaults)"}


def main():
    case = None
    # The protocol keeps the real stdout; anything else printed (pygame's banner, subprocesses
    # of the vector env) goes to stderr.
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            req = json.loads(line)
            op = req.get("op")
            if op == "quit":
                break
            if op == "hello":
                ans = hello()
            elif op == "setup":
                if case is not None and hasattr(case, "close"):
                    case.close()
                kind = req.get("case")
                if kind not in CASES:
                    raise ValueError(f"unknown case {kind!r}, expected one of {list(CASES)}")
                if "threads" in req:  # PyTorch's intra-op threads
                    torch.set_num_threads(int(req["threads"]))
                case = CASES[kind](req)
                ans = {"ok": True, **getattr(case, "answer", {})}
            elif op == "rep":
                if case is None:
                    raise ValueError("rep before setup")
                ans = {"seconds": case.rep()}
            else:
                raise ValueError(f"unknown op {op!r}")
        except Exception as e:  # answered, not raised: the Rust side names the case
            ans = {"error": f"{type(e).__name__}: {e}"}
        out.write(json.dumps(ans) + "\n")
        out.flush()
    if case is not None and hasattr(case, "close"):
        case.close()


if __name__ == "__main__":
    main()
