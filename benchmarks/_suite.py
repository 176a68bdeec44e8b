"""The benchmarks as a suite: one registry of every benchmark in this folder.

``python -m benchmarks`` lists it, ``python -m benchmarks NAME [ARGS...]`` runs one with
:func:`environment` (``benchmarks/__main__.py``), and ``benchmarks/README.md``'s index is
:func:`readme_table` (``tests/benchmarks/test_suite.py`` keeps the two, and the files in
this folder, the same). ``docs``: the page section that quotes the benchmark's figures;
its runs (command, date, commit, machine) are in ``benchmarks/results/NAME.md``. Run times
are the ones those report for the documented command on the shared 2-core machine; "not
measured" where they give none.

Not part of the package; only the standard library is imported.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

__all__ = ["BENCHMARKS", "Benchmark", "HERE", "PRIVATE", "REPO", "by_name", "environment",
           "readme_table"]

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
#: Helper modules beside the benchmarks (imported by them or run inside a comparison
#: venv), not benchmarks.
PRIVATE = ("__init__", "__main__", "_data", "_envs", "_eos_formats_runner", "_eos_runner",
           "_fitconfig", "_memory", "_results", "_suite")
#: Thread-count variables set (to the benchmark's ``threads``) where the user has not.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True, kw_only=True)
class Benchmark:
    """One benchmark: ``benchmarks/NAME.py``.

    ``command``: the arguments of the documented run (after ``python -m benchmarks
    NAME``); ``docs``: the page (and section or table) its figures feed; ``runtime``: the
    wall time the docs report for that run; ``threads``: the BLAS/OpenMP thread count it
    runs with unless the user set one (None: left to the libraries' defaults).
    """

    name: str
    measures: str
    command: str = ""
    docs: str = ""
    runtime: str = "not measured"
    threads: int | None = 1

    @property
    def path(self) -> Path:
        return HERE / f"{self.name}.py"

    @property
    def run(self) -> str:
        return f"python -m benchmarks {self.name} {self.command}".rstrip()


BENCHMARKS: tuple[Benchmark, ...] = (
    Benchmark(name="batch",
              measures="batch reconstruction on Ray: throughput, memory per worker, a "
              "two-node cluster, faults, parallel `evaluate reconstruction`",
              command="--views 10 --frl 100 --eval-heads 8 --fault-photos 10",
              docs="docs/scale-out.md, Results",
              runtime="not measured (Ray start 7.3 s; per-section figures only)"),
    Benchmark(name="build_scale",
              measures="peak memory and time of `headrecon models build` over 2,000 "
              "ICT-size meshes, streaming against in-memory",
              docs="docs/build.md, Results: 2,000 ICT-size meshes",
              runtime="972 s for the 2,000-mesh streaming build (the meshes written in "
                      "115 s; the 125/250-mesh builds on top)"),
    Benchmark(name="combine",
              measures="time and peak memory of CFHM-GP and one CFHM-reg stage on the "
                       "full ICT template",
              docs="docs/evaluation.md, Benchmarks"),
    Benchmark(name="complete",
              measures="`headrecon complete` on face meshes of held-out synthetic heads "
                       "(MediaPipe mesh, a Surrey fit, an exact face, a raw scan): head error "
                       "against the mean head's and `reconstruct`'s, the kept face",
              command="--heads 5 --sfm ../shared/data/sfm",
              docs="docs/reconstruction.md, Completing a head from another tool's face mesh",
              threads=2,
              runtime="127 s with the input-noise calibrations stored (measuring them first: "
                      "63 s MediaPipe, 106 s Surrey fits)"),
    Benchmark(name="combine_real",
              measures="CFHM-reg/GP/ref on ICT-FaceKit skin + SFM: build time, memory, "
                       "generalization; `--save-models` for the evaluations",
              command="--n-scans 16 --save-models DIR",
              docs="docs/reconstruction.md, Results (real models); docs/evaluation.md",
              runtime="276 s (2026-12-13); 414 s (later run, same command)"),
    Benchmark(name="combine_synthetic",
              measures="the paper's intrinsic evaluation (Sec. 4, Fig. 5) of the "
                       "combinations on the synthetic default",
              command="--n-scans 100 --samples 5000",
              docs="docs/evaluation.md, Results",
              runtime="1,276 s; 1,075 s on a quiet machine"),
    Benchmark(name="detection_yaw",
              measures="face detection rate and iBUG-68 error by head yaw, per detector",
              command="--heads 5 --mediapipe",
              docs="docs/landmarks.md, Detection rate by yaw",
              runtime="4 min 41 s with `--mediapipe`; 60 s without"),
    Benchmark(name="ears",
              measures="ear landmark accuracy: 2D detection and 3D lifting on renders, "
                       "2D on FRL photos",
              command="--model synthetic-head --heads 6",
              docs="docs/ears.md, Accuracy"),
    Benchmark(name="fit",
              measures="seconds per image of the fitter on ICT-FaceKit, FRL photos",
              command="--photos 10 --threads 1",
              docs="docs/fitting.md, Results (Speed)"),
    Benchmark(name="fit_frl",
              measures="held-out FRL London points from fitted SFM meshes: headrecon's "
                       "fitter against eos 1.5.0",
              command="--landmarks ibug68",
              docs="docs/fitting.md, Results (FRL London vs eos 1.5.0)"),
    Benchmark(name="fit_renders",
              measures="fitting accuracy (pose, face shape) on renders with known "
                       "parameters",
              command="--heads 2",
              docs="docs/fitting.md, Results (Renders with known parameters)"),
    Benchmark(name="formats_peers",
              measures="eos .bin files through eos-py 1.5.0 itself, both directions",
              docs="docs/formats.md, Results"),
    Benchmark(name="gpu_check",
              measures="ready check of a GPU machine: layer, batched fit and reconstruct "
                       "on CPU and GPU, PASS/FAIL",
              docs="docs/scale-out.md, Devices",
              runtime="not measured (written to stay under 5 min on one GPU)",
              threads=None),
    Benchmark(name="hybrid_test_heads",
              measures="writes test heads in no model's span (ICT cranium + SFM face) "
                       "for `evaluate reconstruction`",
              command="--head-model DIR/ict-skin.npz --out HYB",
              docs="docs/reconstruction.md, Results (real models)",
              runtime="62 s; 68 s (later run)"),
    Benchmark(name="landmarks",
              measures="milliseconds per photo on the CPU: face detection + 468-point mesh",
              command="--photos 5",
              docs="docs/landmarks.md, Second and mirrored pass (Cost)"),
    Benchmark(name="landmarks_frl_accuracy",
              measures="landmark accuracy on the FRL London photos against their "
                       "hand-placed points",
              docs="docs/landmarks.md, Accuracy and speed on the FRL London photos"),
    Benchmark(name="landmarks_vs_mediapipe",
              measures="agreement of the converted networks with MediaPipe 0.10.21's own",
              docs="docs/landmarks.md, Agreement with MediaPipe"),
    Benchmark(name="layer",
              measures="MorphableModel forward throughput against a bare GEMM of the "
                       "same shapes (ICT-FaceKit size)",
              command="--repeats 200",
              docs="benchmarks/results/layer.md (no docs table)"),
    Benchmark(name="nricp",
              measures="headrecon's optimal-step NICP against trimesh's `nricp_amberg`",
              command="--size medium",
              docs="docs/nricp.md, Results",
              runtime="trimesh 8.33 s + headrecon 3.74 s (load 3.4)"),
    Benchmark(name="prepare",
              measures="`models prepare` on stand-ins built from ICT-FaceKit (LYHM head, LSFM "
                       "face, new topologies, no annotations): landmark error against the "
                       "truth, region overlap, wall time, per reference",
              docs="benchmarks/results/prepare.md, docs/guide/own-model.md",
              command="--calibrate",
              runtime="90–186 s per prepare with its dense map and regressor, 561–675 s "
                      "for a head with --calibrate; 29 min for the whole run (shared 2 "
                      "cores, load 3)"),
    Benchmark(name="raw_scans",
              measures="raw scans end to end: registration error, failure detection, "
                       "throughput, models from registrations",
              command="--n 10 --broken 8 --calib-n 16 --skip timing,ict --out /tmp/s4bench",
              docs="docs/scans.md, Results",
              runtime="8.8 min (synthetic); 18.3 min (ICT-FaceKit run)"),
    Benchmark(name="reconstruct",
              measures="seconds per image of the whole pipeline: detect, fit, ears, "
                       "regress",
              command="--threads 1 --views 10",
              docs="docs/reconstruction.md, Results (Speed)"),
    Benchmark(name="reconstruct_frl",
              measures="full heads from the FRL London photos: how many reconstruct, "
                       "outline and ear errors",
              command="--models synthetic-head",
              docs="docs/reconstruction.md, Results (FRL London photos)"),
    Benchmark(name="regression_noise",
              measures="builds the regressor's observation-noise calibration and checks "
                       "its coverage on held-out renders",
              command="-o OUT --write package",
              docs="docs/reconstruction.md, Results (the shipped noise calibrations)",
              runtime="149-350 s per model (attention mesh 213 s); about 40 min with "
                      "`--photometric`"),
    Benchmark(name="render",
              measures="offscreen rendering frames per second, 26,719-vertex head, "
                       "640×480",
              command="--frames 30"),
    Benchmark(name="scan_landmarks",
              measures="3D landmark error of `headrecon.render.scan_landmarks` on scans "
                       "with ground truth",
              command="--n 6",
              docs="docs/scans.md, Landmarks alone"),
    Benchmark(name="synthetic_build",
              measures="the embedded synthetic default: cold build and warm load "
                       "(target < 60 s cold)"),
)


def by_name(name: str) -> Benchmark | None:
    """The registered benchmark ``name`` (None when there is none)."""
    return next((b for b in BENCHMARKS if b.name == name), None)


def environment(bench: Benchmark, base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment ``bench`` runs in: ``base`` (default: this process's), plus each
    of :data:`THREAD_VARS` at ``bench.threads`` where unset, ``PYOPENGL_PLATFORM=egl``
    where unset (offscreen rendering without a display), and this checkout first on
    ``PYTHONPATH`` (a benchmark runs as a script, so otherwise an installed headrecon
    would be imported rather than this checkout's)."""
    env = dict(os.environ if base is None else base)
    if bench.threads is not None:
        for v in THREAD_VARS:
            env.setdefault(v, str(bench.threads))
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    rest = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p and p != str(REPO)]
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *rest])
    return env


def readme_table() -> str:
    """The index table of ``benchmarks/README.md`` (Markdown)."""
    rows = ["| benchmark | what it measures | command | feeds | run time (2-core machine) |",
            "|---|---|---|---|---|"]
    for b in BENCHMARKS:
        rows.append(f"| `{b.name}` | {b.measures} | `{b.run}` | {b.docs or '—'} | "
                    f"{b.runtime} |")
    return "\n".join(rows) + "\n"
