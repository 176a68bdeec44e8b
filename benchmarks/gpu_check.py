"""Ready check of a GPU machine (under 5 minutes on one GPU): is headrecon's device path
fast and right there?

Sections, each on the CPU and on the GPU of the same machine:

1. The layer: ``MorphableModel`` forward at ICT-FaceKit size (26,719 vertices, 100
   identity + 53 expression components, random; no data needed), batch 1 and 64, float32;
   milliseconds per call, the GPU/CPU speed ratio, and the largest difference of the two
   results relative to the largest vertex coordinate (float32: expected below 1e-5).
2. A batched fit of ``--photos`` photos (default 64) as one batch tensor: renders of the
   synthetic default's held-out heads (cycled when there are fewer heads than photos),
   landmarks detected once per render, then :func:`headrecon.fitting.fit` with
   ``device="cuda"``; the same targets fitted on the CPU (``--cpu-photos`` of them, default
   16, to keep the check short), seconds per photo on each and their ratio, and the largest
   difference of the fitted vertices (mm) and landmarks (px) between CPU and GPU on the
   photos both fitted. Tolerance: 0.5 mm / 0.5 px (float32 rounding differs per device and
   the optimiser's steps amplify it; a real device bug moves a fit by centimetres).
3. Reconstruct throughput: :func:`headrecon.reconstruct` (detect, fit, ears, regress) on
   ``--reconstruct`` photos, one after another, ``device="cuda"`` against the CPU; photos
   per second and the ratio; the onnxruntime providers the landmark networks ran on.

Prints ``PASS``/``FAIL`` per equality check and exits 1 when one fails.

Run on a GPU machine (CUDA torch; ``onnxruntime-gpu`` for the networks, see
docs/scale-out.md): ``.venv/bin/python -m benchmarks gpu_check``.
``--cpu-only`` runs every section with the CPU on both sides (a smoke test of the script
where there is no GPU: the ratios are then meaningless).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _time(fn, device: str, repeats: int) -> float:
    """Minimum seconds per call after a warm-up."""
    for _ in range(3):
        fn()
    _sync(device)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        best = min(best, time.perf_counter() - t)
    return best


def layer_section(dev: str, repeats: int) -> bool:
    import torch

    from headrecon import Blendshapes, Model, MorphableModel, PCAModel

    V, K, E = 26_719, 100, 53
    rng = np.random.default_rng(0)
    basis, _ = np.linalg.qr(rng.standard_normal((3 * V, K)))
    shape = PCAModel(rng.standard_normal((V, 3)) * 80, basis, np.linspace(100, 1, K),
                     np.zeros((0, 3)))
    expr = Blendshapes(tuple(f"e{i}" for i in range(E)), rng.standard_normal((E, V, 3)))
    cpu = MorphableModel(Model(shape=shape, expressions=expr))
    gpu = cpu.to(dev)
    ok = True
    with torch.no_grad():
        for b in (1, 64):
            g = torch.Generator().manual_seed(b)
            ident, w = torch.randn(b, K, generator=g), torch.rand(b, E, generator=g)
            ig, wg = ident.to(dev), w.to(dev)
            t_cpu = _time(lambda: cpu(ident, w), "cpu", repeats)  # noqa: B023
            t_gpu = _time(lambda: gpu(ig, wg), dev, repeats)  # noqa: B023
            a, c = cpu(ident, w), gpu(ig, wg).cpu()
            rel = float((a - c).abs().max() / a.abs().max())
            good = rel < 1e-5
            ok &= good
            print(f"layer batch {b}: cpu {1e3 * t_cpu:.3f} ms, {dev} {1e3 * t_gpu:.3f} ms, "
                  f"ratio cpu/{dev} {t_cpu / t_gpu:.2f}; max relative difference {rel:.2e} "
                  f"{'PASS' if good else 'FAIL'} (< 1e-5)")
    return ok


def _targets(n: int, size: int):
    """n FitTargets from renders of the synthetic default's held-out heads."""
    from headrecon.evaluation.reconstruction import synthetic_head_test_set
    from headrecon.fitting import FitTarget
    from headrecon.landmarks import IBUG68
    from headrecon.landmarks2d import landmarks
    from headrecon.render import render_test_views

    tests = synthetic_head_test_set(min(n, 30))
    views = render_test_views(tests, (-20.0, -10.0, 0.0, 10.0, 20.0), size=size)
    base = []
    for v in views:
        faces = landmarks(v.image)
        if faces:
            base.append(FitTarget(np.asarray(faces[0].ibug68, np.float64), image=v.image,
                                  names=IBUG68))
    if not base:
        raise SystemExit("no face found in the renders")
    return [base[i % len(base)] for i in range(n)], views


