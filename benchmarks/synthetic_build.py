"""Time the embedded synthetic default: cold build (empty cache) and warm load.

Run: ``.venv/bin/python benchmarks/synthetic_build.py``. Prints seconds; the cold
build must stay under 60 s on 2 CPU cores (issue 3). Each measurement runs in a fresh
process so that in-process template caches do not flatter the warm load.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
from headrecon.synthetic import default_models
t1 = time.perf_counter()
r = default_models(sys.argv[1], rebuild=sys.argv[2] == "cold")
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "call_s": t2 - t1, "build_s": r.build_seconds,
                  "head_vertices": r.head_model.n_vertices,
                  "face_vertices": r.face_model.n_vertices,
                  "head_components": r.head_model.shape.n_components,
                  "face_components": r.face_model.shape.n_components}))
"""


def run(cache: str, mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, cache, mode], check=True,
                         capture_output=True, text=True, env=dict(os.environ))
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()  # --help
    with tempfile.TemporaryDirectory() as cache:
        cold = run(cache, "cold")
        warm = run(cache, "warm")
    print(f"cold build: {cold['call_s']:.2f} s (import {cold['import_s']:.2f} s); "
          f"warm load: {warm['call_s']:.3f} s (import {warm['import_s']:.2f} s); "
          f"cpu count {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}")
    print(json.dumps({"cold": cold, "warm": warm}, indent=1))


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("synthetic_build", main))
