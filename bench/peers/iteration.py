"""CPU peer of bench/benches/iteration.rs: one DiffStyle3D iteration (docs/method.md §3–§6) in
PyTorch/diffusers on the CPU, at the configuration the Rust side wrote into DIR.

DIR holds `unet/`, `vae/`, `text_encoder/` `config.json` files (the same architecture as
ours; random weights: only time is compared), `meta.json` (size, views, layers, λ,
learning rates) and `inputs.safetensors`: the N renders `render [N, 3, H, W]` of one of
our iterations, the correspondences `grid.<r> [N, N, r, r, 2]`, `visible.<r>
[N, N, r, r]`, `mask_g.<r> [N, r, r]` per attention resolution, and `sh [G, K, 3]`.

Timed per iteration, in stages:
- resize_fwd: clamp [0, 1] + bilinear (align-corners) resize to the working size;
- vae_fwd: `vae.encode(2x − 1).latent_dist.mean × 0.18215`, clamp ±4;
- unet_fwd: UNet2DConditionModel at t = 1 with the empty-prompt CLIP embedding, attn1 of
  every transformer block replaced by geometry-guided attention done the straightforward
  PyTorch way (K/V of every view sampled with `grid_sample(align_corners=True)` at
  g_{b←j}, concatenated over views, −∞ where not visible, then SDPA); the forward stops
  after the last attn1 (as ours does);
- loss_fwd: style targets softmax(Q_N K_sᵀ/√d) V_s (no grad) and the Attention-Aware Loss
  (center + L2-normalise per token/head, masked mean with M_G, L = Σ L_s + λ L_c);
- loss_bwd: dL/dtaps; unet_bwd: taps → latent; vae_bwd: latent → working image;
  resize_bwd: working image → render (each a separate `torch.autograd.grad`);
- adam: `torch.optim.Adam` (two groups: SH DC and rest, ε = 1e-15) on an SH-sized tensor.
Style K/V, the content targets and the text embedding are computed once, untimed (ours
computes them in setup graphs and caches the content targets). There is no CPU PyTorch
peer of the renderer and its backward (the reference rasteriser is CUDA-only), nor of the
correspondence computation (its outputs are inputs here).

Usage: python3 iteration.py DIR K. Prints `key value` lines: `<stage>_ms` (means of K
iterations after one warm-up), `iteration_wall_ms`, `iteration_cpu_ms` (process CPU
time, all threads), `torch_threads`.
"""
import json
import math
import os
import sys
import time

import torch
import torch.nn.functional as F
from diffusers import AutoencoderKL, UNet2DConditionModel
from safetensors.torch import load_file
from transformers import CLIPTextConfig, CLIPTextModel

d, K = sys.argv[1], int(sys.argv[2])
torch.manual_seed(0)


def cfg(sub):
    return {k: v for k, v in json.load(open(os.path.join(d, sub, "config.json"))).items() if not k.startswith("_")}


meta = json.load(open(os.path.join(d, "meta.json")))
S, N, lam = meta["size"], meta["views"], meta["content_weight"]
unet = UNet2DConditionModel(**cfg("unet"))
vae = AutoencoderKL(**cfg("vae"))
ccfg = cfg("text_encoder")
ccfg.pop("architectures", None)
clip = CLIPTextModel(CLIPTextConfig(**ccfg))
for m in (unet, vae, clip):
    m.eval()
    m.requires_grad_(False)  # frozen weights: input gradients only, as in dstyle-vk
print("torch_threads", torch.get_num_threads())

inp = load_file(os.path.join(d, "inputs.safetensors"))
render_in = inp["render"]
geo = {}
for key in inp:
    if key.startswith("grid."):
        r = int(key.split(".")[1])
        grid = inp[key].reshape(N * N, r, r, 2).contiguous()
        keymask = (inp[f"visible.{r}"] > 0.5).reshape(N, 1, 1, N * r * r)
        geo[r] = (grid, keymask, inp[f"mask_g.{r}"].reshape(N, 1, r * r, 1))


class Stop(Exception):
    pass


class State:
    mode = "plain"
    taps = []
    n_taps = 0


st = State()


class TapProcessor:
    """attn1: plain or geometry-guided self-attention; records (q, k, v, out) before
    `to_out` and stops the UNet after the last tap."""

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, **kw):
        n, t, c = hidden_states.shape
        h = attn.heads
        dh = c // h
        q = attn.to_q(hidden_states)
        k = attn.to_k(hidden_states)
        v = attn.to_v(hidden_states)
        qh = q.view(n, t, h, dh).transpose(1, 2)
        if st.mode == "gga":
            r = math.isqrt(t)
            grid, keymask, _ = geo[r]

            def warp(x):
                # [N, T, C] → sample view j at g_{b←j} for every b → [N_b, h, N_j·T, dh]
                img = x.transpose(1, 2).reshape(n, c, r, r)
                src = img.unsqueeze(0).expand(n, n, c, r, r).reshape(n * n, c, r, r)
                s = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
                return s.view(n, n, h, dh, t).permute(0, 2, 1, 4, 3).reshape(n, h, n * t, dh)

            kh, vh = warp(k), warp(v)
            out = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=keymask)
        else:
            kh = k.view(n, t, h, dh).transpose(1, 2)
            vh = v.view(n, t, h, dh).transpose(1, 2)
            out = F.scaled_dot_product_attention(qh, kh, vh)
        st.taps.append((qh, kh, vh, out))
        if len(st.taps) == st.n_taps:
            raise Stop
        o = out.transpose(1, 2).reshape(n, t, c)
        o = attn.to_out[0](o)
        return attn.to_out[1](o)


