"""CPU peer of bench/benches/sd.rs: diffusers UNet forward+backward (to the latent,
through the 16 attn1 outputs) and VAE encoder forward+backward (to the image) for the
small test configuration or the full SD1.5 configuration, random weights.

Usage: python3 sd.py small|full LATENT_SIZE. Prints `unet_fwd_ms`, `unet_bwd_ms`,
`vae_fwd_ms`, `vae_bwd_ms` (medians of 3 after a warm-up; `DSTYLE_PEER_REPS` changes
the 3). Weights are frozen (requires_grad False): only input gradients are computed, as
in dstyle-vk. PyTorch uses its default thread count (printed).
"""
import json
import os
import sys
import time

import torch
from diffusers import AutoencoderKL, UNet2DConditionModel

which, l = sys.argv[1], int(sys.argv[2])
torch.manual_seed(0)
fix = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "fixtures", "sd")
if which == "small":
    unet = UNet2DConditionModel(**{k: v for k, v in json.load(open(os.path.join(fix, "unet", "config.json"))).items() if not k.startswith("_")})
    vcfg = {k: v for k, v in json.load(open(os.path.join(fix, "vae", "config.json"))).items() if not k.startswith("_")}
    vae = AutoencoderKL(**vcfg)
    cross = unet.config.cross_attention_dim
else:
    unet = UNet2DConditionModel(cross_attention_dim=768, attention_head_dim=8)
    vae = AutoencoderKL(block_out_channels=(128, 256, 512, 512), down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4, layers_per_block=2)
    cross = 768
unet.eval(); vae.eval()
unet.requires_grad_(False); vae.requires_grad_(False)  # input gradients only, like ours
print("torch_threads", torch.get_num_threads())
REPS = int(os.environ.get("DSTYLE_PEER_REPS", "3"))
taps = []


def hook(_m, _i, out):
    taps.append(out)


for name, m in unet.named_modules():
    if name.endswith("attn1"):
        m.register_forward_hook(hook)


def median(fn, reps=None):
    reps = reps or REPS
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return sorted(ts)[len(ts) // 2]


text = torch.full((1, 77, cross), 0.1)
latent = torch.full((1, 4, l, l), 0.3, requires_grad=True)
state = {}


def unet_fwd():
    taps.clear()
    unet(latent, torch.tensor([1]), encoder_hidden_states=text)
    state["loss"] = sum(t.sum() for t in taps) * 1e-3


def unet_bwd():
    unet_fwd()
    state["loss"].backward()


f = median(unet_fwd)
fb = median(unet_bwd)
print("unet_fwd_ms", f)
print("unet_bwd_ms", max(fb - f, 0.0))
image = torch.full((1, 3, 8 * l, 8 * l), 0.5, requires_grad=True)


def vae_fwd():
    state["z"] = vae.encode(image * 2 - 1).latent_dist.mean * 0.18215


def vae_bwd():
    vae_fwd()
    (state["z"].sum() * 1e-3).backward()


f = median(vae_fwd)
fb = median(vae_bwd)
print("vae_fwd_ms", f)
print("vae_bwd_ms", max(fb - f, 0.0))
