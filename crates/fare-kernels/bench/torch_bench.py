"""PyTorch (CPU) reference timings for the shapes of `cargo run --release -p fare-kernels --example bench`.

Usage: /work/venv/bin/python crates/fare-kernels/bench/torch_bench.py [--quick]

Per case: wall median/best with 2 intra-op threads, and the median thread-CPU time of one call
with 1 thread (robust to other processes on a shared machine), the same metrics the Rust bench
prints.
"""
import sys
import time

import torch
import torch.nn.functional as F

QUICK = "--quick" in sys.argv
BUDGET = 0.1 if QUICK else 0.4


def sample(f, clock):
    for _ in range(3):
        f()
    ts = []
    start = time.perf_counter()
    while (time.perf_counter() - start < BUDGET or len(ts) < 5) and len(ts) < 400:
        t = clock()
        f()
        ts.append((clock() - t) * 1e3)
    ts.sort()
    return ts[len(ts) // 2], ts[0]


def measure(f):
    torch.set_num_threads(2)
    wall = sample(f, time.perf_counter)
    torch.set_num_threads(1)
    cpu1 = sample(f, time.thread_time)[0]
    torch.set_num_threads(2)
    return wall, cpu1


def row(name, m, flops=None):
    (med, best), cpu1 = m
    s = f"{name:<46} wall med {med:8.3f} best {best:8.3f} | 1-thread cpu {cpu1:8.3f} ms"
    if flops:
        s += f" | {flops / best / 1e6:6.1f} GF/s best wall, {flops / cpu1 / 1e6:6.1f} GF/s/core"
    print(s)


def main():
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    a = torch.randn(1024, 1024)
    b = torch.randn(1024, 1024)
    row("peak: matmul 1024^3", measure(lambda: a @ b), 2 * 1024**3)

    print("\n-- elementwise / rows (2 x 240 tokens) --")
    x = torch.randn(480, 1024)
    row("gelu_tanh 480x1024", measure(lambda: F.gelu(x, approximate="tanh")))
    row("silu 480x1024", measure(lambda: F.silu(x)))
    x = torch.randn(480, 256)
    sh, sc = torch.randn(256), torch.randn(256)
    row("layer_norm + modulate 480x256", measure(lambda: F.layer_norm(x, (256,), eps=1e-6) * (1 + sc) + sh))
    w = torch.randn(256)
    row("rms_norm 480x256", measure(lambda: F.rms_norm(x, (256,), w, eps=1e-6)))

    print("\n-- linear (x [m,k] * W^T [k,n] + b) --")
    for m, k, n in [(480, 256, 256), (480, 256, 768), (480, 256, 1024), (480, 256, 1536), (480, 1024, 256), (64, 256, 1024)]:
        xx, ww, bb = torch.randn(m, k), torch.randn(n, k), torch.randn(n)
        row(f"linear {m}x{k} * {k}x{n}", measure(lambda: F.linear(xx, ww, bb)), 2 * m * k * n)

    print("\n-- attention SDPA (2 heads x 128) --")
    for bsz, q, kv in [(1, 240, 1056), (2, 240, 1056), (1, 32, 1056), (1, 240, 9792), (1, 32, 9792), (1, 240, 64), (2, 240, 64)]:
        Q, K, V = torch.randn(bsz, 2, q, 128), torch.randn(bsz, 2, kv, 128), torch.randn(bsz, 2, kv, 128)
        row(f"sdpa b{bsz} q{q} k{kv}", measure(lambda: F.scaled_dot_product_attention(Q, K, V)), bsz * 4 * q * kv * 128 * 2)


if __name__ == "__main__":
    with torch.no_grad():
        main()
