"""eos-py's side of benchmarks/formats_peers.py (executed inside the eos-py 1.5.0 venv).

Usage::

    python _eos_formats_runner.py load MODEL.bin COEFFS.npy OUT.npz
    python _eos_formats_runner.py save ARRAYS.npz MODEL.bin

``load``: ``eos.morphablemodel.load_model`` reads MODEL.bin (written by headrecon); OUT.npz
gets what eos-py returns: mean, orthonormal basis, eigenvalues, triangles, the expression
blendshapes (names in ``expression_names.json`` inside the npz as bytes), landmark
definitions, texture coordinates and triangles, and eos's own ``draw_sample`` of the
shape model for the coefficient rows of COEFFS.npy (N, K).

``save``: builds a ``MorphableModel`` from ARRAYS.npz (mean, basis, eigenvalues,
triangles, optional blendshapes / texture coordinates / landmarks) with eos-py's
constructors and writes it with ``eos.morphablemodel.save_model``: a file written by
eos itself, for headrecon's reader.

Not part of the package; only eos and numpy are imported.
"""

import json
import sys

import eos
import numpy as np

mm = eos.morphablemodel


def _load(path, coeffs_path, out):
    m = mm.load_model(path)
    s = m.get_shape_model()
    coeffs = np.load(coeffs_path)
    samples = np.stack([np.asarray(s.draw_sample(list(map(float, c)))).reshape(-1)
                        for c in coeffs]) if len(coeffs) else np.zeros((0, 0))
    arrays = {
        "mean": np.asarray(s.get_mean()),
        "basis": np.asarray(s.get_orthonormal_pca_basis()),
        "rescaled_basis": np.asarray(s.get_rescaled_pca_basis()),
        "eigenvalues": np.asarray(s.get_eigenvalues()),
        "triangles": np.asarray(s.get_triangle_list(), dtype=np.int64).reshape(-1, 3),
        "samples": samples,
        "texture_coordinates": np.asarray(m.get_texture_coordinates(), np.float64).reshape(-1, 2),
        "texture_triangles": np.asarray(m.get_texture_triangle_indices(), np.int64).reshape(-1, 3),
        "has_color_model": np.asarray(m.has_color_model()),
    }
    meta = {"expression_type": str(m.get_expression_model_type()), "expression_names": [],
            "landmarks": m.get_landmark_definitions()}
    if m.has_separate_expression_model():
        bs = m.get_expression_model()
        meta["expression_names"] = [b.name for b in bs]
        arrays["expressions"] = np.stack([np.asarray(b.deformation).reshape(-1) for b in bs])
    arrays["meta.json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(out, **arrays)


def _save(src, path):
    d = np.load(src)
    meta = json.loads(bytes(d["meta.json"]).decode())
    shape = mm.PcaModel(d["mean"].astype(np.float32), d["basis"].astype(np.float32),
                        d["eigenvalues"].astype(np.float32), d["triangles"].tolist())
    tc = d["texture_coordinates"].tolist() if "texture_coordinates" in d else []
    lms = meta.get("landmarks")
    if "expressions" in d:
        bs = [mm.Blendshape(n, e.astype(np.float32))
              for n, e in zip(meta["expression_names"], d["expressions"], strict=True)]
        model = mm.MorphableModel(shape, bs, color_model=mm.PcaModel(),
                                  vertex_definitions=lms, texture_coordinates=tc)
    else:
        model = mm.MorphableModel(shape, mm.PcaModel(), vertex_definitions=lms,
                                  texture_coordinates=tc)
    mm.save_model(model, path)


if __name__ == "__main__":
    if sys.argv[1] == "load":
        _load(*sys.argv[2:5])
    elif sys.argv[1] == "save":
        _save(*sys.argv[2:4])
    else:
        raise SystemExit(f"usage: {sys.argv[0]} load|save ...")
