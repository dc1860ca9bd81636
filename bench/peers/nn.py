"""CPU peer of bench/benches/nn.rs: PyTorch (float32, CPU) for the same shapes.

Prints `key milliseconds` lines (median of 5 after a warm-up):
  conv_fwd_ms, conv_bwd_ms   3x3 conv, stride 1, pad 1: forward and input gradient
  conv_s2_bwd_ms             3x3 conv, stride 2, pad 1: input gradient
  gn_fwd_ms, gn_bwd_ms       GroupNorm(32) forward and input gradient
Usage: python3 nn.py N C H W
"""
import sys
import time


def median_ms(fn, reps=5):
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    ts.sort()
    return ts[len(ts) // 2]


n, c, h, w = (int(v) for v in sys.argv[1:5])
try:
    import torch
    import torch.nn.functional as F
except ImportError:
    sys.exit(0)

torch.set_grad_enabled(False)
x = torch.rand(n, c, h, w)
wt = torch.rand(c, c, 3, 3)
b = torch.rand(c)
dy = torch.rand(n, c, h, w)
print("conv_fwd_ms", median_ms(lambda: F.conv2d(x, wt, b, padding=1)))
print("conv_bwd_ms", median_ms(lambda: torch.nn.grad.conv2d_input(x.shape, wt, dy, padding=1)))
dy2 = torch.rand(n, c, (h + 1) // 2, (w + 1) // 2)
print("conv_s2_bwd_ms", median_ms(lambda: torch.nn.grad.conv2d_input(x.shape, wt, dy2, stride=2, padding=1)))
gamma = torch.rand(c)
beta = torch.rand(c)
print("gn_fwd_ms", median_ms(lambda: F.group_norm(x, 32, gamma, beta, 1e-5)))


def gn_bwd():
    with torch.enable_grad():
        xx = x.detach().requires_grad_(True)
        y = F.group_norm(xx, 32, gamma, beta, 1e-5)
        torch.autograd.grad(y, xx, dy)


# autograd's backward includes one recomputed forward; report it as measured.
print("gn_fwdbwd_ms", median_ms(gn_bwd))