procs = {name: (TapProcessor() if name.endswith("attn1.processor") else p) for name, p in unet.attn_processors.items()}
st.n_taps = sum(1 for name in procs if name.endswith("attn1.processor"))
unet.set_attn_processor(procs)
layers = meta["layers"]
timestep = torch.tensor([1.0])

with torch.no_grad():
    ids = torch.tensor([[49406] + [49407] * 76])
    text = clip(ids).last_hidden_state.expand(N, -1, -1).contiguous()


def unet_taps(latent, mode):
    st.mode, st.taps = mode, []
    try:
        unet(latent, timestep, encoder_hidden_states=text[: latent.shape[0]])
    except Stop:
        pass
    return st.taps


def encode(img):
    return vae.encode(img * 2 - 1).latent_dist.mean * vae.config.scaling_factor


def nrm(x):
    x = x - x.mean(-1, keepdim=True)
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-6)


# Untimed setup: style K/V (a style image at the working size), content targets (plain
# self-attention of the content images: here the given renders).
with torch.no_grad():
    style_img = torch.rand(1, 3, S, S)
    style_kv = [(k, v) for (_, k, v, _) in unet_taps(encode(style_img).clamp(-4, 4), "plain")]
    content_img = F.interpolate(render_in.clamp(0, 1), size=(S, S), mode="bilinear", align_corners=True)
    content_t = [nrm(o) for (_, _, _, o) in unet_taps(encode(content_img).clamp(-4, 4), "plain")]

sh_shape = inp["sh"].shape
sh_dc = torch.nn.Parameter(inp["sh"][:, :1].clone())
sh_rest = torch.nn.Parameter(inp["sh"][:, 1:].clone())
opt = torch.optim.Adam(
    [{"params": [sh_dc], "lr": meta["lr_dc"]}, {"params": [sh_rest], "lr": meta["lr_rest"]}], betas=(0.9, 0.999), eps=1e-15
)
STAGES = ["resize_fwd", "vae_fwd", "unet_fwd", "loss_fwd", "loss_bwd", "unet_bwd", "vae_bwd", "resize_bwd", "adam"]


def iteration():
    c0 = time.process_time()
    ts = [time.perf_counter()]
    render = render_in.clone().requires_grad_()
    img = F.interpolate(render.clamp(0, 1), size=(S, S), mode="bilinear", align_corners=True)
    ts.append(time.perf_counter())
    img_l = img.detach().requires_grad_()
    z = encode(img_l).clamp(-4, 4)
    ts.append(time.perf_counter())
    lat = z.detach().requires_grad_()
    taps = unet_taps(lat, "gga")
    ts.append(time.perf_counter())
    outs = [taps[l][3] for l in layers]
    leaf = [o.detach().requires_grad_() for o in outs]
    loss = 0.0
    for i, l in enumerate(layers):
        q = taps[l][0]
        ks, vs = style_kv[l]
        r = math.isqrt(q.shape[2])
        m = geo[r][2]
        with torch.no_grad():
            s_t = nrm(F.scaled_dot_product_attention(q.detach(), ks.expand(N, -1, -1, -1), vs.expand(N, -1, -1, -1)))
        a = nrm(leaf[i])
        denom = m.sum() * q.shape[1] * q.shape[3] + 1e-6
        ls = (m * (a - s_t) ** 2).sum() / denom
        lc = (m * (a - content_t[l]) ** 2).sum() / denom
        loss = loss + ls + lam * lc
    ts.append(time.perf_counter())
    d_taps = torch.autograd.grad(loss, leaf)
    ts.append(time.perf_counter())
    (d_lat,) = torch.autograd.grad(outs, lat, grad_outputs=d_taps)
    ts.append(time.perf_counter())
    (d_img,) = torch.autograd.grad(z, img_l, grad_outputs=d_lat)
    ts.append(time.perf_counter())
    (d_render,) = torch.autograd.grad(img, render, grad_outputs=d_img)
    ts.append(time.perf_counter())
    # The renderer's backward (no peer) would turn d_render into dL/dSH; Adam on SH-sized grads.
    sh_dc.grad = torch.full_like(sh_dc, 1e-3)
    sh_rest.grad = torch.full_like(sh_rest, 1e-4)
    opt.step()
    ts.append(time.perf_counter())
    assert torch.isfinite(d_render).all() and torch.isfinite(loss)
    return [(b - a) * 1e3 for a, b in zip(ts, ts[1:])], float(loss.detach()), (time.process_time() - c0) * 1e3


iteration()  # warm-up
acc = [0.0] * len(STAGES)
cpu = 0.0
for _ in range(K):
    t, loss, c = iteration()
    acc = [a + b for a, b in zip(acc, t)]
    cpu += c
for name, v in zip(STAGES, acc):
    print(f"{name}_ms", v / K)
print("iteration_wall_ms", sum(acc) / K)
print("iteration_cpu_ms", cpu / K)
print("loss", loss)
print(f"# {st.n_taps} taps, sh {list(sh_shape)}; no CPU PyTorch peer for the renderer and its backward (the reference rasteriser is CUDA-only)")
