"""Optional photometric refinement (analysis by synthesis) after the landmark solve.

Adam steps on

    E = (landmark and contour terms of :mod:`.solver`, through a kornia camera)
      + ½ n_p · mean_v∈vis ρ(|I(π(X_v)) - a_v ⊙ Y(n_v) γ| / σ_p)   photometric
      + priors

with ``I`` the image (linear RGB) bilinearly sampled at the projected vertices
(``grid_sample``), ``Y`` the SH basis of the camera-frame normals (:mod:`.shading`) and
``vis`` the vertices passing back-face culling and the z-buffer test
(:mod:`.visibility`, recomputed every ``visibility_every`` steps). The lighting γ and the
albedo are solved in closed form before every step from the current geometry
(:func:`.shading.solve_sh_lighting`, :func:`.shading.solve_albedo`: a mean albedo plus a
per-vertex deviation with a Gaussian prior of strength μ) and held fixed while the
geometry takes its gradient step (block-coordinate descent). The camera is a kornia
``PinholeCamera`` assembled from (f, R, t) tensors at every step
(:func:`headrecon.camera.kornia_camera`), so gradients reach the pose and the focal
length through it.

Adam rather than the second-order solver here: the energy changes discretely as
visibility and contour correspondences are re-selected, the robust photometric residuals
are non-convex and many (2,000 samples × 3 channels), expression bounds are a projection
after each step, and Adam's per-element step keeps batch items independent.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from ..camera import intrinsics, kornia_camera, project_points, transform_points
from .config import FitConfig
from .contour import select_contour
from .params import FitParams
from .problem import FitProblem
from .shading import sh_basis, solve_albedo, solve_sh_lighting, srgb_to_linear
from .solver import LandmarkData
from .terms import geman_mcclure, prior_terms
from .visibility import median_edge_px, vertex_normals, zbuffer_visibility

__all__ = ["kornia_camera", "Photometric", "refine_iter", "images_tensor"]

# Base Adam step sizes (per step, at learning_rate 1): rotation rad, translation as a
# fraction of the initial distance, identity / expression coefficients, log focal.
_LR = {"axis_angle": 0.004, "translation": 0.002, "identity": 0.04, "expression": 0.03,
       "log_focal": 0.004}


def images_tensor(images: list[np.ndarray | None], sizes: list[tuple[int, int]], dev, dt
                  ) -> torch.Tensor | None:
    """(B, 3, Hmax, Wmax) linear RGB, zero-padded at the bottom/right, or None."""
    if all(im is None for im in images):
        return None
    wmax = max(s[0] for s in sizes)
    hmax = max(s[1] for s in sizes)
    out = torch.zeros(len(images), 3, hmax, wmax, dtype=dt, device=dev)
    for i, (im, (w, h)) in enumerate(zip(images, sizes, strict=True)):
        if im is None:
            continue
        x = torch.as_tensor(np.array(im), device=dev)
        x = x.to(dt) / 255.0 if im.dtype == np.uint8 else x.to(dt)
        out[i, :, :h, :w] = srgb_to_linear(x).permute(2, 0, 1)
    return out


@dataclass(frozen=True, eq=False)
class Photometric:
    """Everything the refinement's energy reads (fixed during the refinement).

    Attributes:
        problem: the fit's :class:`FitProblem`.
        data: landmark targets and whitening (:class:`LandmarkData`, the layer's dtype).
        images: (B, 3, H, W) linear RGB or None. has_image: (B,) bool.
        sizes: (B, 2) image (width, height).
        config: the fit's :class:`FitConfig`.
    """

    problem: FitProblem
    data: LandmarkData
    images: torch.Tensor | None
    has_image: torch.Tensor
    sizes: torch.Tensor
    config: FitConfig

    @property
    def active(self) -> bool:
        return self.images is not None and self.problem.n_samples > 0

    def _sample(self, params: FitParams, verts: torch.Tensor, R, cam):
        prob = self.problem
        q = verts[:, prob.samples]
        n = vertex_normals(verts, prob.sample_faces, prob.n_used)[:, prob.samples]
        ncam = n @ R.transpose(1, 2)
        qpix = cam.project(q)
        wmax, hmax = self.images.shape[3], self.images.shape[2]
        grid = torch.stack([2.0 * qpix[..., 0] / (wmax - 1) - 1.0,
                            2.0 * qpix[..., 1] / (hmax - 1) - 1.0], -1)
        col = torch.nn.functional.grid_sample(
            self.images, grid[:, None], mode="bilinear", padding_mode="border",
            align_corners=True)[:, :, 0].transpose(1, 2)  # (B, N, 3)
        return col, sh_basis(ncam)

    def _colours(self, params: FitParams, vis: torch.Tensor):
        """Sampled colours (B, N, 3), SH basis (B, N, 9) and sample weights (B, N) at
        ``params`` (no gradient)."""
        with torch.no_grad():
            R = params.rotation
            cam = kornia_camera(params.focal, self.data.principal, R, params.translation,
                                self.sizes)
            verts = self.problem.vertices(params.coefficients)
            col, Y = self._sample(params, verts, R, cam)
            return col, Y, (vis & self.has_image[:, None]).to(col.dtype)

    def albedo(self, params: FitParams, vis: torch.Tensor, sh: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) per-sample albedo at ``params`` under lighting ``sh``
        (:func:`.shading.solve_albedo`), for ``FitConfig.albedo_update = "first"``."""
        col, Y, w = self._colours(params, vis)
        with torch.no_grad():
            return solve_albedo(col, Y @ sh, w, self.config.albedo_smoothness)[1]

    def lighting(self, params: FitParams, vis: torch.Tensor, sh: torch.Tensor,
                 albedo: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Closed-form SH lighting (B, 9, 3) and mean albedo (B, 3) at the current geometry
        (one alternation from the previous lighting ``sh``; with ``albedo`` (B, N, 3) held
        fixed, the lighting that best explains it)."""
        cfg = self.config
        col, Y, w = self._colours(params, vis)
        with torch.no_grad():
            if albedo is not None:
                gamma = solve_sh_lighting(col, albedo, Y, w)
                return gamma, (w[..., None] * albedo).sum(1) / w.sum(1).clamp(min=1)[:, None]
            _, alb = solve_albedo(col, Y @ sh, w, cfg.albedo_smoothness)
            gamma = solve_sh_lighting(col, alb, Y, w)
            amean, _ = solve_albedo(col, Y @ gamma, w, cfg.albedo_smoothness)
        return gamma, amean

    def energy(self, params: FitParams, vis: torch.Tensor | None, sh: torch.Tensor,
               albedo: torch.Tensor | None = None
               ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Per-term energies (B,) and by-products (projected landmarks, contour choice);
        ``albedo`` (B, N, 3): hold the per-sample albedo fixed instead of re-solving it from
        the current samples."""
        cfg, prob, data = self.config, self.problem, self.data
        theta = params.coefficients
        R, t = params.rotation, params.translation
        cam = kornia_camera(params.focal, data.principal, R, t, self.sizes)
        verts = prob.vertices(theta)  # (B, U, 3) model frame
        k = cfg.robust_scale
        out: dict[str, torch.Tensor] = {}
        extra: dict[str, torch.Tensor] = {}
        lm2 = cam.project(prob.landmark_points(verts))
        rw = torch.einsum("blij,blj->bli", data.W_fixed, lm2 - data.y_fixed)
        out["landmarks"] = 0.5 * geman_mcclure((rw ** 2).sum(-1), k).sum(-1)
        extra["fixed_2d"] = lm2
        zero = torch.zeros_like(out["landmarks"])
        if prob.n_lines:
            cv = verts[:, prob.cand]
            cpix = cam.project(cv)
            cdepth = transform_points(cv, R, t)[..., 2]
            outward = R[:, :2, 0] / R[:, :2, 0].norm(dim=-1, keepdim=True).clamp(min=1e-12)
            sel = select_contour(cpix.detach(), cdepth.detach(), prob.line_index, prob.n_lines,
                                 outward.detach(), prob.contour_side)
            c2 = torch.gather(cpix, 1, sel[..., None].expand(-1, -1, 2))
            rwc = torch.einsum("blij,blj->bli", data.W_contour, c2 - data.y_contour)
            out["contour"] = 0.5 * geman_mcclure((rwc ** 2).sum(-1), k).sum(-1)
            extra["contour_2d"] = c2
            extra["contour_sel"] = sel
        else:
            out["contour"] = zero
        if self.active and vis is not None:
            col, Y = self._sample(params, verts, R, cam)
            w = (vis & self.has_image[:, None]).to(col.dtype)
            alb = albedo
            if alb is None:
                with torch.no_grad():
                    _, alb = solve_albedo(col, Y @ sh, w, cfg.albedo_smoothness)
            e2 = ((col - alb * (Y @ sh)) ** 2).sum(-1) / cfg.photometric_sigma ** 2
            nvis = w.sum(1).clamp(min=1.0)
            out["photometric"] = 0.5 * cfg.photometric_weight * (
                geman_mcclure(e2, k) * w).sum(1) / nvis
            extra["visible_fraction"] = w.mean(1)
        else:
            out["photometric"] = zero
        out.update(prior_terms(params.identity, params.expression, params.log_focal,
                               expression_sigma=cfg.expression_sigma, log_f0=data.log_f0,
                               focal_sigma=cfg.focal_prior_sigma))
        return out, extra

    def visibility(self, params: FitParams) -> torch.Tensor:
        """(B, N) bool visibility of the photometric samples (z-buffer + culling)."""
        prob = self.problem
        with torch.no_grad():
            layer = prob.layer
            k = layer.n_identity
            theta = params.coefficients
            full = layer(theta[:, :k], theta[:, k:] if layer.n_expressions else None)
            R, t = params.rotation, params.translation
            K = intrinsics(params.focal, self.data.principal)
            faces = layer.faces
            pts = torch.cat([full, full[:, faces].mean(2)], 1)
            pc = transform_points(pts, R, t)
            z = pc[..., 2]
            pix = project_points(pts, K, R, t).pixels
            V = full.shape[1]
            edge = median_edge_px(pix[:, :V], faces)
            cell = (2.0 * edge).clamp(min=1.0)
            depth_med = z[:, :V].median(1).values
            tol = self.config.visibility_tol_mm + cell * depth_med / K[:, 0, 0]
            verts_u = full[:, prob.used]
            n = vertex_normals(verts_u, prob.sample_faces, prob.n_used)[:, prob.samples]
            q = verts_u[:, prob.samples]
            qc = transform_points(q, R, t)
            ncam = n @ R.transpose(1, 2)
            facing = (ncam * qc).sum(-1) < -0.05 * qc.norm(dim=-1)
            qproj = project_points(q, K, R, t)
            return zbuffer_visibility(pix, z, qproj.pixels, qproj.depth, facing, self.sizes,
                                      cell, tol)


def refine_iter(ph: Photometric, start: FitParams
                ) -> Iterator[tuple[int, FitParams, dict, dict, torch.Tensor]]:
    """Adam steps from ``start``; yields ``(step, params, losses, extra, sh)`` before every
    step and after the last (``config.iterations`` steps)."""
    cfg = ph.config
    B = start.batch
    dt, dev = start.identity.dtype, start.identity.device
    sh = torch.zeros(B, 9, 3, dtype=dt, device=dev)
    sh[:, 0] = 1.0 / 0.28209479177387814
    # translation is stepped in units of the initial distance
    t_scale = start.translation[:, 2:3].abs().clamp(min=1.0).detach()
    t0 = start.translation.detach().clone()
    held = set(cfg.photometric_hold)
    if not cfg.optimize_focal:
        held.add("focal")
    E = start.expression.shape[1]
    if E == 0:
        held.add("expression")
    names = {"log_focal": "focal", "identity": "identity", "expression": "expression"}
    start_values = {"axis_angle": start.axis_angle, "translation": torch.zeros_like(t0),
                    "identity": start.identity, "expression": start.expression,
                    "log_focal": start.log_focal}
    # held parameters stay constants of the energy (no gradient, no optimiser group)
    opt_vars = {k: v.detach().clone().requires_grad_(names.get(k) not in held)
                for k, v in start_values.items()}
    groups = [{"params": [v], "lr": _LR[k] * cfg.learning_rate}
              for k, v in opt_vars.items() if v.requires_grad]
    # the distance (camera-frame z) held: the translation steps in x and y only
    t_mask = torch.tensor([1.0, 1.0, 0.0 if "distance" in held else 1.0], dtype=dt,
                          device=dev)
    opt = torch.optim.Adam(groups, betas=(0.9, 0.99))
    base_lr = [g["lr"] for g in groups]
    box = cfg.for_model(ph.problem.layer).expression_bounds
    lo, hi = (None, None) if box is None else box

    def current() -> FitParams:
        return FitParams(identity=opt_vars["identity"], expression=opt_vars["expression"],
                         axis_angle=opt_vars["axis_angle"],
                         translation=t0 + opt_vars["translation"] * t_mask * t_scale,
                         log_focal=opt_vars["log_focal"])

    vis = albedo = None
    T = int(cfg.iterations)
    for it in range(T + 1):
        p = current()
        if ph.active:
            if vis is None or it % cfg.visibility_every == 0:
                vis = ph.visibility(p.detach())
            sh, albedo_mean = ph.lighting(p.detach(), vis, sh, albedo)
            if albedo is None and cfg.albedo_update == "first":
                albedo = ph.albedo(p.detach(), vis, sh)
        losses, extra = ph.energy(p, vis, sh, albedo)
        if ph.active:
            extra["albedo_mean"] = albedo_mean
        yield it, p.detach(), losses, extra, sh
        if it == T:
            break
        opt.zero_grad(set_to_none=True)
        sum(losses.values()).sum().backward()
        frac = 1.0 - 0.9 * it / max(T, 1)
        for g, lr in zip(opt.param_groups, base_lr, strict=True):
            g["lr"] = lr * frac
        opt.step()
        if E and lo is not None:
            with torch.no_grad():
                opt_vars["expression"].clamp_(lo, hi)
