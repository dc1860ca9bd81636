"""Golden values for tests/tests/attention.rs from PyTorch's scaled_dot_product_attention.

Writes tests/fixtures/attention/golden.safetensors (small: a few hundred KB). For every
case: inputs `<case>.q/.k/.v/.dout` (float32, (batch, heads, tokens, head_dim)), an
optional additive key bias `<case>.bias` (float32, (batch, keys); −inf masks a key, −1e4
is an ordinary logit), and PyTorch's outputs `<case>.o`, `<case>.lse` and the gradients
`<case>.dq/.dk/.dv` of sum(o * dout). The reference is computed in float64 from the
float32 inputs (torch's math backend, so the golden values carry no float32 rounding of
their own) and stored as float32. Metadata `cases` lists `name:causal` pairs.

    python3 -m venv venv && venv/bin/pip install -r tests/golden/requirements-attention.txt
    venv/bin/python tests/golden/gen_attention.py
"""
import pathlib

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

OUT = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "attention" / "golden.safetensors"

# name, batch, heads, queries, keys, head_dim, causal, bias kind
CASES = [
    ("basic", 2, 2, 13, 29, 8, False, None),
    ("bias", 2, 3, 9, 21, 8, False, "mask"),
    ("causal77", 1, 2, 77, 77, 40, True, None),
    ("d80", 1, 1, 20, 33, 80, False, "mask"),
    ("onekey", 1, 2, 7, 1, 40, False, None),
]


def bias_for(gen, b, nk):
    bias = torch.rand(b, nk, generator=gen, dtype=torch.float32) * 4 - 2
    # A −inf key tile (keys 8..15 of batch 0) and −1e4 keys; no row is fully masked
    # (PyTorch gives NaN there; that case is tested against the CPU reference).
    bias[0, 8:16] = float("-inf")
    bias[-1, ::3] = -1e4
    return bias


def main():
    gen = torch.Generator().manual_seed(20261214)
    tensors = {}
    names = []
    for name, b, h, nq, nk, d, causal, kind in CASES:
        q, k, v, do = (torch.randn(b, h, n, d, generator=gen) for n in (nq, nk, nk, nq))
        bias = bias_for(gen, b, nk) if kind else None
        q64, k64, v64 = (t.double().requires_grad_() for t in (q, k, v))
        mask = bias.double()[:, None, None, :] if bias is not None else None
        with torch.nn.attention.sdpa_kernel(torch.nn.attention.SDPBackend.MATH):
            o = F.scaled_dot_product_attention(q64, k64, v64, attn_mask=mask, is_causal=causal)
        o.backward(do.double())
        # logsumexp of the scaled, biased, masked logits: what our kernel saves.
        s = q64.detach() @ k64.detach().transpose(-1, -2) / d**0.5
        if mask is not None:
            s = s + mask
        if causal:
            s = s.masked_fill(torch.ones(nq, nk, dtype=torch.bool).triu(1), float("-inf"))
        lse = torch.logsumexp(s, dim=-1)
        out = {"q": q, "k": k, "v": v, "dout": do, "o": o.detach(), "lse": lse, "dq": q64.grad, "dk": k64.grad, "dv": v64.grad}
        if bias is not None:
            out["bias"] = bias
        for key, t in out.items():
            tensors[f"{name}.{key}"] = t.float().contiguous()
        names.append(f"{name}:{int(causal)}")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    meta = {"cases": ",".join(names), "torch": torch.__version__, "generator": "tests/golden/gen_attention.py"}
    save_file(tensors, str(OUT), metadata=meta)
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes, {len(tensors)} tensors)")


if __name__ == "__main__":
    main()
