"""Golden fixtures for the Stable Diffusion 1.5 models on the engine (issue 5).

Builds SMALL random-weight models with the SD1.5 block layout (CLIP text encoder,
AutoencoderKL encoder, UNet2DConditionModel with CrossAttnDown x3 + Down, Up +
CrossAttnUp x3, 16 self-attention layers), saves them as diffusers folders, and
computes, exactly as SPEC.md §3-§4 prescribe:

  text_embedding   CLIP last hidden state of the empty prompt (49406, 49407 x 76)
  latent           VAE latent_dist.mean * 0.18215 of the rendered image, clamped to +-4
  tap.<i>          attn1 result before to_out of the rendered branch, (1, heads, tokens, d)
  loss, loss_style [L], loss_content [L]
  grad_image       dL/d(rendered image in [0, 1], 3 x S x S)

Images enter the VAE as 2x - 1 (x in [0, 1]), the usual SD preprocessing. The style
target is softmax(Q_N K_s^T / sqrt(d)) V_s with K_s, V_s from the style image's own
forward pass (detached); the content target is the content image's own attn1 result
(detached); the mask is all ones (single view, no geometry guidance).

Run with the pinned versions of requirements-sd.txt:
    python -m venv /tmp/golden && /tmp/golden/bin/pip install -r tests/golden/requirements-sd.txt
    /tmp/golden/bin/python tests/golden/gen_sd.py
It writes tests/fixtures/sd/ (a few MB, committed). The Rust tests never need Python.
"""
import json
import os
import sys

import torch
from safetensors.torch import save_file
from diffusers import AutoencoderKL, UNet2DConditionModel
from diffusers.models.attention_processor import Attention
from transformers import CLIPTextConfig, CLIPTextModel

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures", "sd")
SIZE = 128  # working image size: latents 16x16, attention at 16, 8, 4, 2 tokens per side
SCALING = 0.18215
CONTENT_WEIGHT = 0.1

torch.manual_seed(1234)
torch.use_deterministic_algorithms(True)


