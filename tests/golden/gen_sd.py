"""Golden fixtures for the Stable Diffusion 1.5 models on the engine (issue 5).

Builds SMALL random-weight models with the SD1.5 block layout (CLIP text encoder,
AutoencoderKL encoder, UNet2DConditionModel with CrossAttnDown x3 + Down, Up +
CrossAttnUp x3, 16 self-attention layers), saves them as diffusers folders, and
computes, exactly as docs/method.md §3-§4 prescribe:

  text_embedding   CLIP last hidden state of the empty prompt (49406, 49407 x 76)
  latent           VAE latent_dist.mean * 0.18215 of the rendered image, clamped to +-4
  tap.<i>          attn1 result before to_out of the rendered branch, (1, heads, tokens, d)
  loss, loss_style [L], loss_content [L]
  grad_image       dL/d(rendered image in [0, 1], 3 x S x S)

Images enter the VAE as 2x - 1 (x in [0, 1]), the usual SD preprocessing. The style
target is softmax(Q_N K_s^T / sqrt(d)) V_s with K_s, V_s from the style image's own
forward pass (detached); the content target is the content image's own attn1 result
(detached); the mask is all ones (single view, no geometry guidance).

Two fixtures (a few MB in all, committed; the Rust tests never need Python):

  sd/       every level 32 wide (UNet and VAE): text encoder (fp16), VAE encoder (fp32),
            UNet (bf16).
  sd_wide/  widths that change between levels like SD1.5's (320, 640, 1280, 1280) and
            its VAE's (128, 256, 512, 512): UNet (8, 16, 24, 24) with 2 heads (head
            dims 4, 8, 12, 12), VAE (8, 16, 24, 24), 4 GroupNorm groups, so down-block
            resnets have `conv_shortcut`s where the width grows and up blocks concatenate
            skips of other widths; images 64x64; weights scaled by 1/sqrt(fan-in) so
            that activations stay O(1) at 8 channels. UNet in bf16, VAE encoder in fp16;
            no text encoder of its own: it uses sd/text_encoder (so it stays small, 1.3 MB
            in all), and the golden values are computed with exactly that one.

With the pinned versions (torch 2.8.0+cu128 from PyPI, CPU) sd/ regenerates byte for
byte; sd_wide/ is written after it, from its own seed, so it changes nothing in sd/.

torch.clamp's backward rule at the bounds is checked first (check_clamp_rule): the
engine's clamp follows it.

Run with the pinned versions of requirements-sd.txt:
    python -m venv bench/.venv && bench/.venv/bin/pip install -r tests/golden/requirements-sd.txt
    bench/.venv/bin/python tests/golden/gen_sd.py            # both fixtures
    bench/.venv/bin/python tests/golden/gen_sd.py sd_wide    # only sd_wide/ (reads sd/text_encoder)
"""
import json
import os
import sys

import torch
from safetensors.torch import save_file
from diffusers import AutoencoderKL, UNet2DConditionModel
from diffusers.models.attention_processor import Attention
from transformers import CLIPTextConfig, CLIPTextModel

FIXTURES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures")
SIZE = 128  # sd/'s working image size: latents 16x16, attention at 16, 8, 4, 2 tokens per side
WIDE_SIZE = 64  # sd_wide/'s: latents 8x8, attention at 8, 4, 2, 1 tokens per side
SCALING = 0.18215
CONTENT_WEIGHT = 0.1
WHICH = sys.argv[1:] or ["sd", "sd_wide"]
assert all(w in ("sd", "sd_wide") for w in WHICH), f"usage: gen_sd.py [sd] [sd_wide], not {WHICH}"


def check_clamp_rule():
    """torch.clamp's backward: dy where lo <= x <= hi (the bounds included), 0 outside,
    for scalar and tensor bounds. (hardtanh, by contrast, passes nothing at the bounds.)"""
    for lo, hi in ((0.0, 1.0), (-4.0, 4.0)):
        x = torch.tensor([lo - 1.0, lo, lo + 0.25, (lo + hi) / 2, hi - 0.25, hi, hi + 1.0], requires_grad=True)
        want = [0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0]
        for y in (x.clamp(lo, hi), torch.clamp(x, min=torch.tensor(lo), max=torch.tensor(hi))):
            (g,) = torch.autograd.grad(y.sum(), x)
            assert g.tolist() == want, (lo, hi, g.tolist())


check_clamp_rule()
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


