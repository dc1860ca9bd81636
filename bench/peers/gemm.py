"""CPU peer of bench/benches/gemm.rs: time M×N×K float32 matmul in numpy and PyTorch.

Prints `numpy_ms X` and `torch_ms Y` (median of 5 after a warm-up); a missing package
is skipped. Usage: python3 gemm.py M N K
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


m, n, k = (int(v) for v in sys.argv[1:4])
try:
    import numpy as np

    a = np.random.rand(m, k).astype(np.float32)
    b = np.random.rand(k, n).astype(np.float32)
    print("numpy_ms", median_ms(lambda: a @ b))
except ImportError:
    pass
try:
    import torch

    a = torch.rand(m, k)
    b = torch.rand(k, n)
    print("torch_ms", median_ms(lambda: a @ b))
except ImportError:
    pass
