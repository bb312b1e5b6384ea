"""A parsed recipe written back as YAML of the documented schema (docs/recipes.md).

Only what differs from the schema's defaults is written, paths relative to the recipe's own
folder where they can be, a vertex by its landmark name where it has one. Numbers are written
as Python's shortest round-trip form (PyYAML's float representer), so the file parses back to
the same float64 values and `facegen edit` recomputes exactly what the studio computed.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from ..hair.styles import NONE, HairSetting
from ..io.atomic import atomic_write_bytes
from ..run.recipe import FORMATS, OPTION_KEYS, RECIPE_VERSION, BaseFace, EditStep, PartControl, Recipe, Textures
from ..shape.problem import EditOptions, Handle

if TYPE_CHECKING:
    from ..template import Template

HEADER = ("# Written by `facegen studio`. Run: facegen edit {name}        Schema: docs/recipes.md\n")


def _path(p: Path | None, folder: Path) -> str:
    """``p`` relative to the recipe's folder (how the parser reads it), else absolute."""
    assert p is not None
    p = Path(p).absolute()
    try:
        return os.path.relpath(p, folder.absolute())
    except ValueError:  # another drive (Windows)
        return str(p)


def _base(base: BaseFace, folder: Path) -> dict:
    if base.kind == "seed":
        return {"seed": base.seed, **({"index": base.index} if base.index else {})}
    if base.kind == "obj":
        return {"obj": _path(base.path, folder)}
    return {"dataset": _path(base.path, folder), "index": base.index}


def _parts(parts: tuple[tuple[str, PartControl], ...], folder: Path) -> dict:
    out: dict[str, Any] = {}
    for name, ctl in parts:
        row: dict[str, Any] = {}
        if isinstance(ctl.source, str):
            row["from"] = ctl.source
        elif ctl.source is not None:
            row["from"] = _base(ctl.source, folder)
        if ctl.resample:
            row["resample"] = True
        if ctl.temperature != 1.0:
            row["temperature"] = float(ctl.temperature)
        out[name] = row
    return out


def _options(options: EditOptions, default: EditOptions = EditOptions()) -> dict:
    """The options that differ from ``default`` (a missing key: the recipe's top-level options for
    an edit, the schema's defaults for those)."""
    return {k: getattr(options, k) for k in OPTION_KEYS if getattr(options, k) != getattr(default, k)}


def vertex_label(template: Template, vertex: int | str) -> int | str:
    """A landmark name where the vertex is a landmark, else its index."""
    if isinstance(vertex, str):
        return vertex
    names = [n for n, v in template.landmarks.items() if v == int(vertex)]
    return sorted(names)[0] if names else int(vertex)


def handle_dict(template: Template, h: Handle) -> dict:
    row: dict[str, Any] = {"vertex": vertex_label(template, h.vertex)}
    if h.displacement is not None:
        row["displacement"] = [float(c) for c in h.displacement]
    else:
        assert h.target is not None  # a Handle has exactly one of the two
        row["target"] = [float(c) for c in h.target]
    if h.symmetric:
        row["symmetric"] = True
    return row


def _edit(template: Template, step: EditStep, defaults: EditOptions) -> dict:
    row: dict[str, Any] = {"name": step.name}
    opts = _options(step.options, defaults)
    if opts:
        row["options"] = opts
    row["handles"] = [handle_dict(template, h) for h in step.handles]
    return row


def _textures(t: Textures) -> dict | bool:
    if not t.enabled:
        return False
    default = Textures()
    return {k: getattr(t, k) for k in ("source", "model", "upscaler", "resolution", "psi")
            if getattr(t, k) != getattr(default, k)}


def _hair(h: HairSetting) -> dict | bool:
    """``true`` for the default setting written out (its items' specs differ from no 'hair' key's)."""
    if h == HairSetting(NONE):
        return False
    default = HairSetting()
    return {k: getattr(h, k) for k in ("style", "density", "grey") if getattr(h, k) != getattr(default, k)} or True


def recipe_document(recipe: Recipe, template: Template, path: Path, model: str | None) -> dict:
    """The recipe as the plain data of its YAML file at ``path``."""
    folder = Path(path).absolute().parent
    doc: dict[str, Any] = {"version": RECIPE_VERSION}
    if model:
        doc["model"] = model
    if recipe.file is not None and Path(recipe.out) != Path(recipe.file).parent / "out" / Path(recipe.file).stem:
        doc["out"] = _path(recipe.out, folder)  # the file gave an 'out' of its own: keep it
    if recipe.seed:
        doc["seed"] = recipe.seed
    if tuple(recipe.formats) != FORMATS:
        doc["formats"] = list(recipe.formats)
    if recipe.expressions:
        doc["expressions"] = True
    if recipe.interior is not None:
        doc["interior"] = recipe.interior
    if recipe.lods:
        doc["lods"] = recipe.lods
    if recipe.hair is not None:
        doc["hair"] = _hair(recipe.hair)
    textures = _textures(recipe.textures)
    if textures != {}:
        doc["textures"] = textures
    options = _options(recipe.options)
    if options:
        doc["options"] = options
    if recipe.random_count or recipe.random_temperature != 1.0 or recipe.random_parts:  # 'count: 0' too
        rnd: dict[str, Any] = {"count": recipe.random_count}
        if recipe.random_temperature != 1.0:
            rnd["temperature"] = recipe.random_temperature
        if recipe.random_parts:
            rnd["parts"] = _parts(recipe.random_parts, folder)
        doc["random"] = rnd
    faces = []
    for f in recipe.faces:
        row: dict[str, Any] = {"name": f.name, "base": _base(f.base, folder)}
        if f.parts:
            row["parts"] = _parts(f.parts, folder)
        if f.texture is not None:
            row["texture"] = {"seed": f.texture[0], "index": f.texture[1]}
        if f.edits:
            row["edits"] = [_edit(template, s, recipe.options) for s in f.edits]
        faces.append(row)
    doc["faces"] = faces
    return doc


def recipe_text(recipe: Recipe, template: Template, path: Path, model: str | None) -> str:
    body = yaml.safe_dump(recipe_document(recipe, template, path, model), sort_keys=False, default_flow_style=None,
                          allow_unicode=True, width=100)
    return HEADER.format(name=Path(path).name) + body


def write_recipe(recipe: Recipe, template: Template, path: Path, model: str | None) -> Path:
    """Write the recipe atomically (a failed write leaves the old file and raises WriteError)."""
    path = Path(path)
    atomic_write_bytes(path, recipe_text(recipe, template, path, model).encode("utf-8"))
    return path
