"""The thesis's ablation (Table 3.1): one fixed suite of edits run by several methods.

Methods, each on the same handles and base faces (validation faces of a dataset):
  (a) full method: part-scope latent optimization with regularization, default model
  (b) no regularization (w_reg = 0)
  (c) global optimization (every sub-latent free)
  (d) the same method on a model trained without the contrastive loss
  linear: PCA of the training faces with as many components as the latent, the edit solved by
          regularized least squares (the L2 analogue of eq. 2.7, closed form)
  part-based PCA: one PCA per part (as many components as the model's sub-latent of that part)
          on the part and its blend band, parts blended with the weights of part-mixed training
          (mixing.py); the same least squares over the handles' parts' coefficients only
  CoMA:   the global-encoder VAE with the same optimizer (its latent has no parts: global scope)
  variants: the full method (a) on other models (e.g. 8 numbers per part, no part mixing), by label

Per method: mean delta_in, delta_out, their ratio, the handle residual, and the share of edits
whose most-moved vertex lies inside the edited part(s) (a heat map that peaks where it should).

The suite is built from the template alone (no hand-picked indices), so it exists for a
studio's template too: per part, three handles on vertices at least three rings inside the part,
mirrored for paired parts.
"""

from __future__ import annotations

import csv
import io
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from .edit import edit
from .problem import EditOptions, Handle, edit_metrics, edited_parts, resolve_handles

if TYPE_CHECKING:
    from ..template import Template

INTERIOR_RINGS = 3


@dataclass(frozen=True)
class SuiteEdit:
    name: str
    part: str
    handle: Handle


def _interior(template: Template, part: str, rings: int) -> np.ndarray:
    """Vertices of ``part`` at least ``rings`` edges away from any other part."""
    inside = template.parts.mask(part)
    outside = (~inside).astype(np.float64)
    adj = template.adjacency
    near = outside.copy()
    for _ in range(rings):
        near = np.minimum(near + adj @ near, 1.0)
    keep = inside & (near == 0)
    return np.nonzero(keep)[0] if keep.any() else np.nonzero(inside)[0]


def edit_suite(template: Template) -> list[SuiteEdit]:
    """Three edits per part: push out along the normal at the part's middle (8 mm), lift its
    top (6 mm), pull its front forward or, for paired parts, its outer side outward (6 mm).
    Paired parts: handles on the left piece, mirrored. Sizes like the thesis's figures 3.3-3.10
    (delta_in 3.4-6.4 mm)."""
    from ..meshops.normals import vertex_normals

    normals = vertex_normals(template.verts, template.tris)
    center = template.verts.mean(0)
    suite = []
    for i, part in enumerate(template.parts.names):
        cand = _interior(template, part, INTERIOR_RINGS)
        paired = template.parts.paired[i]
        if paired:
            cand = cand[template.verts[cand, 0] > 0]  # +x is the subject's left
        # Outer surface only: lid, lip and nostril insides face into their cavities.
        radial = template.verts[cand] - center
        facing = (normals[cand] * radial).sum(1) > 0.3 * np.linalg.norm(radial, axis=1)
        cand = cand[facing] if facing.any() else cand
        pos = template.verts[cand]
        middle = cand[np.argmin(np.linalg.norm(pos - pos.mean(0), axis=1))]
        top = cand[np.argmax(pos[:, 1])]
        if paired:
            third = ("sideways", cand[np.argmax(pos[:, 0])], (6.0, 0.0, 0.0))
        else:
            third = ("forward", cand[np.argmax(pos[:, 2])], (0.0, 0.0, 6.0))
        picks = [("out", middle, tuple(float(c) for c in 8.0 * normals[middle])), ("up", top, (0.0, 6.0, 0.0)), third]
        for label, v, d in picks:
            suite.append(SuiteEdit(f"{part} {label}", part, Handle(int(v), displacement=d, symmetric=paired)))
    return suite


