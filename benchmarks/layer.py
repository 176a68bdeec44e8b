"""MorphableModel forward throughput against a bare GEMM of the same shapes.

ICT-FaceKit size (26,719 vertices, 100 identity + 53 expression components), CPU, batch 1
and 64. The model is random with those shapes (no third-party data needed); the bare
baseline is ``torch.matmul(coeffs (B, 153), basis (153, 3V))`` in the same process.

    .venv/bin/python benchmarks/layer.py [--repeats 200]

Prints one line per batch size: ``ratio to bare GEMM (batch B): X`` (>= 0.8 is the target;
1.0 means the layer is as fast as the bare matrix product).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from headrecon import Blendshapes, Model, MorphableModel, PCAModel

V, K, E = 26_719, 100, 53


def build_layer() -> MorphableModel:
    rng = np.random.default_rng(0)
    basis, _ = np.linalg.qr(rng.standard_normal((3 * V, K)))
    shape = PCAModel(rng.standard_normal((V, 3)), basis, np.linspace(100, 1, K), np.zeros((0, 3)))
    expr = Blendshapes(tuple(f"e{i}" for i in range(E)), rng.standard_normal((E, V, 3)))
    return MorphableModel(Model(shape=shape, expressions=expr))


def paired_times(fa, fb, repeats: int) -> tuple[float, float]:
    """Minimum per-call times of two functions, timed alternately after a warm-up.

    Alternating the two and taking the minimum keeps a busy neighbour process from
    favouring either side.
    """
    for _ in range(5):
        fa()
        fb()
    ta, tb = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fa()
        t1 = time.perf_counter()
        fb()
        t2 = time.perf_counter()
        ta.append(t1 - t0)
        tb.append(t2 - t1)
    return float(np.min(ta)), float(np.min(tb))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    torch.set_grad_enabled(False)
    layer = build_layer()
    basis = layer.basis_t.clone()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, V={V}, K={K}, E={E}")
    for b in (1, 64):
        ident = torch.randn(b, K)
        expr = torch.rand(b, E)
        coeffs = torch.cat([ident, expr], 1)
        reps = args.repeats if b == 1 else max(20, args.repeats // 4)
        t_gemm, t_layer = paired_times(
            lambda: torch.matmul(coeffs, basis),  # noqa: B023
            lambda: layer(ident, expr),  # noqa: B023
            reps,
        )
        gflops = 2 * b * (K + E) * 3 * V / t_gemm / 1e9
        print(
            f"batch {b}: layer {1e3 * t_layer:.3f} ms, bare GEMM {1e3 * t_gemm:.3f} ms "
            f"({gflops:.1f} GFLOP/s)"
        )
        print(f"ratio to bare GEMM (batch {b}): {t_gemm / t_layer:.3f}")


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("layer", main))
