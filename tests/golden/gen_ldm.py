"""The single-file LDM form of the small SD1.5-layout fixture (issue 5).

Reads the committed diffusers fixture written by gen_sd.py (tests/fixtures/sd/{unet,vae,
text_encoder}) and writes tests/fixtures/sd_ldm/model.safetensors: the same tensors,
byte for byte in their stored dtypes (UNet bf16, VAE fp32, text encoder fp16), under
the original CompVis/LDM names (model.diffusion_model.*, first_stage_model.*,
cond_stage_model.transformer.text_model.*), the VAE attention projections reshaped to
1x1 convs as in LDM files, plus the int64 `position_ids` buffer real checkpoints carry.

The mapping below is written from diffusers' own reverse converter
(scripts/convert_diffusers_to_original_stable_diffusion.py, diffusers 0.35) as explicit
per-layer prefix lists for the fixture's configuration, independently of the Rust table
(bin/src/sd/ldm.rs); the Rust test tests/tests/sd_ldm.rs checks that both layouts give
identical results.

    /root/golden-venv/bin/python tests/golden/gen_ldm.py      (requirements-sd.txt)

At the end it checks the file with diffusers' own LDM -> diffusers converter.
"""
import json
import os

import torch
from safetensors.torch import load_file, save_file

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(HERE, "..", "fixtures", "sd")
OUT = os.path.join(HERE, "..", "fixtures", "sd_ldm")

ucfg = json.load(open(os.path.join(SRC, "unet", "config.json")))
vcfg = json.load(open(os.path.join(SRC, "vae", "config.json")))
LEVELS = len(ucfg["block_out_channels"])
LPB = ucfg["layers_per_block"]
VAE_LEVELS = len(vcfg["block_out_channels"])
VAE_LPB = vcfg["layers_per_block"]
up_attn = [t == "CrossAttnUpBlock2D" for t in ucfg["up_block_types"]]
down_attn = [t == "CrossAttnDownBlock2D" for t in ucfg["down_block_types"]]

# ---- UNet: (LDM, diffusers) pairs, as in diffusers' reverse converter.
unet_map = [
    ("time_embed.0.", "time_embedding.linear_1."),
    ("time_embed.2.", "time_embedding.linear_2."),
    ("input_blocks.0.0.", "conv_in."),
    ("out.0.", "conv_norm_out."),
    ("out.2.", "conv_out."),
]
unet_resnet = [
    ("in_layers.0", "norm1"),
    ("in_layers.2", "conv1"),
    ("out_layers.0", "norm2"),
    ("out_layers.3", "conv2"),
    ("emb_layers.1", "time_emb_proj"),
    ("skip_connection", "conv_shortcut"),
]
unet_layer = []
for i in range(LEVELS):
    for j in range(LPB):
        unet_layer.append((f"input_blocks.{(LPB + 1) * i + j + 1}.0.", f"down_blocks.{i}.resnets.{j}."))
        if down_attn[i]:
            unet_layer.append((f"input_blocks.{(LPB + 1) * i + j + 1}.1.", f"down_blocks.{i}.attentions.{j}."))
    for j in range(LPB + 1):
        unet_layer.append((f"output_blocks.{(LPB + 1) * i + j}.0.", f"up_blocks.{i}.resnets.{j}."))
        if up_attn[i]:
            unet_layer.append((f"output_blocks.{(LPB + 1) * i + j}.1.", f"up_blocks.{i}.attentions.{j}."))
    if i < LEVELS - 1:
        unet_layer.append((f"input_blocks.{(LPB + 1) * (i + 1)}.0.op.", f"down_blocks.{i}.downsamplers.0.conv."))
        unet_layer.append((f"output_blocks.{(LPB + 1) * i + LPB}.{2 if up_attn[i] else 1}.", f"up_blocks.{i}.upsamplers.0."))
unet_layer.append(("middle_block.1.", "mid_block.attentions.0."))
for j in range(2):
    unet_layer.append((f"middle_block.{2 * j}.", f"mid_block.resnets.{j}."))