@dataclass
class LinearModel:
    """PCA of training faces: verts = mean + coeffs @ basis, basis (K, 3V) orthonormal rows."""

    mean: np.ndarray  # (V, 3)
    basis: np.ndarray  # (K, 3V)

    @classmethod
    def fit(cls, verts: np.ndarray, components: int) -> LinearModel:
        x = np.asarray(verts, np.float64).reshape(len(verts), -1)
        mean = x.mean(0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        return cls(mean.reshape(-1, 3), vt[:components])

    def encode(self, verts: np.ndarray) -> np.ndarray:
        return self.basis @ (np.asarray(verts, np.float64).ravel() - self.mean.ravel())

    def decode(self, coeffs: np.ndarray) -> np.ndarray:
        return self.mean + (coeffs @ self.basis).reshape(-1, 3)


def linear_edit(lm: LinearModel, template: Template, base: np.ndarray, handles: list[Handle], w_reg: float = 3.0) -> dict:
    """Minimize mean_h ||v_h - c_h||^2 + w_reg * mean_{others, xyz} (change)^2 over the PCA
    coefficients: a K x K linear system (the basis is orthonormal, so B^T B = I)."""
    start = time.perf_counter()
    c0 = lm.encode(base)
    face0 = lm.decode(c0)
    vertices, targets = resolve_handles(template, handles, face0)
    cols = (3 * vertices[:, None] + np.arange(3)).ravel()
    a_h = lm.basis[:, cols].T  # (3H, K)
    d = (targets - face0[vertices]).ravel()
    n_h, n_o = len(vertices), 3 * (template.n_verts - len(vertices))
    gram_h = a_h.T @ a_h
    lhs = gram_h / n_h + w_reg * (np.eye(len(c0)) - gram_h) / n_o
    dc = np.linalg.solve(lhs, a_h.T @ d / n_h)
    face = lm.decode(c0 + dc)
    return _metrics(template, face0, face, vertices, targets, time.perf_counter() - start)


@dataclass
class PartPCAModel:
    """verts = mean + sum_p w_p * (coeffs_p @ basis_p) on region_p, the vertices where w_p > 0.

    A studio's local linear model: each part's PCA is fitted on the part and its band, and the
    blend weights (mixing.blend_weights) join the parts; coefficients of part p move only its
    region.
    """

    mean: np.ndarray  # (V, 3)
    regions: list[np.ndarray]  # per part, (n_p,) vertex indices
    bases: list[np.ndarray]  # per part, (k_p, 3 n_p) orthonormal rows
    weights: list[np.ndarray]  # per part, (n_p,) blend weights on the region

    @classmethod
    def fit(cls, verts: np.ndarray, blend: np.ndarray, dims) -> PartPCAModel:
        """verts (N, V, 3) training faces; blend (P, V) weights summing to 1; dims: k_p per part."""
        x = np.asarray(verts, np.float64)
        mean = x.mean(0)
        regions, bases, weights = [], [], []
        for p, k in enumerate(dims):
            idx = np.nonzero(blend[p] > 0)[0]
            flat = (x[:, idx] - mean[idx]).reshape(len(x), -1)
            _, _, vt = np.linalg.svd(flat, full_matrices=False)
            regions.append(idx)
            bases.append(vt[: int(k)])
            weights.append(blend[p, idx])
        return cls(mean, regions, bases, weights)

    def encode(self, verts: np.ndarray) -> list[np.ndarray]:
        """Each part's coefficients: its PCA's projection of the face on its region."""
        d = np.asarray(verts, np.float64) - self.mean
        return [b @ d[idx].ravel() for idx, b in zip(self.regions, self.bases)]

    def displacement(self, p: int) -> np.ndarray:
        """(k_p, 3V): what one unit of each coefficient of part p adds to the face."""
        out = np.zeros((len(self.bases[p]), len(self.mean), 3))
        out[:, self.regions[p]] = self.bases[p].reshape(len(self.bases[p]), -1, 3) * self.weights[p][None, :, None]
        return out.reshape(len(self.bases[p]), -1)

    def decode(self, coeffs: list[np.ndarray]) -> np.ndarray:
        face = self.mean.copy()
        for idx, b, w, c in zip(self.regions, self.bases, self.weights, coeffs):
            face[idx] += (c @ b).reshape(-1, 3) * w[:, None]
        return face


def part_pca_edit(pm: PartPCAModel, template: Template, base: np.ndarray, handles: list[Handle],
                  w_reg: float = 3.0) -> dict:
    """``linear_edit`` on the part-based PCA: only the handles' parts' coefficients move,
    minimizing mean_h ||v_h - c_h||^2 + w_reg * mean_{others, xyz} (change)^2 (closed form)."""
    start = time.perf_counter()
    face0 = pm.decode(pm.encode(base))
    vertices, targets = resolve_handles(template, handles, face0)
    parts = edited_parts(template, vertices)
    a = np.concatenate([pm.displacement(template.parts.index(p)) for p in parts])  # (K, 3V)
    cols = (3 * vertices[:, None] + np.arange(3)).ravel()
    a_h = a[:, cols]
    d = (targets - face0[vertices]).ravel()
    n_h, n_o = len(vertices), 3 * (template.n_verts - len(vertices))
    gram_h = a_h @ a_h.T
    lhs = gram_h / n_h + w_reg * (a @ a.T - gram_h) / n_o
    dc = np.linalg.solve(lhs + 1e-12 * np.trace(lhs) * np.eye(len(a)), a_h @ d / n_h)
    face = face0 + (dc @ a).reshape(-1, 3)
    return _metrics(template, face0, face, vertices, targets, time.perf_counter() - start)


def _metrics(template: Template, face0, face, vertices, targets, seconds) -> dict:
    parts = edited_parts(template, vertices)
    d_in, d_out, residual = edit_metrics(template, face0, face, parts, vertices, targets)
    return {"delta_in": d_in, "delta_out": d_out, "residual": residual, "seconds": seconds,
            "peak_inside": peak_inside(template, face0, face, parts)}


def _vae_edit(model, template: Template, base: np.ndarray, handles, options: EditOptions) -> dict:
    with torch.no_grad():
        z, _ = model.encode(torch.as_tensor(base, dtype=torch.float32)[None])
        face0 = model.decode(z)[0].numpy()
    r = edit(model, template, z[0].numpy(), handles, options)  # measured from the decoded base
    return {"delta_in": r.delta_in, "delta_out": r.delta_out, "residual": r.residual, "seconds": r.seconds,
            "peak_inside": peak_inside(template, face0, r.verts, r.parts)}


def peak_inside(template: Template, face0, face, parts) -> bool:
    """Whether the vertex that moved most lies inside the edited part(s)."""
    moved = np.linalg.norm(np.asarray(face, np.float64) - np.asarray(face0, np.float64), axis=1)
    return bool(template.part_ids[int(np.argmax(moved))] in [template.parts.index(p) for p in parts])


def run_ablation(template: Template, base_faces: np.ndarray, train_faces: np.ndarray, model, *, no_contrastive=None,
                 coma=None, options: EditOptions = EditOptions(solver="adam"), progress: bool = True,
                 part_pca: bool = True, variants: list[tuple[str, object]] = ()) -> list[dict]:
    """Rows of the table: one per method, mean delta_in / delta_out / residual (mm), ms per edit.

    part_pca: add the part-based PCA row (its sizes: the model's sub-latent sizes), after the
    others, which it does not change. variants: (label, model) pairs, each run as method (a)."""
    from tqdm import tqdm

    from .mixing import blend_weights

    suite = edit_suite(template)
    methods = [("(a) full method", model, options),
               ("(b) no regularization", model, EditOptions(**{**options.__dict__, "regularize": False})),
               ("(c) global optimization", model, EditOptions(**{**options.__dict__, "scope": "global"}))]
    if no_contrastive is not None:
        methods.append(("(d) no contrastive loss", no_contrastive, options))
    if coma is not None:
        methods.append(("CoMA-style global VAE", coma, EditOptions(**{**options.__dict__, "scope": "global"})))
    methods += [(label, net, options) for label, net in variants]
    lm = LinearModel.fit(train_faces, model.config.latent_size)
    linear = [("linear (PCA, least squares)", None, options)]
    pm = None
    if part_pca:
        blend = blend_weights(template.verts, template.part_ids, len(template.parts.names))
        pm = PartPCAModel.fit(train_faces, blend, model.config.dims)
        linear.append(("part-based PCA (blended, least squares)", pm, options))
    total = (len(methods) + len(linear)) * len(suite) * len(base_faces)
    bar = tqdm(total=total, desc="ablation", unit="edit", disable=not progress)
    rows = []
    for label, net, opts in methods + linear:
        runs = []
        for base in base_faces:
            for item in suite:
                if net is None:
                    runs.append(linear_edit(lm, template, base, [item.handle], opts.w_reg))
                elif net is pm:
                    runs.append(part_pca_edit(pm, template, base, [item.handle], opts.w_reg))
                else:
                    runs.append(_vae_edit(net, template, base, [item.handle], opts))
                bar.update(1)
        means = {k: float(np.mean([r[k] for r in runs])) for k in ("delta_in", "delta_out", "residual")}
        rows.append({"method": label, "edits": len(runs), **means,
                     "ratio": means["delta_out"] / max(means["delta_in"], 1e-12),
                     "peak_inside": float(np.mean([r["peak_inside"] for r in runs])),
                     "ms_per_edit": 1000 * float(np.median([r["seconds"] for r in runs]))})
    bar.close()
    return rows


def table_markdown(rows: list[dict]) -> str:
    out = ["| method | edits | δ_in (mm) | δ_out (mm) | δ_out / δ_in | handle residual (mm) | "
           "most-moved vertex inside the part | ms per edit (median) |",
           "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        out.append(f"| {r['method']} | {r['edits']} | {r['delta_in']:.2f} | {r['delta_out']:.3f} | {r['ratio']:.3f} | "
                   f"{r['residual']:.2f} | {100 * r['peak_inside']:.0f} % | {r['ms_per_edit']:.0f} |")
    return "\n".join(out) + "\n"


def table_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["method", "edits", "delta_in", "delta_out", "ratio", "residual", "peak_inside",
                                            "ms_per_edit"],
                       lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()