def fit_section(dev: str, n: int, n_cpu: int, iterations: int, size: int) -> bool:
    from headrecon.fitting import FitConfig, fit
    from headrecon.io import resolve_model

    model = resolve_model("synthetic-head")
    targets, _ = _targets(n, size)
    cfg = FitConfig(iterations=iterations)
    fit(model, targets[:2], config=FitConfig(lm_iterations=2), device=dev)  # warm-up
    t = time.perf_counter()
    res_gpu = fit(model, targets, config=cfg, device=dev)
    _sync(dev)
    t_gpu = (time.perf_counter() - t) / n
    t = time.perf_counter()
    res_cpu = fit(model, targets[:n_cpu], config=cfg, device="cpu")
    t_cpu = (time.perf_counter() - t) / n_cpu
    dv = float(np.abs(res_cpu.vertices - res_gpu.vertices[:n_cpu]).max())
    dl = float(np.abs(res_cpu.landmarks_fitted - res_gpu.landmarks_fitted[:n_cpu]).max())
    good = dv < 0.5 and dl < 0.5
    print(f"batched fit (Levenberg-Marquardt, {iterations} photometric steps, {size} px): "
          f"{dev} {n} photos in one batch "
          f"{t_gpu:.3f} s/photo, cpu {n_cpu} photos in one batch {t_cpu:.3f} s/photo, "
          f"ratio cpu/{dev} {t_cpu / t_gpu:.2f}")
    print(f"fit cpu vs {dev} on {n_cpu} photos: max vertex difference {dv:.3g} mm, max "
          f"landmark difference {dl:.3g} px {'PASS' if good else 'FAIL'} (< 0.5)")
    return good


def reconstruct_section(dev: str, n: int, size: int) -> None:
    from headrecon.io import resolve_model
    from headrecon.landmarks2d import configure_onnx, onnx_providers_in_use
    from headrecon.reconstruct import cached_regressor, reconstruct

    model = resolve_model("synthetic-head")
    reg = cached_regressor(model)
    _, views = _targets(n, size)
    images = [views[i % len(views)].image for i in range(n)]
    rates = {}
    for d in ("cpu", dev):
        configure_onnx(device=d)
        reconstruct(images[0], model, regressor=reg, device=d)  # warm-up, sessions
        t = time.perf_counter()
        for im in images:
            reconstruct(im, model, regressor=reg, device=d)
        rates[d] = n / (time.perf_counter() - t)
    providers = onnx_providers_in_use()
    print(f"reconstruct ({n} photos, one after another): cpu {rates['cpu']:.2f} photos/s, "
          f"{dev} {rates[dev]:.2f} photos/s, ratio {dev}/cpu {rates[dev] / rates['cpu']:.2f}; "
          f"onnxruntime providers used {providers}")
    configure_onnx(device="cpu")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=int, default=64, help="photos in the GPU's fit batch")
    ap.add_argument("--cpu-photos", type=int, default=16, help="photos in the CPU's batch")
    ap.add_argument("--iterations", type=int, default=0,
                    help="photometric steps after the landmark solve (default 0, as the fitter)")
    ap.add_argument("--size", type=int, default=480, help="render size, px")
    ap.add_argument("--reconstruct", type=int, default=8, help="photos reconstructed")
    ap.add_argument("--repeats", type=int, default=50, help="layer timing repeats")
    ap.add_argument("--cpu-only", action="store_true",
                    help="no GPU: run the script with the CPU on both sides")
    args = ap.parse_args()

    import torch

    if args.cpu_only:
        dev = "cpu"
    elif torch.cuda.is_available():
        dev = "cuda"
    else:
        sys.exit(f"gpu_check: expected a CUDA GPU, got none (torch {torch.__version__}, "
                 "cuda available: False); --cpu-only runs the script without one")
    t0 = time.perf_counter()
    import onnxruntime as ort

    gpu = torch.cuda.get_device_name(0) if dev == "cuda" else "none"
    print(f"torch {torch.__version__} (CUDA {torch.version.cuda}), GPU {gpu}, cpus "
          f"{os.cpu_count()}, torch threads {torch.get_num_threads()}; onnxruntime "
          f"{ort.__version__} providers {ort.get_available_providers()}")
    ok = layer_section(dev, args.repeats)
    ok &= fit_section(dev, args.photos, min(args.cpu_photos, args.photos), args.iterations,
                      args.size)
    reconstruct_section(dev, args.reconstruct, args.size)
    print(f"gpu_check: {'PASS' if ok else 'FAIL'} in {time.perf_counter() - t0:.0f} s")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("gpu_check", main))