def unet_name(k):
    for sd, hf in unet_map:
        if k.startswith(hf):
            return sd + k[len(hf):]
    for sd, hf in unet_layer:
        if k.startswith(hf):
            rest = k[len(hf):]
            if "resnets" in hf:
                for sd_r, hf_r in unet_resnet:
                    if rest.startswith(hf_r + "."):
                        rest = sd_r + rest[len(hf_r):]
                        break
            return sd + rest
    raise KeyError(f"no LDM name for UNet tensor {k}")


# ---- VAE encoder.
vae_layer = [("encoder.norm_out.", "encoder.conv_norm_out."), ("encoder.mid.attn_1.", "encoder.mid_block.attentions.0.")]
for i in range(VAE_LEVELS):
    for j in range(VAE_LPB):
        vae_layer.append((f"encoder.down.{i}.block.{j}.", f"encoder.down_blocks.{i}.resnets.{j}."))
    if i < VAE_LEVELS - 1:
        vae_layer.append((f"encoder.down.{i}.downsample.", f"encoder.down_blocks.{i}.downsamplers.0."))
for i in range(2):
    vae_layer.append((f"encoder.mid.block_{i + 1}.", f"encoder.mid_block.resnets.{i}."))
vae_attn = [("norm.", "group_norm."), ("q.", "to_q."), ("k.", "to_k."), ("v.", "to_v."), ("proj_out.", "to_out.0.")]


def vae_name(k, w):
    for sd, hf in vae_layer:
        if k.startswith(hf):
            rest = k[len(hf):]
            if "attentions" in hf:
                for sd_a, hf_a in vae_attn:
                    if rest.startswith(hf_a):
                        rest = sd_a + rest[len(hf_a):]
                        if sd_a != "norm." and rest.endswith("weight"):
                            w = w.reshape(*w.shape, 1, 1)  # linear -> 1x1 conv, as in LDM
                        break
            else:
                rest = rest.replace("conv_shortcut", "nin_shortcut")
            return sd + rest, w
    return k, w  # encoder.conv_in, encoder.conv_out, quant_conv: same names


out = {}
for k, w in load_file(os.path.join(SRC, "unet", "diffusion_pytorch_model.safetensors")).items():
    out["model.diffusion_model." + unet_name(k)] = w
for k, w in load_file(os.path.join(SRC, "vae", "diffusion_pytorch_model.safetensors")).items():
    name, w = vae_name(k, w)
    out["first_stage_model." + name] = w
for k, w in load_file(os.path.join(SRC, "text_encoder", "model.safetensors")).items():
    assert k.startswith("text_model."), k
    out["cond_stage_model.transformer." + k] = w
out["cond_stage_model.transformer.text_model.embeddings.position_ids"] = torch.arange(77, dtype=torch.int64).reshape(1, 77)

os.makedirs(OUT, exist_ok=True)
save_file({k: v.contiguous() for k, v in out.items()}, os.path.join(OUT, "model.safetensors"), metadata={"format": "pt"})
n = sum(v.numel() * v.element_size() for v in out.values())
print(f"wrote {len(out)} tensors, {n / 1e6:.1f} MB")

# Cross-check with diffusers' own single-file converter (LDM -> diffusers): it must give
# back exactly the fixture's UNet and VAE encoder tensors.
from diffusers.loaders import single_file_utils as su  # noqa: E402

ck = load_file(os.path.join(OUT, "model.safetensors"))
back_u = su.convert_ldm_unet_checkpoint(dict(ck), ucfg)
orig_u = load_file(os.path.join(SRC, "unet", "diffusion_pytorch_model.safetensors"))
assert set(back_u) == set(orig_u) and all(torch.equal(back_u[k], orig_u[k]) for k in orig_u), "UNet round trip"
back_v = su.convert_ldm_vae_checkpoint(dict(ck), vcfg)
orig_v = load_file(os.path.join(SRC, "vae", "diffusion_pytorch_model.safetensors"))
assert set(orig_v) <= set(back_v) and all(torch.equal(back_v[k].reshape(orig_v[k].shape), orig_v[k]) for k in orig_v), "VAE round trip"
print("diffusers' convert_ldm_{unet,vae}_checkpoint give back the fixture exactly")
