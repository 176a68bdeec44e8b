"""Write ``headrecon/data/mediapipe/canonical_face_mesh.npz`` from MediaPipe's files.

MediaPipe's canonical face mesh (Apache-2.0, ``mediapipe/modules/face_geometry/data/``,
copyright The MediaPipe Authors) in face-mesh landmark order, read from
``geometry_pipeline_metadata_landmarks.pbtxt`` by :mod:`headrecon.io.mediapipe` (the OBJ of
that folder is not in landmark order, see there). Stored: ``vertices`` (468, 3) float64
mm, ``faces`` (898, 3) int64, ``uv`` (468, 2), and a JSON ``meta``.

Run: ``.venv/bin/python scripts/make_canonical_face_mesh.py ../shared/data/mediapipe``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's headrecon, not an installed one

from headrecon.atomic import atomic_path  # noqa: E402
from headrecon.io.mediapipe import CANONICAL_PBTXT, read_canonical_face_mesh  # noqa: E402

OUT = REPO / "headrecon" / "data" / "mediapipe"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folder", help="MediaPipe's face_geometry/data folder (with the pbtxt)")
    args = ap.parse_args()
    mesh = read_canonical_face_mesh(args.folder)
    meta = {"source": f"MediaPipe face_geometry/data/{CANONICAL_PBTXT}",
            "licence": "Apache-2.0, copyright The MediaPipe Authors",
            "units": "mm (the source's cm x 10)",
            "frame": "+y up, +z towards the viewer, x towards the subject's left",
            "order": "vertex i is face-mesh landmark i"}
    OUT.mkdir(parents=True, exist_ok=True)
    with atomic_path(OUT / "canonical_face_mesh.npz", suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, vertices=mesh.vertices, faces=mesh.faces, uv=mesh.uv,
                                meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    lic = Path(args.folder) / "LICENSE"
    if lic.exists():
        shutil.copyfile(lic, OUT / "LICENSE")
    print(f"wrote {OUT / 'canonical_face_mesh.npz'} ({mesh.n_vertices} vertices, "
          f"{mesh.n_faces} faces)")


if __name__ == "__main__":
    main()