def randomise_scaled(model):
    """Random weights scaled by 1/sqrt(fan-in), so that activations stay O(1) through
    narrow layers (randomise's fixed std fades them out at 8 channels: the latent, and
    with it the taps' dependence on the image, would be tiny)."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("norm.weight") or ".norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.1 * torch.randn_like(p))
            elif p.dim() >= 2:
                p.copy_(torch.randn_like(p) / p[0].numel() ** 0.5)
            else:
                p.copy_(0.1 * torch.randn_like(p))
    return model


def sd_models():
    """sd/: every level 32 wide. Built first after seeding with 1234, in this order (the
    committed sd/ fixture depends on it)."""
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
    return text_encoder, vae, torch.float32, unet


def sd_wide_models():
    """sd_wide/: widths that change between levels like SD1.5's; the text encoder is
    sd/'s (read back from its folder, fp16-exact)."""
    torch.manual_seed(5678)
    text_encoder = CLIPTextModel.from_pretrained(os.path.join(FIXTURES, "sd", "text_encoder")).float().eval()
    vae = randomise_scaled(
        AutoencoderKL(
            in_channels=3,
            out_channels=3,
            down_block_types=("DownEncoderBlock2D",) * 4,
            up_block_types=("UpDecoderBlock2D",) * 4,
            block_out_channels=(8, 16, 24, 24),
            layers_per_block=2,
            latent_channels=4,
            norm_num_groups=4,
            sample_size=WIDE_SIZE,
            scaling_factor=SCALING,
        ),
    ).half().float().eval()  # stored in fp16: round first
    unet = randomise_scaled(
        UNet2DConditionModel(
            sample_size=WIDE_SIZE // 8,
            in_channels=4,
            out_channels=4,
            down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
            up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
            block_out_channels=(8, 16, 24, 24),
            layers_per_block=2,
            cross_attention_dim=16,
            attention_head_dim=2,  # SD1.x configs: the number of heads
            norm_num_groups=4,
            flip_sin_to_cos=True,
            freq_shift=0,
        ),
    ).to(torch.bfloat16).float().eval()  # stored in bf16: round first
    return text_encoder, vae, torch.float16, unet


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


def image(seed, size):
    g = torch.Generator().manual_seed(seed)
    # Smooth random images: low-frequency noise upsampled, in [0, 1].
    low = torch.rand(1, 3, 8, 8, generator=g)
    return torch.nn.functional.interpolate(low, size=(size, size), mode="bilinear", align_corners=True).clamp(0, 1)


def normalise(x):
    x = x - x.mean(dim=-1, keepdim=True)
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-6)


def write_fixture(name, size, text_encoder, vae, vae_dtype, unet, own_text_encoder):
    out_dir = os.path.join(FIXTURES, name)
    store = {}
    # Execution order: down blocks, the mid block, then up blocks (attn_processors lists the
    # mid block last).
    order = {"down_blocks": 0, "mid_block": 1, "up_blocks": 2}
    attn1 = sorted((n for n in unet.attn_processors if n.endswith("attn1.processor")), key=lambda n: order[n.split(".")[0]])
    assert len(attn1) == 16, attn1
    procs = {}
    for pname in unet.attn_processors:
        procs[pname] = TapProcessor(store, attn1.index(pname)) if pname in attn1 else unet.attn_processors[pname]
    unet.set_attn_processor(procs)

    tokens = torch.tensor([[49406] + [49407] * 76])
    with torch.no_grad():
        text_embedding = text_encoder(tokens).last_hidden_state  # (1, 77, 16)

    def encode(img, clamp):
        lat = vae.encode(img * 2 - 1).latent_dist.mean * SCALING
        return lat.clamp(-4, 4) if clamp else lat

    def unet_taps(latent):
        store.pop("tap", None)
        unet(latent, torch.tensor([1]), encoder_hidden_states=text_embedding)
        return dict(store["tap"]), dict(store["k"]), dict(store["v"])

    render, content, style = image(1, size), image(2, size), image(3, size)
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

    os.makedirs(out_dir, exist_ok=True)
    # Weights: sd/ has the text encoder in fp16, VAE in fp32, UNet in bf16, so that every
    # dtype the loader accepts is exercised; the golden values above were computed from
    # exactly these (rounded) values. Only the VAE's encoder half is kept (the decoder is
    # never used), which keeps the fixtures small.
    if own_text_encoder:
        text_encoder.half().save_pretrained(os.path.join(out_dir, "text_encoder"), safe_serialization=True)
    unet.to(torch.bfloat16).save_pretrained(os.path.join(out_dir, "unet"), safe_serialization=True)
    os.makedirs(os.path.join(out_dir, "vae"), exist_ok=True)
    vae.save_config(os.path.join(out_dir, "vae"))
    enc = {k: v.to(vae_dtype).contiguous() for k, v in vae.state_dict().items() if k.startswith("encoder.") or k.startswith("quant_conv.")}
    save_file(enc, os.path.join(out_dir, "vae", "diffusion_pytorch_model.safetensors"))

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
    save_file({k: v.float().contiguous() for k, v in golden.items()}, os.path.join(out_dir, "golden.safetensors"))
    with open(os.path.join(out_dir, "versions.json"), "w") as f:
        import diffusers
        import transformers

        json.dump({"torch": torch.__version__, "diffusers": diffusers.__version__, "transformers": transformers.__version__, "python": sys.version.split()[0]}, f, indent=1)
    print(name, "loss", float(loss.detach()), "taps", [tuple(taps[i].shape) for i in range(16)])


if "sd" in WHICH:
    te, vae, vae_dtype, unet = sd_models()
    write_fixture("sd", SIZE, te, vae, vae_dtype, unet, own_text_encoder=True)
if "sd_wide" in WHICH:
    te, vae, vae_dtype, unet = sd_wide_models()
    write_fixture("sd_wide", WIDE_SIZE, te, vae, vae_dtype, unet, own_text_encoder=False)
