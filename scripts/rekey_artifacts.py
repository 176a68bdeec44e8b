"""One-off: move the shipped digest-keyed files into the artifact store, keyed by the
models' declared source ids (issue 32 item 2, issue 38 item 4).

The shipped observation-noise calibrations (``headrecon/data/regression_noise/``) were
named ``<Model.digest()>-<RegressorConfig.key()>[.<detector>].npz``; the digest of the
synthetic default differs between CPUs (this machine: another one than the file names),
so each file is matched to its model by its recorded shape probe, never by the name, and
written to ``headrecon/data/artifacts/noise/`` with a record under the model's source id.
The refined dense maps (``headrecon/data/dense_maps/<digest>[.attention].npz``) likewise
go to ``headrecon/data/artifacts/dense-map/``; a map depends on the mean, the regions and
the iBUG-68 landmarks only, so ICT-FaceKit's is written for the plain import and for the
import with ear landmarks (``headrecon models import`` adds them), both source ids.

Usage::

    python scripts/rekey_artifacts.py [--ict PATH/TO/FaceXModel.tar.xz or folder]
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tarfile
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OLD_NOISE = REPO / "headrecon" / "data" / "regression_noise"
OLD_MAPS = REPO / "headrecon" / "data" / "dense_maps"
SHIPPED = REPO / "headrecon" / "data" / "artifacts"


def _ict(path: Path):
    from headrecon.ears import with_ear_landmarks
    from headrecon.io import load_ict_facekit

    if path.is_file():
        tmp = Path(tempfile.mkdtemp(prefix="ict-"))
        with tarfile.open(path) as tar:
            tar.extractall(tmp, filter="data")
        path = tmp
    plain = load_ict_facekit(path)
    # `headrecon models import ict-facekit` adds the ear landmarks (what reconstruct uses)
    return plain, with_ear_landmarks(plain)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ict", type=Path,
                    default=REPO.parent / "shared" / "data" / "ict-facekit" / "FaceXModel.tar.xz")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from headrecon.artifacts import ArtifactStore
    from headrecon.model import ShapeProbe
    from headrecon.reconstruct import RegressorConfig
    from headrecon.reconstruct.noise import load_noise, store_noise
    from headrecon.synthetic import default_models

    d = default_models()
    ict, ict_ears = _ict(args.ict)
    models = {"synthetic-head": d.head_model, "synthetic-face": d.face_model,
              "ict-facekit": ict, "ict-facekit+ears": ict_ears}
    for name, m in models.items():
        print(f"{name:18s} source id {m.info.source_id}  (digest here {m.digest()})")
    store = ArtifactStore(SHIPPED, read_only=())
    cfg = RegressorConfig()
    moved = []
    for p in sorted(OLD_NOISE.glob("*.npz")):
        noise = load_noise(p)
        if noise.regressor_key != cfg.key():
            raise SystemExit(f"{p}: regressor key {noise.regressor_key} is not "
                             f"RegressorConfig()'s {cfg.key()}")
        hits = [n for n, m in models.items()
                if noise.probe is not None and ShapeProbe.of(m, modes=True).matches(noise.probe)]
        if len(hits) != 1:
            raise SystemExit(f"{p}: its shape probe matches {hits}, expected one model")
        art = store_noise(noise, models[hits[0]], cfg, store=store)
        print(f"noise {p.name} -> {hits[0]} ({noise.detector}): {art.path.relative_to(REPO)}")
        moved.append(p)
    from headrecon.fitting.dense import DenseMap, mean_probe, store_refined_map

    for p in sorted(OLD_MAPS.glob("*.npz")):
        dm = DenseMap.load(p)
        hits = [n for n, m in models.items()
                if dm.probe is not None and mean_probe(m).matches(dm.probe)]
        if not hits or not dm.refined:
            raise SystemExit(f"{p}: its shape probe matches {hits} (refined: {dm.refined})")
        for n in hits:
            art = store_refined_map(dm, models[n], store=store)
            print(f"dense map {p.name} -> {n} ({dm.detector}): {art.path.relative_to(REPO)}")
        moved.append(p)
    for p in moved:
        p.unlink()
    for old in (OLD_NOISE, OLD_MAPS):
        if old.is_dir() and not any(old.iterdir()):
            shutil.rmtree(old)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
