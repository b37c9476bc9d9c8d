"""The Decision-Diffuser TemporalUnet in eager PyTorch, built from the same `config` metadata
and `param.<name>` tensors that adaplan's checkpoints and the U-Net fixtures hold (names in
kernels-test/fixtures/README.md), so both sides run the same weights. Also the DDPM CFG
sampling loop and one training step, for the side-by-side benchmark.

Module attributes mirror the flat names (`down.0.res1.block0.conv.weight`, ...), so the
checkpoint loads with a strict `load_state_dict`.
"""
import json
import math

import torch
import torch.nn.functional as F
from safetensors import safe_open
from torch import nn

KERNEL, GROUPS = 5, 8


class ConvBlock(nn.Module):
    """Conv1d(k5, pad 2) -> GroupNorm(8) -> Mish."""

    def __init__(self, cin, cout):
        super().__init__()
        self.conv = nn.Conv1d(cin, cout, KERNEL, padding=KERNEL // 2)
        self.norm = nn.GroupNorm(GROUPS, cout)

    def forward(self, x):
        return F.mish(self.norm(self.conv(x)))


class ResBlock(nn.Module):
    """block1(block0(x) + emb(mish(e))) + residual(x)."""

    def __init__(self, cin, cout, embed_dim):
        super().__init__()
        self.block0 = ConvBlock(cin, cout)
        self.block1 = ConvBlock(cout, cout)
        self.emb = nn.Linear(embed_dim, cout)
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else None

    def forward(self, x, me):
        h = self.block0(x) + self.emb(me)[:, :, None]
        h = self.block1(h)
        return h + (self.residual(x) if self.residual is not None else x)


class Mlp(nn.Module):
    """Linear layers lin0, lin1, ... with Mish between them."""

    def __init__(self, widths):
        super().__init__()
        for i, (a, b) in enumerate(zip(widths, widths[1:])):
            setattr(self, f"lin{i}", nn.Linear(a, b))
        self.n = len(widths) - 1

    def forward(self, x):
        for i in range(self.n):
            x = getattr(self, f"lin{i}")(x)
            if i + 1 < self.n:
                x = F.mish(x)
        return x


class TemporalUnet(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        dim, obs, mults = cfg["dim"], cfg["obs_dim"], cfg["dim_mults"]
        e = 2 * dim if cfg["returns_condition"] else dim
        half = dim // 2
        self.register_buffer(
            "freqs", torch.exp(torch.arange(half) * -(math.log(10000.0) / (half - 1))), persistent=False)
        self.time_mlp = Mlp([dim, 4 * dim, dim])
        self.returns_mlp = Mlp([1, dim, 4 * dim, dim]) if cfg["returns_condition"] else None
        dims = [obs] + [dim * m for m in mults]
        n = len(mults)
        self.down = nn.ModuleList()
        for i in range(n):
            level = nn.Module()
            level.res0 = ResBlock(dims[i], dims[i + 1], e)
            level.res1 = ResBlock(dims[i + 1], dims[i + 1], e)
            level.downsample = (nn.Conv1d(dims[i + 1], dims[i + 1], 3, stride=2, padding=1)
                                if i + 1 < n else None)
            self.down.append(level)
        self.mid = nn.Module()
        self.mid.res0 = ResBlock(dims[-1], dims[-1], e)
        self.mid.res1 = ResBlock(dims[-1], dims[-1], e)
        self.up = nn.ModuleList()
        for j in range(n - 1):
            ci, co = dims[n - 1 - j], dims[n - j]
            level = nn.Module()
            level.res0 = ResBlock(2 * co, ci, e)
            level.res1 = ResBlock(ci, ci, e)
            level.upsample = nn.ConvTranspose1d(ci, ci, 4, stride=2, padding=1)
            self.up.append(level)
        self.final = nn.Module()
        self.final.block = ConvBlock(dim, dim)
        self.final.out = nn.Conv1d(dim, obs, 1)

    def forward(self, x, t, returns=None, mask=None):
        """x [B, H, obs], t [B] (integer steps), returns [B, 1], mask [B] -> [B, H, obs]."""
        arg = t.to(torch.float32)[:, None] * self.freqs[None]
        emb = self.time_mlp(torch.cat([arg.sin(), arg.cos()], dim=1))
        if self.returns_mlp is not None:
            r = self.returns_mlp(returns)
            if mask is not None:
                r = r * mask[:, None]
            emb = torch.cat([emb, r], dim=1)
        me = F.mish(emb)
        h = x.transpose(1, 2)
        skips = []
        for level in self.down:
            h = level.res1(level.res0(h, me), me)
            skips.append(h)
            if level.downsample is not None:
                h = level.downsample(h)
        h = self.mid.res1(self.mid.res0(h, me), me)
        for level in self.up:
            # the deepest skip first; the full-resolution skip is never used (a DD quirk)
            h = torch.cat([h, skips.pop()], dim=1)
            h = level.upsample(level.res1(level.res0(h, me), me))
        return self.final.out(self.final.block(h)).transpose(1, 2)


def load(path, prefix="param."):
    """The model of a checkpoint / fixture: its `config` metadata and `param.*` tensors."""
    with safe_open(path, "pt") as f:
        cfg = json.loads(f.metadata()["config"])
        state = {k[len(prefix):]: f.get_tensor(k) for k in f.keys() if k.startswith(prefix)}
    model = TemporalUnet(cfg)
    model.load_state_dict(state, strict=True)
    return model


def cosine_schedule(k, s=0.008):
    """(betas, alphas_cumprod) of the Nichol & Dhariwal cosine schedule, float64."""
    x = torch.linspace(0, k, k + 1, dtype=torch.float64)
    ac = torch.cos(((x / k) + s) / (1 + s) * math.pi * 0.5) ** 2
    ac = ac / ac[0]
    betas = torch.clip(1 - ac[1:] / ac[:-1], 0, 0.999)
    return betas, torch.cumprod(1 - betas, 0)


@torch.no_grad()
def sample_cfg(model, s0, returns, k, w, gen, noise_scale=0.5):
    """K reverse DDPM steps with classifier-free guidance (cond and uncond as one 2B batch; at
    w 0 the unconditional half alone, as adaplan runs it), clamped x0, low-temperature noise and
    the row-0 overwrite. s0 [B, obs] -> plans [B, H, obs]."""
    b, obs = s0.shape
    h = model.cfg["horizon"]
    betas, ac = cosine_schedule(k)
    ac_prev = torch.cat([torch.ones(1, dtype=torch.float64), ac[:-1]])
    c1 = (betas * ac_prev.sqrt() / (1 - ac)).float()
    c2 = ((1 - ac_prev) * (1 - betas).sqrt() / (1 - ac)).float()
    std = (0.5 * torch.log(torch.clamp(betas * (1 - ac_prev) / (1 - ac), min=1e-20))).exp().float()
    dev = s0.device
    r2 = torch.cat([returns, returns])
    mask = torch.cat([torch.ones(b, device=dev), torch.zeros(b, device=dev)])
    x = noise_scale * torch.randn(b, h, obs, generator=gen, device=dev)
    x[:, 0] = s0
    for t in range(k - 1, -1, -1):
        if w == 0:
            tt = torch.full((b,), t, dtype=torch.long, device=dev)
            eps = model(x, tt, returns, mask[b:])
        else:
            tt = torch.full((2 * b,), t, dtype=torch.long, device=dev)
            eps2 = model(torch.cat([x, x]), tt, r2, mask)
            eps = eps2[b:] + w * (eps2[:b] - eps2[b:])
        x0 = ((1 / ac[t]).sqrt().float() * x - (1 / ac[t] - 1).sqrt().float() * eps).clamp(-1, 1)
        x = c1[t] * x0 + c2[t] * x
        if t > 0:
            x = x + noise_scale * std[t] * torch.randn(x.shape, generator=gen, device=dev)
        x[:, 0] = s0
    return x


def train_step(model, opt, x, t, returns, mask, target):
    """One step of the diffusion loss (weighted MSE, weight 0 on plan row 0): fwd, bwd, Adam."""
    weights = torch.ones(x.shape[1:], device=x.device)
    weights[0] = 0
    opt.zero_grad(set_to_none=False)
    loss = (weights * (model(x, t, returns, mask) - target) ** 2).mean()
    loss.backward()
    opt.step()
    return loss.detach()