def randomise(model, std=0.2):
    """Random weights with enough magnitude that every layer matters (diffusers
    zero-initialises some output projections)."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("norm.weight") or ".norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.1 * torch.randn_like(p))
            else:
                p.copy_(std * torch.randn_like(p))
    return model


text_cfg = CLIPTextConfig(
    vocab_size=49408,
    hidden_size=16,
    intermediate_size=24,
    num_hidden_layers=2,
    num_attention_heads=2,
    max_position_embeddings=77,
    hidden_act="quick_gelu",
    projection_dim=16,
    bos_token_id=49406,
    eos_token_id=49407,
    pad_token_id=49407,
)
# Stored in fp16: round first, so the golden values use exactly the stored weights.
text_encoder = randomise(CLIPTextModel(text_cfg)).half().float().eval()

vae = randomise(
    AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(32, 32, 32, 32),
        layers_per_block=2,
        latent_channels=4,
        norm_num_groups=32,
        sample_size=SIZE,
        scaling_factor=SCALING,
    ),
    std=0.1,
).eval()  # stored in fp32

unet = randomise(
    UNet2DConditionModel(
        sample_size=SIZE // 8,
        in_channels=4,
        out_channels=4,
        down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
        up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
        block_out_channels=(32, 32, 32, 32),
        layers_per_block=2,
        cross_attention_dim=16,
        attention_head_dim=8,
        norm_num_groups=32,
        flip_sin_to_cos=True,
        freq_shift=0,
    ),
    std=0.1,
).to(torch.bfloat16).float().eval()  # stored in bf16: round first


class TapProcessor:
    """attn1 processor that records Q, K, V and the result before to_out."""

    def __init__(self, store, index):
        self.store = store
        self.index = index

    def __call__(self, attn: Attention, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, **kw):
        b, n, _ = hidden_states.shape
        q = attn.to_q(hidden_states)
        k = attn.to_k(hidden_states)
        v = attn.to_v(hidden_states)
        h = attn.heads
        d = q.shape[-1] // h
        q, k, v = (t.view(b, n, h, d).transpose(1, 2) for t in (q, k, v))
        override = self.store.get("override")
        if override is not None:
            k_s, v_s = override[self.index]
            style = torch.softmax(q @ k_s.transpose(-1, -2) / d**0.5, dim=-1) @ v_s
            self.store.setdefault("style_target", {})[self.index] = style.detach()
        out = torch.softmax(q @ k.transpose(-1, -2) / d**0.5, dim=-1) @ v
        self.store.setdefault("q", {})[self.index] = q
        self.store.setdefault("k", {})[self.index] = k
        self.store.setdefault("v", {})[self.index] = v
        self.store.setdefault("tap", {})[self.index] = out
        out = out.transpose(1, 2).reshape(b, n, h * d)
        out = attn.to_out[0](out)
        return attn.to_out[1](out)


store = {}
# Execution order: down blocks, the mid block, then up blocks (attn_processors lists the
# mid block last).
order = {"down_blocks": 0, "mid_block": 1, "up_blocks": 2}
attn1 = sorted((n for n in unet.attn_processors if n.endswith("attn1.processor")), key=lambda n: order[n.split(".")[0]])
assert len(attn1) == 16, attn1
procs = {}
for name in unet.attn_processors:
    procs[name] = TapProcessor(store, attn1.index(name)) if name in attn1 else unet.attn_processors[name]
unet.set_attn_processor(procs)

tokens = torch.tensor([[49406] + [49407] * 76])
with torch.no_grad():
    text_embedding = text_encoder(tokens).last_hidden_state  # (1, 77, 16)


def image(seed):
    g = torch.Generator().manual_seed(seed)
    # Smooth random images: low-frequency noise upsampled, in [0, 1].
    low = torch.rand(1, 3, 8, 8, generator=g)
    return torch.nn.functional.interpolate(low, size=(SIZE, SIZE), mode="bilinear", align_corners=True).clamp(0, 1)


def encode(img, clamp):
    lat = vae.encode(img * 2 - 1).latent_dist.mean * SCALING
    return lat.clamp(-4, 4) if clamp else lat


def unet_taps(latent):
    store.pop("tap", None)
    unet(latent, torch.tensor([1]), encoder_hidden_states=text_embedding)
    return dict(store["tap"]), dict(store["k"]), dict(store["v"])


def normalise(x):
    x = x - x.mean(dim=-1, keepdim=True)
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-6)


render, content, style = image(1), image(2), image(3)
with torch.no_grad():
    store.pop("override", None)
    _, k_s, v_s = unet_taps(encode(style, clamp=False))
    content_taps, _, _ = unet_taps(encode(content, clamp=False))
    style_kv = {i: (k_s[i], v_s[i]) for i in range(16)}

render_in = render.clone().requires_grad_(True)
latent = encode(render_in, clamp=True)
store["override"] = style_kv
taps, _, _ = unet_taps(latent)
store.pop("override")
loss_style, loss_content = [], []
for i in range(16):
    a = normalise(taps[i])
    s = normalise(store["style_target"][i])
    c = normalise(content_taps[i])
    count = a.numel() + 1e-6  # masked_mean with the all-ones mask
    loss_style.append(((a - s) ** 2).sum() / count)
    loss_content.append(((a - c) ** 2).sum() / count)
loss = sum(ls + CONTENT_WEIGHT * lc for ls, lc in zip(loss_style, loss_content))
loss.backward()

# The VAE encoder alone: gradient of sum(w * latent_mean_scaled) for a fixed w, to test
# the encoder's backward without the UNet.
vae_in = render.clone().requires_grad_(True)
vae_lat = encode(vae_in, clamp=False)
vae_w = torch.randn(vae_lat.shape, generator=torch.Generator().manual_seed(77))
(vae_lat * vae_w).sum().backward()

os.makedirs(OUT, exist_ok=True)
# Weights: text encoder in fp16, VAE in fp32, UNet in bf16, so that every dtype the
# loader accepts is exercised; the golden values above were computed from exactly
# these (rounded) values. Only the VAE's encoder half is kept (the decoder is never
# used), which keeps the fixtures small.
text_encoder.half().save_pretrained(os.path.join(OUT, "text_encoder"), safe_serialization=True)
unet.to(torch.bfloat16).save_pretrained(os.path.join(OUT, "unet"), safe_serialization=True)
os.makedirs(os.path.join(OUT, "vae"), exist_ok=True)
vae.save_config(os.path.join(OUT, "vae"))
enc = {k: v.contiguous() for k, v in vae.state_dict().items() if k.startswith("encoder.") or k.startswith("quant_conv.")}
save_file(enc, os.path.join(OUT, "vae", "diffusion_pytorch_model.safetensors"))

golden = {
    "text_embedding": text_embedding[0].contiguous(),
    "image.render": render[0].contiguous(),
    "image.content": content[0].contiguous(),
    "image.style": style[0].contiguous(),
    "latent": latent.detach()[0].contiguous(),
    "loss": loss.detach().reshape(1),
    "loss_style": torch.stack(loss_style).detach(),
    "loss_content": torch.stack(loss_content).detach(),
    "grad_image": render_in.grad[0].contiguous(),
    "vae.latent": vae_lat.detach()[0].contiguous(),
    "vae.weight": vae_w[0].contiguous(),
    "vae.grad_image": vae_in.grad[0].contiguous(),
}
for i in range(16):
    golden[f"tap.{i}"] = taps[i].detach().contiguous()
    golden[f"content_tap.{i}"] = content_taps[i].contiguous()
save_file({k: v.float().contiguous() for k, v in golden.items()}, os.path.join(OUT, "golden.safetensors"))
with open(os.path.join(OUT, "versions.json"), "w") as f:
    import diffusers
    import transformers

    json.dump({"torch": torch.__version__, "diffusers": diffusers.__version__, "transformers": transformers.__version__, "python": sys.version.split()[0]}, f, indent=1)
print("loss", float(loss.detach()), "taps", [tuple(taps[i].shape) for i in range(16)])
