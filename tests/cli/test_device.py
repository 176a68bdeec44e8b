"""``--device``: validation, onnxruntime's provider choice, and (with a GPU) CUDA fits that
agree with the CPU's."""

from __future__ import annotations

import json
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from headrecon.cli._common import check_device
from headrecon.errors import InvalidInputError
from headrecon.landmarks2d import _onnx

EXAMPLE = Path(__file__).resolve().parents[2] / "assets" / "example_synthetic.png"
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.fixture
def onnx_defaults():
    saved = dict(_onnx._DEFAULTS)
    yield
    _onnx._DEFAULTS.update(saved)


def test_check_device_names_the_problem():
    assert check_device("cpu") == "cpu"
    with pytest.raises(InvalidInputError, match="expected cpu or cuda"):
        check_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(InvalidInputError, match="expected a CUDA GPU, got none"):
            check_device("cuda")


def test_onnx_providers_follow_the_device(onnx_defaults):
    with_gpu = types.SimpleNamespace(get_available_providers=lambda: [
        "CUDAExecutionProvider", "CPUExecutionProvider"])
    cpu_only = types.SimpleNamespace(get_available_providers=lambda: ["CPUExecutionProvider"])
    _onnx.configure(device="cpu")
    assert _onnx._providers(with_gpu) == ["CPUExecutionProvider"]
    _onnx.configure(device="cuda:0")
    assert _onnx._providers(with_gpu) == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    # onnxruntime without its CUDA provider (the CPU wheel): the CPU, not an error
    assert _onnx._providers(cpu_only) == ["CPUExecutionProvider"]
    with pytest.raises(InvalidInputError, match="device"):
        _onnx.configure(device="mps")


def test_configured_threads_apply_where_a_caller_asks_for_the_default(onnx_defaults,
                                                                     landmark_cache):
    from headrecon.landmarks2d import find_landmark_models

    path = find_landmark_models(landmark_cache).detector
    _onnx.configure(threads=1)
    assert _onnx.session(path) is _onnx.session(path, 1)
    assert _onnx.session(path, 2) is not _onnx.session(path, 1)


@needs_cuda
def test_fit_cli_on_cuda_agrees_with_the_cpu(tmp_path, landmark_cache):
    from headrecon.cli.main import main
    from headrecon.io import save_model
    from tests.fitting._face import face_model

    model = tmp_path / "face.npz"
    save_model(face_model(rows=30, cols=34, n_identity=6), model)
    res = {}
    for dev in ("cpu", "cuda"):
        out = tmp_path / dev
        assert main(["fit", str(EXAMPLE), "--model", str(model), "-o", str(out),
                     "--set", "iterations=10", "--no-overlay", "--device", dev, "--cache-dir",
                     str(landmark_cache)]) == 0
        res[dev] = json.loads((out / "fit.json").read_text())
    # float32 on two devices: rounding differs, 10 steps keep it far below a real error
    np.testing.assert_allclose(res["cuda"]["landmarks"]["fitted_px"],
                               res["cpu"]["landmarks"]["fitted_px"], atol=0.5)


@needs_cuda
@pytest.mark.render
def test_reconstruct_on_cuda_agrees_with_the_cpu(landmark_cache):
    from headrecon.fitting import FitConfig
    from headrecon.io import resolve_model
    from headrecon.reconstruct import cached_regressor, reconstruct

    model = resolve_model("synthetic-head")
    reg = cached_regressor(model)
    kw = dict(regressor=reg, cache=landmark_cache, fit_config=FitConfig(iterations=10))
    a = reconstruct(EXAMPLE, model, **kw)
    b = reconstruct(EXAMPLE, model, device="cuda", **kw)
    assert np.abs(a.head.vertices - b.head.vertices).max() < 0.5  # mm, as above


def test_gpu_check_script_runs_with_the_cpu_on_both_sides():
    """``benchmarks/gpu_check.py --cpu-only``: the GPU machine's ready check runs end to end
    (it had rotted once: an import moved while no GPU was there to run it)."""
    import os
    import subprocess
    import sys

    repo = EXAMPLE.parents[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": "egl"}
    out = subprocess.run(
        [sys.executable, "benchmarks/gpu_check.py", "--cpu-only", "--photos", "2",
         "--cpu-photos", "1", "--reconstruct", "1", "--repeats", "1", "--size", "320"],
        cwd=repo, env=env, capture_output=True, text=True, timeout=600,
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "gpu_check: PASS" in out.stdout
    assert out.stdout.count("PASS") >= 4  # two layer batches, the fit, the total


def test_public_onnx_settings_are_the_sessions_ones():
    """``headrecon.landmarks2d.configure_onnx`` is the module's ``configure``; no sessions
    yet in a fresh process means no providers in use."""
    import subprocess
    import sys

    from headrecon.landmarks2d import configure_onnx, onnx_providers_in_use

    assert configure_onnx is _onnx.configure
    assert onnx_providers_in_use() == sorted({p for s in _onnx._SESSIONS.values()
                                              for p in s.get_providers()})
    out = subprocess.run([sys.executable, "-c", "from headrecon.landmarks2d import "
                          "onnx_providers_in_use as f; print(f())"], capture_output=True,
                         text=True, check=True).stdout
    assert out.strip() == "[]"
