"""Build the regressor's observation-noise calibration on renders and check its per-vertex
uncertainty on held-out renders (DESIGN.md, "Regression with observation noise").

The calibration is the package's (:func:`headrecon.reconstruct.calibrate.calibrate_noise`,
what ``headrecon models calibrate`` runs: ``--calibration-views`` heads from
``--calibration-seed``, each view checkpointed so a killed run resumes), written to the
artifact store (kind ``noise``, keyed by the model's source id, the regressor config and
the fits' key): ``<cache>/artifacts/noise/`` or, with ``--write package``,
``headrecon/data/artifacts/noise/`` (the synthetic default's and ICT-FaceKit's ship
there). A calibration the store already has is reused as it is (delete its file to measure
it again). This program adds the check: held-out heads (for the synthetic default, new
individuals of its population; for another model, its own random samples), drawn from
``--heldout-seed``, each rendered once (yaw cycling through ``--yaws``,
:func:`headrecon.render.render_test_views`), fitted (dense landmarks) and its ears lifted
as ``headrecon reconstruct`` does (:func:`headrecon.reconstruct.noise.observe_views`).
The held-out views give the coverage table (3D, in correspondence on the model's
template, model frame; χ²₃ quantiles), per region, for every observation and for the noise-free
conditional, and a reliability plot. Two measures: ``mah`` — the squared 3D Mahalanobis
distance of the true vertex under the predicted 3x3 covariance against the χ²₃ quantiles
of 68.3 % / 95.4 % (what the calibration targets); ``iso`` — the same with an isotropic
covariance ``std_mm²/3 · I`` (the written per-vertex ``std_mm``); ``ball`` — the 3D
distance against the written radii ``radius_mm`` of the 1σ / 2σ balls of the same 3x3
covariance (:func:`headrecon.reconstruct.noise.ball_radii`, the distance reading).

Run: ``.venv/bin/python -m benchmarks regression_noise
[--model synthetic-head] [--calibration-views 240] [--heldout-heads 30] [-o OUT]
[--write cache|package] [--reuse] [--heads-from MODEL] [--landmarker mesh|attention]
[--ear-refit-sigma S] [--observe-only]``
(``--reuse``: the held-out observations saved in OUT by an earlier run, refused if their
record — ``*_obs*.npz.json``: model, heads, seed, views, fits — differs from this run's;
``--heads-from``: both sets are random samples of MODEL, a model on the same template —
for a combined model, the head model it was built from, so that the noise includes what
the combined model's span cannot express). Writes
``OUT/coverage.json``, ``OUT/reliability.png``, ``OUT/heldout_obs*.npz``.

Heads per set: ``--calibration-views`` from ``--calibration-seed`` (default 240 views,
:data:`headrecon.reconstruct.calibrate.DEFAULT_VIEWS`; until 2026-12-25 four seeds of 60
heads, rendered with one generator per seed, so those views differ from the package's),
``--heldout-heads`` from each ``--heldout-seed`` (default eight: 240 views). A view's error
is shared by the vertices of a region, so a region's coverage is nearly the share of views
whose region lies inside (each view mostly 0 or 100 %): the sampling spread is that of a
binomial over views, not vertices — about 7 points at 1σ and 3 at 2σ for 30 views
(docs/reconstruction.md) — which the 5-point target cannot be read against with 30 views,
and which left the 60-view calibration's 2σ level resting on its 3 tail views. Measured over
eight 30-view sets, a region's 1σ share spreads by 4–9 points (one standard deviation),
1.5–3 points on 240 views: on the earlier default of 120 held-out views, regions of well-
calibrated models fell outside the 5-point band (ICT skin cranium 63.6 % on 120 views, 67.7
% on 240).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _heads(model, n: int, seed: int, cache, source=None):
    """(HeadTestSet to render, (n, V, 3) truth on the model's template); with ``source``
    (a model on the same template), that model's random samples."""
    if source is not None:
        from headrecon.evaluation.reconstruction import model_sample_test_set

        if source.n_vertices != model.n_vertices:
            raise SystemExit(f"--heads-from {source.info.name}: {source.n_vertices} vertices, "
                             f"expected {model.n_vertices} (the model's template)")
        t = model_sample_test_set(source, n, seed)
        return t, np.stack([m.vertices for m in t.meshes])
    from headrecon.evaluation.reconstruction import EVAL_REGIONS, HeadTestSet
    from headrecon.evaluation.testsets import synthetic_template_of
    from headrecon.rng import make_generator
    from headrecon.synthetic import default_models, get_template, sample_individuals

    try:
        name, _ = synthetic_template_of(model)
    except Exception:  # noqa: BLE001 - not a synthetic model: use its own samples
        name = None
    if name is None:
        from headrecon.evaluation.reconstruction import model_sample_test_set

        t = model_sample_test_set(model, n, seed)
        return t, np.stack([m.vertices for m in t.meshes])
    d = default_models(cache)
    ind = sample_individuals(n, make_generator(seed))
    t = get_template("test")
    meshes = tuple(d.population.mesh(ind.latents[i], "test", seed=int(ind.seeds[i]))
                   for i in range(n))
    truth = np.stack([d.population.mesh(ind.latents[i], name, seed=int(ind.seeds[i])).vertices
                      for i in range(n)])
    tests = HeadTestSet(meshes=meshes, landmarks=t.landmarks,
                        regions={r: np.asarray(t.regions[r]) for r in EVAL_REGIONS
                                 if r in t.regions},
                        names=tuple(f"pop{seed}-{i:03d}" for i in range(n)),
                        source=f"{n} population individuals (seed {seed})")
    return tests, truth


def _observe(model, reg, n, seed, yaws, size, cache, path: Path, reuse: bool, source=None,
             landmarker_config=None, refit_sigma=None, fit_config=None):
    """The views of ``n`` heads from ``seed``, fitted and saved in ``path``, with what they
    were (model, heads, fits) beside it in ``<path>.json``; ``reuse`` reads them back,
    refusing a file saved for something else (a file without its record, written before
    2026-12-24, is read with a warning)."""
    from tqdm import tqdm

    from headrecon.atomic import atomic_write_text
    from headrecon.reconstruct.noise import (
        load_observations,
        observation_key,
        observe_views,
        save_observations,
    )
    from headrecon.render import render_test_views

    record = {"model": model.digest(), "heads_from": None if source is None else source.digest(),
              "heads": n, "seed": seed, "yaws": list(yaws), "size": size,
              "fits": observation_key(landmarker_config, fit_config),
              "ear_refit_sigma": refit_sigma}
    side = path.with_name(path.name + ".json")
    if reuse and path.exists():
        if not side.exists():
            print(f"warning: {path}: no record of what these views are ({side.name}); "
                  "reused as they are")
        else:
            saved = json.loads(side.read_text())
            diff = {k: (saved.get(k), v) for k, v in record.items() if saved.get(k) != v}
            if diff:
                raise SystemExit(f"--reuse: {path} holds other views than this run asks "
                                 f"for (saved, asked): {diff}; use another -o")
        return load_observations(path)
    tests, truth = _heads(model, n, seed, cache, source)
    views = render_test_views(tests, yaws, size=size, seed=seed)
    with tqdm(total=len(views), desc=f"fitting {path.stem}") as bar:
        obs = observe_views(model, reg, views, truth, cache=cache, fit_config=fit_config,
                            landmarker_config=landmarker_config, refit_sigma=refit_sigma,
                            progress=lambda d, t: bar.update(1))
    save_observations(obs, path)
    atomic_write_text(side, json.dumps(record, indent=1) + "\n")
    return obs


def _concat(parts: list, seeds: list):
    """One set of observations from several seeds' (names prefixed with the seed)."""
    from headrecon.reconstruct.noise import Observations

    if len(parts) == 1:
        return parts[0]
    return Observations(*(np.concatenate([getattr(o, f) for o in parts])
                          for f in ("y_lifted", "y_fitted", "p_true", "truth")),
                        tuple(f"{sd}:{nm}" for o, sd in zip(parts, seeds, strict=True)
                              for nm in o.names))


def main() -> None:
    from headrecon.landmarks2d.landmarker import LANDMARKER_MODELS

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="synthetic-head")
    from headrecon.reconstruct.calibrate import DEFAULT_VIEWS

    ap.add_argument("--calibration-views", type=int, default=DEFAULT_VIEWS,
                    help="views of the package's calibration (calibrate_noise; checkpointed "
                    "per view in the artifact store, so a killed run resumes)")
    ap.add_argument("--heldout-heads", type=int, default=30)
    ap.add_argument("--calibration-seed", type=int, default=15001)
    ap.add_argument("--heldout-seed",
                    default="15002,15012,15022,15032,15042,15052,15062,15072",
                    help="comma-separated, as --calibration-seed")
    ap.add_argument("--yaws", default="-20,-10,0,10,20")
    ap.add_argument("--size", type=int, default=640)
    ap.add_argument("-o", "--output", default="regression_noise_out")
    ap.add_argument("--write", choices=("cache", "package"), default="cache")
    ap.add_argument("--reuse", action="store_true")
    ap.add_argument("--observe-only", action="store_true",
                    help="render, fit and save the held-out views of the given seeds in OUT, "
                    "then stop (no calibration made): to split a long check across "
                    "processes, each with its own seeds and -o, whose *_obs*.npz files (with "
                    "their .json records) a final --reuse run reads once gathered in one OUT "
                    "(each file named by its seed: the first seed's has no suffix)")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--heads-from", default=None,
                    help="render the random samples of this model (same template) instead "
                    "of the model's own: heads outside a combined model's span, e.g. the "
                    "head model it was built from")
    ap.add_argument("--landmarker", choices=LANDMARKER_MODELS, default="mesh",
                    help="face mesh of the fits' detections (LandmarkerConfig.model; the "
                    "calibration records its points_key and is written beside the default "
                    "one for attention)")
    ap.add_argument("--ear-refit-sigma", type=float, default=None, metavar="S",
                    help="the pipeline's second fit with the detected ear points (default "
                    "its 0.01 face sizes, 0: off); a calibration holds for the value it "
                    "was measured at — write one of another value to its own --cache-dir")
    ap.add_argument("--photometric", action="store_true",
                    help="fit with the photometric stage of `headrecon fit`'s renders preset, "
                         "image scale held, as `reconstruct --photometric` does (its own "
                         "calibration file)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="FitConfig override of the fits, after --photometric (as "
                         "`reconstruct --set`)")
    args = ap.parse_args()
    if args.ear_refit_sigma is not None and not args.ear_refit_sigma >= 0:
        ap.error(f"--ear-refit-sigma: expected >= 0, got {args.ear_refit_sigma}")

    import logging

    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    from headrecon.ears import ensure_ear_landmarks
    from headrecon.evaluation.reconstruction import EVAL_REGIONS
    from headrecon.fitting import pipeline_fit_config
    from headrecon.io import resolve_model
    from headrecon.landmarks2d import LandmarkerConfig
    from headrecon.reconstruct import RegressorConfig, cached_regressor
    from headrecon.reconstruct.noise import (
        OBSERVATIONS,
        SIGMA_LEVELS,
        ObservationNoise,
        chi2_3_quantile,
        coverage,
    )
    from headrecon.reconstruct.observe import EAR_REFIT_SIGMA

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    yaws = [float(y) for y in args.yaws.split(",")]
    model = ensure_ear_landmarks(resolve_model(args.model, args.cache_dir))
    cfg = RegressorConfig()
    lcfg = LandmarkerConfig(model=args.landmarker)
    fcfg = pipeline_fit_config(photometric=args.photometric, overrides=args.set)
    refit = EAR_REFIT_SIGMA if args.ear_refit_sigma is None else args.ear_refit_sigma
    reg = cached_regressor(model, cfg, args.cache_dir).with_noise(None)
    source = (None if args.heads_from is None
              else resolve_model(args.heads_from, args.cache_dir))
    heads = "" if source is None else f" of {source.info.name} samples"
    t_start = t0 = time.perf_counter()

    def observe(kind: str, n: int, seeds: str):
        """``n`` heads from each seed, saved per seed in OUT (the first seed's file keeps
        the name of a one-seed run, so ``--reuse`` reads it)."""
        sds = [int(x) for x in seeds.split(",")]
        return _concat([_observe(model, reg, n, sd, yaws, args.size, args.cache_dir,
                                 out / (f"{kind}_obs.npz" if i == 0 else
                                        f"{kind}_obs_{sd}.npz"), args.reuse, source,
                                 lcfg, refit, fcfg)
                        for i, sd in enumerate(sds)], sds)

    held = observe("heldout", args.heldout_heads, args.heldout_seed)
    fit_seconds = time.perf_counter() - t0
    if args.observe_only:
        print(f"observed {len(held)} held-out views in {out} ({fit_seconds:.0f} s); no "
              "calibration made (--observe-only)")
        return
    from tqdm import tqdm

    from headrecon.artifacts import SHIPPED_ROOT, ArtifactStore, default_store
    from headrecon.reconstruct.calibrate import NoiseCalibrationConfig, calibrate_noise
    from headrecon.render import render_head_images

    store = (ArtifactStore(SHIPPED_ROOT, read_only=()) if args.write == "package"
             else default_store(args.cache_dir))
    ccfg = NoiseCalibrationConfig(n_views=args.calibration_views, seed=args.calibration_seed,
                                  yaws=tuple(yaws), size=args.size, regressor=cfg,
                                  landmarker_config=lcfg, fit_config=fcfg,
                                  ear_refit_sigma=refit)
    t1 = time.perf_counter()
    with tqdm(total=ccfg.n_views, desc="calibration views") as bar:
        def tick(_stage, done, _total):
            bar.n = done
            bar.refresh()

        got = calibrate_noise(model, reg, config=ccfg, render_views=render_head_images,
                              store=store, cache=args.cache_dir, heads_from=source,
                              progress=tick)
    noise, art = got.noise, got.artifact
    regions = {r: model.region(r) for r in EVAL_REGIONS if r in model.regions}
    calibration_seconds = time.perf_counter() - t1
    print(f"{'reused' if got.existing else 'wrote'} {art.path} (artifact noise {art.key} "
          f"of {art.source_id}; {got.computed} views computed, {got.reused} resumed, "
          f"{calibration_seconds:.0f} s)")
    noisy = reg.with_noise(noise)
    table = {"model": model.info.name, "calibration": noise.source,
             "heldout": f"{len(held)} renders{heads} (seeds {args.heldout_seed})",
             "default": noise.default,
             "variance_scale": {n: {r: float(v[ids].mean()) for r, ids in regions.items()}
                                for n, v in noise.variance_scale.items()},
             "tail_scale": {n: {r: float(v[ids].mean()) for r, ids in regions.items()}
                            for n, v in noise.tail_scale.items()},
             "loo_mean_mm": noise.loo_mean_mm, "fit_seconds": fit_seconds,
             "calibration_seconds": calibration_seconds,
             "calibration_views_computed": got.computed,
             "calibration_loo_coverage": noise.loo_coverage, "coverage": {}}
    for name in OBSERVATIONS:
        table["coverage"][name] = coverage(noisy, held, name, regions)
    # The noise-free conditional ("gaussian"): R = 0, no residual, no scale.
    k = reg.face_ear.n_components
    free = ObservationNoise(noise.model_digest, noise.regressor_key, k,
                            {n: np.zeros(k * len(n.split("+"))) for n in OBSERVATIONS},
                            {n: np.zeros((k * len(n.split("+")),) * 2) for n in OBSERVATIONS},
                            np.zeros(reg.head.n_vertices),
                            {n: np.ones(reg.head.n_vertices) for n in OBSERVATIONS},
                            "fitted", 0)
    table["coverage"]["gaussian (R=0), fitted ears"] = coverage(
        reg.with_noise(free), held, "fitted", regions)
    (out / "coverage.json").write_text(json.dumps(table, indent=2) + "\n")
    print(f"default observation: {noise.default}; variance scales (1σ) "
          f"{table['variance_scale']}; 2σ factors on them {table['tail_scale']}")
    print(f"calibration views' own coverage ({noise.n_views} views, leave-one-out noise, "
          f"fitted scales), 3D Mahalanobis:")
    print(f"{'observation':<30}{'region':<9}{'1σ mah':>8}{'2σ mah':>8}")
    for name, c in noise.loo_coverage.items():
        for r, (c1, c2) in c.items():
            print(f"{name:<30}{r:<9}{100 * c1:8.1f}{100 * c2:8.1f}")
    print(f"held-out views ({len(held)} renders, seeds {args.heldout_seed}):")
    print(f"{'observation':<30}{'region':<9}{'mean mm':>8}{'std mm':>8}"
          f"{'1σ iso':>8}{'2σ iso':>8}{'1σ mah':>8}{'2σ mah':>8}{'1σ ball':>8}{'2σ ball':>8}")
    for name, c in table["coverage"].items():
        for r in ("all", *regions):
            v = c[r]
            print(f"{name:<30}{r:<9}{v['mean_mm']:8.2f}{v['std_mm']:8.2f}"
                  f"{100 * v['iso_1sigma']:8.1f}{100 * v['iso_2sigma']:8.1f}"
                  f"{100 * v['mahal_1sigma']:8.1f}{100 * v['mahal_2sigma']:8.1f}"
                  f"{100 * v['ball_1sigma']:8.1f}{100 * v['ball_2sigma']:8.1f}")
    _reliability(noisy, held, noise.default, regions, out / "reliability.png", chi2_3_quantile)
    print(f"wrote {out / 'coverage.json'}, {out / 'reliability.png'}; nominal "
          f"{[round(100 * p, 1) for p in SIGMA_LEVELS]} %; rendering and fitting "
          f"{fit_seconds:.0f} s, total {time.perf_counter() - t_start:.0f} s")


def _reliability(reg, obs, name, regions, path: Path, quantile) -> None:
    """Observed against nominal coverage of the written std (3D, χ²₃), per region."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from headrecon.reconstruct.noise import SIGMA_LEVELS, view_errors

    noise = reg.noise
    e = view_errors(reg, obs, name)._asdict()
    rows = e["rows"]
    levels_of = noise.level_scales(name)  # (V, 2): 1σ, 2σ
    s, s2 = levels_of[None, :, 0], levels_of[None, :, 1]
    levels = np.linspace(0.02, 0.99, 50)
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="calibrated")
    for r, ids in {"all": np.arange(reg.head.n_vertices), **regions}.items():
        ratio = e["mahal"][:, ids] / s[:, ids]
        (line,) = ax.plot(levels, [np.mean(ratio <= quantile(p)) for p in levels], label=r)
        # The written 2σ ball has its own factor (ObservationNoise.tail_scale).
        p2 = SIGMA_LEVELS[1]
        ax.plot([p2], [np.mean(e["mahal"][:, ids] / s2[:, ids] <= quantile(p2))], "o",
                color=line.get_color(), ms=4)
    ratio = e["iso"] / s
    ax.plot(levels, [np.mean(ratio <= quantile(p)) for p in levels], "k:",
            label="all, isotropic std_mm")
    ax.set_xlabel("nominal coverage (3D Mahalanobis, χ²₃; dots: the 2σ level's own scale)")
    ax.set_ylabel("observed share of true vertices")
    ax.set_title(f"{reg.head.n_vertices}-vertex head, {len(rows)} held-out renders, {name}",
                 fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
