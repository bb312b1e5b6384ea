"""How faithful a shape model's faces are, beyond the mean error (issue 18's measures).

- damped modes: the kit's identity weights least-squares fitted to decoded faces; real faces
  are drawn with w ~ N(0, 1), so a model that keeps the data's spread gives a std near 1;
- smoothness: the mean umbrella-Laplacian magnitude ||d_i - mean of i's neighbours' d|| of a
  face's displacement d from the training mean face. The mean face's own curvature is the same
  for every face and would hide the lumps, so it is taken out: real faces' displacements are
  sums of the kit's smooth identity modes, and lumps in a decoded surface raise the figure;
- worst vertex: the largest single-vertex error of reconstructions, beside a whole-face PCA's;
- wider faces: the reconstruction error on faces drawn at a larger identity spread (``facegen data
  ict --spread``), beside the PCA's there, both fitted on the ordinary training split.

All distances are in mm; every function takes (N, V, 3) arrays of faces.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
import torch

if TYPE_CHECKING:
    from ..io.kit import IdentityBasis
    from ..template import Template


def identity_fit(basis: IdentityBasis, faces: np.ndarray) -> np.ndarray:
    """(N, V, 3) mm -> (N, 100) identity weights, least squares on the kit's modes."""
    modes = basis.modes.reshape(len(basis.modes), -1).T  # (3V, 100)
    rhs = (np.asarray(faces, np.float64) - basis.neutral[None]).reshape(len(faces), -1).T
    w, *_ = np.linalg.lstsq(modes, rhs, rcond=None)
    return w.T


def umbrella_operator(template: Template) -> sp.csr_matrix:
    """(V, V) sparse: x -> x_i - mean of i's mesh neighbours (the umbrella Laplacian)."""
    from ..meshops.laplacian import adjacency_from_tris

    adj = adjacency_from_tris(template.tris, template.n_verts).astype(np.float64)
    degree = np.asarray(adj.sum(1)).ravel()
    inv = sp.diags(1.0 / np.maximum(degree, 1))
    return (sp.identity(template.n_verts, format="csr") - inv @ adj).tocsr()


def roughness(op: sp.csr_matrix, faces: np.ndarray, mean_face: np.ndarray) -> float:
    """Mean umbrella-Laplacian magnitude (mm) of ``faces`` (N, V, 3) less ``mean_face`` (V, 3)."""
    total = 0.0
    for face in np.asarray(faces, np.float64):
        total += float(np.linalg.norm(op @ (face - mean_face), axis=1).mean())
    return total / len(faces)


@dataclass(frozen=True)
class PCA:
    """A whole-face PCA of flattened faces (the linear baseline of the card)."""

    mean: np.ndarray  # (3V,)
    basis: np.ndarray  # (k, 3V) orthonormal rows

    @classmethod
    def fit(cls, faces: np.ndarray, dims: int) -> PCA:
        x = np.asarray(faces, np.float64).reshape(len(faces), -1)
        mean = x.mean(0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        return cls(mean=mean, basis=vt[:dims])

    def reconstruct(self, faces: np.ndarray) -> np.ndarray:
        x = np.asarray(faces, np.float64).reshape(len(faces), -1) - self.mean
        return ((x @ self.basis.T) @ self.basis + self.mean).reshape(np.shape(faces))


def reconstruct(model, faces: np.ndarray, chunk: int = 50) -> np.ndarray:
    """The model's reconstructions (decoded posterior means), (N, V, 3) mm."""
    out = []
    with torch.no_grad():
        for start in range(0, len(faces), chunk):
            x = torch.from_numpy(np.array(faces[start:start + chunk], np.float32))
            out.append(model.decode(model.encode(x)[0]).numpy())
    return np.concatenate(out).astype(np.float64)


def vertex_errors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, V) per-vertex distances between two stacks of faces."""
    return np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1)


def fidelity_report(model, template: Template, basis: IdentityBasis, train: np.ndarray, val: np.ndarray,
                    samples: np.ndarray, wide: np.ndarray | None = None, pca_dims: int = 64) -> dict:
    """Issue 18's measures for a model. train / val: the dataset's splits; samples: decoded random
    faces; wide: faces at a larger identity spread (optional). (N, V, 3) mm each."""
    pca = PCA.fit(train, pca_dims)
    recon = reconstruct(model, val)
    pca_val = pca.reconstruct(val)
    op = umbrella_operator(template)
    mean_face = np.asarray(train, np.float64).mean(0)
    real_rough = roughness(op, val, mean_face)
    report = {
        "identity_weight_std": {
            "samples": float(identity_fit(basis, samples).std()),
            "reconstructions": float(identity_fit(basis, recon).std()),
            "real": float(identity_fit(basis, val).std()),
            "count": len(samples),
        },
        "roughness_mm": {
            "real": real_rough,
            "reconstructions": roughness(op, recon, mean_face),
            "samples": roughness(op, samples, mean_face),
        },
        "worst_vertex_mm": {
            "model": float(vertex_errors(recon, val).max()),
            f"pca{pca_dims}": float(vertex_errors(pca_val, val).max()),
        },
    }
    rough = report["roughness_mm"]
    rough["reconstructions_ratio"] = rough["reconstructions"] / real_rough
    rough["samples_ratio"] = rough["samples"] / real_rough
    worst = report["worst_vertex_mm"]
    worst["ratio"] = worst["model"] / worst[f"pca{pca_dims}"]
    if wide is not None:
        model_mm = float(vertex_errors(reconstruct(model, wide), wide).mean())
        pca_mm = float(vertex_errors(pca.reconstruct(wide), wide).mean())
        report["wide"] = {"count": len(wide), "model_mm": model_mm, f"pca{pca_dims}_mm": pca_mm,
                          "ratio": model_mm / pca_mm}
    return report
