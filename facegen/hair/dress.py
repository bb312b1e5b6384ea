"""A head dressed in its hair: the colour, the material, the morph-target follow matrix, the
dressed head (the cards appended as one more component)."""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from ..core.head import Component, Material
from .cards import HairTopology
from .strands import strand_map

HAIR_ROUGHNESS = 0.45


def hair_color(seed: int, index: int, grey: float | None = None) -> np.ndarray:
    """(3,) linear RGB: the hair colour of the albedo parameters of (seed, index)
    (facegen.texture.params: eumelanin / pheomelanin through the skin model's hair_rgb), with
    ``grey`` overriding their greying."""
    from ..texture.params import sample_albedo_params

    params = sample_albedo_params(int(seed), int(index))
    if grey is not None:
        params = dataclasses.replace(params, hair_grey=float(grey))
    return np.asarray(params.hair_color(), dtype=np.float64)


def hair_material(style_name: str, rgb_linear) -> Material:
    """The cards' material: the strand map, alpha-masked at 0.5, double-sided."""
    from ..io.images import png_bytes

    img = strand_map(style_name, rgb_linear)
    return Material("hair", texture_png=png_bytes(img, 2), roughness=HAIR_ROUGHNESS, alpha_mode="MASK",
                    alpha_cutoff=0.5, double_sided=True, image=img)


def follow_matrix(topo: HairTopology, n_skin: int) -> sp.csr_matrix:
    """(hair vertices, n_skin) sparse: each card vertex follows its root's skin point (the
    barycentric weights of the root triangle), so a morph target's skin delta moves the cards
    rigidly with the scalp under them; tail cards (rooted at a tie) stay."""
    card = np.arange(topo.n_verts) // (2 * (topo.style.segments + 1))
    weights = np.where(topo.tail, 0.0, 1.0)[card][:, None] * topo.root_bary[card]
    rows = np.repeat(np.arange(topo.n_verts), 3)
    return sp.csr_matrix((weights.ravel(), (rows, topo.root_corners[card].ravel())), shape=(topo.n_verts, n_skin))


def dress(head, hair: Component, cards_mm: np.ndarray):
    """``head`` with the cards (``cards_mm`` = grow_cards(...)) appended as the component
    ``hair`` (its topology's ``component(len(head.verts))``, made once per model and style)."""
    return dataclasses.replace(head, verts=np.concatenate([np.asarray(head.verts), cards_mm]),
                               components=(*head.components, hair))
