#!/usr/bin/env python3
"""Golden values for the nn kernels (tests/tests/nn_golden.rs), from PyTorch/diffusers.

Writes small safetensors fixtures to tests/fixtures/nn/. Each case stores its inputs, the
forward output `y`, an upstream gradient `dy` and the input gradient `dx` that autograd
computes for it. The Rust tests read these files and never need Python.

    pip install -r tests/golden/requirements.txt
    python tests/golden/gen_nn.py

Layer hyper-parameters (eps, strides, sizes) are repeated in nn_golden.rs; keep both in step.
"""
import os

import torch
import torch.nn.functional as F
from diffusers.models.activations import GEGLU
from diffusers.models.embeddings import get_timestep_embedding
from safetensors.torch import save_file

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures", "nn")
torch.manual_seed(20241214)


def rnd(*shape, scale=1.0):
    return (torch.rand(*shape, dtype=torch.float32) * 2 - 1) * scale


def with_grad(f, x, dy=None):
    """Forward f(x) and autograd's dx for upstream dy (random when not given)."""
    x = x.clone().requires_grad_(True)
    y = f(x)
    if dy is None:
        dy = rnd(*y.shape)
    (dx,) = torch.autograd.grad(y, x, dy)
    return y.detach(), dy, dx


def conv_cases():
    t = {}
    specs = {
        # name: (n, cin, cout, h, w, k, stride, pad (l, r, t, b), bias)
        "k3s1": (2, 4, 6, 7, 9, 3, 1, (1, 1, 1, 1), True),
        "k3s2": (2, 5, 3, 9, 8, 3, 2, (1, 1, 1, 1), True),
        "vae_down": (1, 4, 4, 8, 7, 3, 2, (0, 1, 0, 1), True),
        "k1": (2, 7, 5, 5, 6, 1, 1, (0, 0, 0, 0), False),
    }
    for name, (n, cin, cout, h, w, k, s, pad, bias) in specs.items():
        x = rnd(n, cin, h, w)
        wt = rnd(cout, cin, k, k, scale=0.5)
        b = rnd(cout) if bias else None
        # diffusers' VAE Downsample2D pads (0, 1, 0, 1) with F.pad, then convolves unpadded.
        f = lambda xx: F.conv2d(F.pad(xx, pad), wt, b, stride=s)
        y, dy, dx = with_grad(f, x)
        t.update({f"{name}.x": x, f"{name}.w": wt, f"{name}.y": y, f"{name}.dy": dy, f"{name}.dx": dx})
        if bias:
            t[f"{name}.b"] = b
    return t


def norm_cases():
    t = {}
    for name, silu, eps in [("gn", False, 1e-5), ("gn_silu", True, 1e-6)]:
        gn = torch.nn.GroupNorm(32, 64, eps=eps)
        with torch.no_grad():
            gn.weight.copy_(1 + 0.3 * rnd(64))
            gn.bias.copy_(0.3 * rnd(64))
        x = rnd(2, 64, 3, 4) * 2 + 0.5
        f = (lambda xx: F.silu(gn(xx))) if silu else gn
        y, dy, dx = with_grad(f, x)
        t.update({f"{name}.x": x, f"{name}.gamma": gn.weight.detach().clone(), f"{name}.beta": gn.bias.detach().clone(),
                  f"{name}.y": y, f"{name}.dy": dy, f"{name}.dx": dx})
    ln = torch.nn.LayerNorm(48, eps=1e-5)
    with torch.no_grad():
        ln.weight.copy_(1 + 0.3 * rnd(48))
        ln.bias.copy_(0.3 * rnd(48))
    x = rnd(7, 48) * 3
    y, dy, dx = with_grad(ln, x)
    t.update({"ln.x": x, "ln.gamma": ln.weight.detach().clone(), "ln.beta": ln.bias.detach().clone(),
              "ln.y": y, "ln.dy": dy, "ln.dx": dx})
    return t


def elementwise_cases():
    t = {}
    x = torch.linspace(-6, 6, 401)
    for name, f in [("silu", F.silu), ("gelu", lambda v: F.gelu(v, approximate="none")),
                    ("quick_gelu", lambda v: v * torch.sigmoid(1.702 * v))]:
        y, dy, dx = with_grad(f, x)
        t.update({f"{name}.x": x, f"{name}.y": y, f"{name}.dy": dy, f"{name}.dx": dx})
    # diffusers' GEGLU module (proj then hidden * gelu(gate), exact erf GELU).
    geglu = GEGLU(16, 24)
    x = rnd(6, 16) * 2
    y, dy, dx = with_grad(geglu, x)
    t.update({"geglu.x": x, "geglu.w": geglu.proj.weight.detach().clone(), "geglu.b": geglu.proj.bias.detach().clone(),
              "geglu.y": y, "geglu.dy": dy, "geglu.dx": dx})
    lin = torch.nn.Linear(24, 40)
    x = rnd(5, 24)
    y, dy, dx = with_grad(lin, x)
    t.update({"linear.x": x, "linear.w": lin.weight.detach().clone(), "linear.b": lin.bias.detach().clone(),
              "linear.y": y, "linear.dy": dy, "linear.dx": dx})
    x = rnd(2, 3, 4, 5)
    y, dy, dx = with_grad(lambda v: F.interpolate(v, scale_factor=2.0, mode="nearest"), x)
    t.update({"up.x": x, "up.y": y, "up.dy": dy, "up.dx": dx})
    ts = torch.tensor([1.0, 999.0, 500.0])
    t["temb.t"] = ts
    t["temb.y"] = get_timestep_embedding(ts, 320, flip_sin_to_cos=True, downscale_freq_shift=0)
    return t


def sample_cases():
    t = {}
    x = rnd(2, 3, 6, 7)
    grid = rnd(2, 5, 4, 2, scale=1.2)  # some points outside [-1, 1]: zero padding
    y, dy, dx = with_grad(lambda v: F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=True), x)
    t.update({"grid.x": x, "grid.grid": grid, "grid.y": y, "grid.dy": dy, "grid.dx": dx})
    for name, size in [("bilinear_up", (13, 17)), ("bilinear_down", (4, 5))]:
        x = rnd(1, 3, 9, 11)
        y, dy, dx = with_grad(lambda v: F.interpolate(v, size=size, mode="bilinear", align_corners=True), x)
        t.update({f"{name}.x": x, f"{name}.y": y, f"{name}.dy": dy, f"{name}.dx": dx})
    x = rnd(1, 3, 10, 12)
    t["bicubic.x"] = x
    t["bicubic.y"] = F.interpolate(x, size=(16, 7), mode="bicubic", align_corners=True)
    return t


def main():
    os.makedirs(OUT, exist_ok=True)
    meta = {"torch": torch.__version__, "generator": "tests/golden/gen_nn.py"}
    for fname, f in [("conv", conv_cases), ("norm", norm_cases), ("elementwise", elementwise_cases), ("sample", sample_cases)]:
        tensors = {k: v.contiguous().clone() for k, v in f().items()}
        path = os.path.join(OUT, f"{fname}.safetensors")
        save_file(tensors, path, metadata=meta)
        print(f"{path}: {len(tensors)} tensors, {os.path.getsize(path)} bytes")


if __name__ == "__main__":
    main()
