"""CPU peer of bench/benches/attention.rs: PyTorch `scaled_dot_product_attention` on the
CPU for (batch, heads, queries, keys, head_dim), float32, forward and forward+backward
(autograd, gradients of Q, K and V).

Prints `torch_fwd_ms X`, `torch_fwdbwd_ms Y` and `torch_bwd_ms Y-X` (medians of a few
runs after a warm-up) and `torch_threads N`. Usage: python3 attention.py B H NQ NK D
"""
import sys
import time

import torch
import torch.nn.functional as F


def median_ms(fn, reps):
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    ts.sort()
    return ts[len(ts) // 2]


b, h, nq, nk, d = (int(v) for v in sys.argv[1:6])
reps = int(sys.argv[6]) if len(sys.argv) > 6 else 3
torch.manual_seed(0)
q = torch.randn(b, h, nq, d, requires_grad=True)
k = torch.randn(b, h, nk, d, requires_grad=True)
v = torch.randn(b, h, nk, d, requires_grad=True)
do = torch.randn(b, h, nq, d)


def fwd():
    with torch.no_grad():
        F.scaled_dot_product_attention(q, k, v)


def fwdbwd():
    q.grad = k.grad = v.grad = None
    o = F.scaled_dot_product_attention(q, k, v)
    o.backward(do)


f = median_ms(fwd, reps)
fb = median_ms(fwdbwd, reps)
print("torch_threads", torch.get_num_threads())
print("torch_fwd_ms", f)
print("torch_fwdbwd_ms", fb)
print("torch_bwd_ms", fb - f)
