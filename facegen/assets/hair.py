"""What the assets of one model with hair share: per hairstyle (and density), the card topology,
the hair component, the head layout, LOD layouts and preview layout of head + hair.

Built the first time a style is used in a process (``HairLayouts.get``), like the model's own
layouts are when it loads (facegen.assets.layout): a head's hair then costs its growth, its
strand map and the writing. ``dress_head`` is the step facegen.run.heads.make_item takes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..core.head import Component
from ..hair.cards import HairTopology, grow_cards, hair_topology
from ..hair.dress import dress, follow_matrix, hair_color, hair_material
from ..hair.styles import FREQUENCIES, NONE, RANDOM, HairSetting, style
from .layout import HeadLayout, LodLayout, head_layout
from .preview import PreviewLayout, preview_layout

if TYPE_CHECKING:
    import scipy.sparse as sp

    from ..template import Template


@dataclass(frozen=True, eq=False)
class StyleLayouts:
    """One style's share: ``topology``, ``component`` (its vertices after the head's), the
    ``layout`` of head + hair, its ``lods`` (the model's levels with every 2^k-th card kept),
    ``preview``, ``rest`` (the head's rest positions with the cards grown on them) and
    ``follow`` (hair vertices x skin vertices, facegen.hair.follow_matrix)."""

    topology: HairTopology
    component: Component
    layout: HeadLayout
    lods: tuple[LodLayout, ...]
    preview: PreviewLayout
    rest: np.ndarray
    follow: sp.csr_matrix


def lod_with_cards(lod: LodLayout, hair: Component, step: int) -> LodLayout:
    """``lod`` with every ``step``-th card of ``hair`` (its ``poly_index`` is each quad's card; the
    kept vertices come after the level's own): dropping cards is the hair's LOD, a fixed subset, so
    every head's level shares one topology."""
    polys = np.asarray(hair.polys)
    keep = np.asarray(hair.poly_index) % step == 0
    kept = polys[keep]
    verts = np.unique(kept)
    used = np.concatenate([lod.used, verts])
    remap = np.full(int(verts.max()) + 1, -1, np.int64)
    remap[verts] = len(lod.used) + np.arange(len(verts))
    uv_used, uv_local = np.unique(np.asarray(hair.poly_uvs)[keep], return_inverse=True)
    comp = Component(hair.name, hair.material, np.asarray(hair.poly_index)[keep], remap[kept],
                     np.asarray(hair.uvs)[uv_used], uv_local.reshape(kept.shape),
                     (len(lod.used), len(used) - 1), False)
    comps = (*lod.components, comp)
    return LodLayout(lod.level, used, comps, head_layout(comps, len(used)))


@dataclass(eq=False)
class HairLayouts:
    """The per-style layouts of one model (built lazily, once per style and density)."""

    template: Template
    components: tuple[Component, ...]
    rest: np.ndarray  # (V, 3) the model's rest head (the kit's neutral)
    materials: list  # any head's materials (preview layouts are decided on them)
    shared_maps: tuple[bytes, ...] = ()
    lods: tuple[LodLayout, ...] = ()
    _styles: dict = field(default_factory=dict)

    def prepare(self, setting: HairSetting) -> None:
        """Build every style ``setting`` can give now, so no item pays for it (and item times
        stay even): all of FREQUENCIES' for 'random'."""
        names = [n for n, f in FREQUENCIES.items() if f > 0] if setting.style == RANDOM else [setting.style]
        for name in names:
            if name != NONE:
                self.get(name, setting.density)

    def get(self, name: str, density: float) -> StyleLayouts:
        key = (name, float(density))
        if key not in self._styles:
            topo = hair_topology(self.template, style(name), density)
            n = len(self.rest)
            comp = topo.component(n)
            comps = (*self.components, comp)
            cards = grow_cards(topo, self.rest[: self.template.n_verts], self.template.tris)
            rest = np.concatenate([self.rest, cards])
            mat = hair_material(name, np.full(3, 0.2))
            lods = tuple(lod_with_cards(lod, comp, 2**lod.level) for lod in self.lods)
            self._styles[key] = StyleLayouts(
                topo, comp, head_layout(comps, n + topo.n_verts, shared_maps=self.shared_maps), lods,
                preview_layout(comps, [*self.materials, mat], rest=rest), rest,
                follow_matrix(topo, self.template.n_verts))
        return self._styles[key]


def dress_head(kit: HairLayouts, setting: HairSetting, head, materials: list, morphs, *, seed: int, stream: int,
               color_source: tuple[int, int]):
    """(head, materials, morphs, StyleLayouts or None, metrics) for one item: its style drawn from
    (seed, stream) when the setting says 'random', the cards grown on its skin, the strand map in
    the hair colour of ``color_source``'s albedo parameters, the morph targets extended so the
    cards follow the scalp. Style 'none': everything as given."""
    name = setting.style_for(seed, stream)
    metrics: dict = {"style": name}
    if name == NONE:
        return head, materials, morphs, None, metrics
    sl = kit.get(name, setting.density)
    n_skin = kit.template.n_verts
    cards = grow_cards(sl.topology, np.asarray(head.verts)[:n_skin], kit.template.tris)
    rgb = hair_color(*color_source, grey=setting.grey)
    metrics.update({"density": setting.density, "cards": int(len(sl.topology.root_tris)),
                    "rgb": [round(float(c), 4) for c in rgb]})
    dressed = dress(head, sl.component, cards)
    if morphs is not None:
        morphs = [(t, np.concatenate([np.asarray(d, np.float32), (sl.follow @ np.asarray(d)[:n_skin]).astype(np.float32)]))
                  for t, d in morphs]
    return dressed, [*materials, hair_material(name, rgb)], morphs, sl, metrics
