"""Edit recipes: YAML files listing base faces and the edits to apply to each (docs/editing.md).

    version: 1
    model: shape-ict            # optional: a model name or folder
    out: out/edits              # optional: output folder, relative to the recipe
    options: {iterations: 50}   # optional: defaults for every edit
    faces:
      - name: wide-nose
        base: {seed: 3}         # or {seed: 3, index: 7}, {obj: head.obj}, {dataset: data/ict1000, index: 12}
        edits:
          - name: wider nose
            options: {lr: 0.05} # optional: overrides for this edit
            handles:
              - {vertex: nose_wing_left, displacement: [3, 0, 0], symmetric: true}

Everything is checked, base meshes included, before anything is computed or written; an error
names ``recipe.yaml:line`` and the key path.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .edit import EditOptions, Handle
from .errors import FacegenError
from .io.yamlfile import Located, read_yaml_located

RECIPE_VERSION = 1
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._ -]*$")
OPTION_KEYS = ("iterations", "lr", "w_reg", "scope", "regularize", "solver")


@dataclass(frozen=True)
class BaseFace:
    """Where a face starts: a random seed (face ``index`` of ``facegen sample --seed``), an OBJ
    with the template's topology, or an item of a dataset. ``verts`` holds the loaded mesh (mm)."""

    kind: str  # "seed" | "obj" | "dataset"
    seed: int = 0
    index: int = 0
    path: Path | None = None
    verts: np.ndarray | None = field(default=None, repr=False, compare=False)

    def describe(self) -> str:
        if self.kind == "seed":
            return f"seed {self.seed} index {self.index}"
        if self.kind == "obj":
            return f"OBJ {self.path}"
        return f"dataset {self.path} item {self.index}"


@dataclass(frozen=True)
class EditStep:
    name: str
    handles: tuple[Handle, ...]
    options: EditOptions


@dataclass(frozen=True)
class FaceRecipe:
    name: str
    base: BaseFace
    edits: tuple[EditStep, ...]


@dataclass(frozen=True)
class EditRecipe:
    file: Path
    model: str | None
    out: Path
    faces: tuple[FaceRecipe, ...]


def _options(node: Located, base: EditOptions) -> EditOptions:
    node.mapping(optional=OPTION_KEYS)
    changes = {}
    if "iterations" in node.value:
        changes["iterations"] = node.child("iterations").integer(minimum=0)
    if "lr" in node.value:
        changes["lr"] = node.child("lr").number(positive=True)
    if "w_reg" in node.value:
        changes["w_reg"] = node.child("w_reg").number(minimum=0)
    if "scope" in node.value:
        changes["scope"] = node.child("scope").choice(("part", "global"))
    if "regularize" in node.value:
        changes["regularize"] = node.child("regularize").boolean()
    if "solver" in node.value:
        changes["solver"] = node.child("solver").choice(EditOptions.SOLVERS)
    return replace(base, **changes)


def _name(node: Located) -> str:
    name = node.string()
    if not _NAME.match(name) or len(name) > 80:
        node.fail("use letters, digits, spaces, '.', '_' or '-' (it names output files), at most 80 characters")
    return name


def _handle(node: Located, template) -> Handle:
    node.mapping(required=("vertex",), optional=("displacement", "target", "symmetric"))
    v = node.child("vertex")
    if isinstance(v.value, bool) or not isinstance(v.value, (int, str)):
        v.fail("expected a vertex index or a landmark name")
    try:
        template.vertex(v.value)
    except FacegenError as e:
        hint = ""
        if isinstance(v.value, str):
            close = [n for n in template.landmarks if v.value.split("_")[0] in n][:6]
            hint = f" (landmarks like it: {', '.join(close)})" if close else " (see `facegen info` for the landmarks)"
        v.fail(e.detail + hint)
    has_d, has_t = "displacement" in node.value, "target" in node.value
    if has_d == has_t:
        node.fail("a handle needs exactly one of 'displacement' or 'target'")
    kind = "displacement" if has_d else "target"
    vec = node.child(kind).vec3()
    symmetric = node.child("symmetric").boolean() if "symmetric" in node.value else False
    return Handle(vertex=v.value, symmetric=symmetric, **{kind: vec})


def _base(node: Located, template) -> BaseFace:
    if not isinstance(node.value, dict):
        node.fail("expected a mapping: {seed: S}, {obj: FILE} or {dataset: FOLDER, index: I}")
    kinds = [k for k in ("seed", "obj", "dataset") if k in node.value]
    if len(kinds) != 1:
        node.fail("give exactly one of 'seed', 'obj' or 'dataset'")
    kind = kinds[0]
    if kind == "seed":
        node.mapping(required=("seed",), optional=("index",))
        index = node.child("index").integer(minimum=0) if "index" in node.value else 0
        return BaseFace("seed", seed=node.child("seed").integer(minimum=0), index=index)
    if kind == "obj":
        node.mapping(required=("obj",))
        p = node.child("obj")
        verts = _read_base_obj(p, template)
        return BaseFace("obj", path=p.path(), verts=verts)
    node.mapping(required=("dataset", "index"))
    p = node.child("dataset")
    from .data import load_dataset

    try:
        ds = load_dataset(p.path())
    except FacegenError as e:
        p.fail(str(e))
    if ds.template_hash != template.hash:
        p.fail(f"dataset is on template {ds.template_hash}, the model's is {template.hash}")
    i = node.child("index")
    index = i.integer(minimum=0)
    if index >= len(ds):
        i.fail(f"the dataset has {len(ds)} items")
    return BaseFace("dataset", index=index, path=p.path(), verts=np.asarray(ds.vertices[index], np.float64))


def _read_base_obj(p: Located, template) -> np.ndarray:
    from .io.obj import read_obj

    try:
        mesh = read_obj(p.path())
    except FacegenError as e:
        p.fail(str(e))
    if len(mesh.verts) != template.n_verts or mesh.polys.shape != template.polys.shape \
            or not np.array_equal(mesh.polys, template.polys):
        p.fail(f"{p.path()}: not on the template's topology ({len(mesh.verts)} vertices and {len(mesh.polys)} "
               f"polygons; the template has {template.n_verts} and {len(template.polys)} in a fixed order)")
    if not np.all(np.isfinite(mesh.verts)):
        p.fail(f"{p.path()}: vertex positions contain NaN or infinity")
    return mesh.verts


def recipe_model(path) -> str | None:
    """The recipe's ``model`` (checked), read before the template it needs is known."""
    doc = read_yaml_located(path, "edit recipe")
    return doc.child("model").string() if "model" in doc.value else None


def parse_recipe(path, template, *, out: str | Path | None = None) -> EditRecipe:
    """Read and check an edit recipe against ``template`` (landmarks, vertices, base meshes)."""
    doc = read_yaml_located(path, "edit recipe")
    doc.mapping(required=("version", "faces"), optional=("model", "out", "options"))
    version = doc.child("version")
    if version.integer() != RECIPE_VERSION:
        version.fail(f"this facegen reads recipe version {RECIPE_VERSION}")
    model = doc.child("model").string() if "model" in doc.value else None
    if out is not None:
        out_path = Path(out)
    elif "out" in doc.value:
        out_path = doc.child("out").path()
    else:
        out_path = Path(path).parent / "out" / Path(path).stem
    defaults = _options(doc.child("options"), EditOptions()) if "options" in doc.value else EditOptions()
    faces, seen = [], set()
    items = doc.child("faces").items()
    if not items:
        doc.child("faces").fail("list at least one face")
    for f in items:
        f.mapping(required=("name", "base"), optional=("edits",))
        name = _name(f.child("name"))
        if name in seen:
            f.child("name").fail(f"two faces are named '{name}'")
        seen.add(name)
        base = _base(f.child("base"), template)
        steps = []
        for k, e in enumerate(f.child("edits").items() if "edits" in f.value else []):
            e.mapping(required=("handles",), optional=("name", "options"))
            ename = _name(e.child("name")) if "name" in e.value else f"edit {k + 1}"
            opts = _options(e.child("options"), defaults) if "options" in e.value else defaults
            hs = e.child("handles").items()
            if not hs:
                e.child("handles").fail("list at least one handle")
            handles = tuple(_handle(h, template) for h in hs)
            _check_distinct(e.child("handles"), handles, template)
            steps.append(EditStep(ename, handles, opts))
        faces.append(FaceRecipe(name, base, tuple(steps)))
    return EditRecipe(Path(path), model, out_path, tuple(faces))


def _check_distinct(node: Located, handles, template) -> None:
    vs = []
    for h in handles:
        v = template.vertex(h.vertex)
        vs.append(v)
        if h.symmetric and template.mirror is not None and int(template.mirror[v]) != v:
            vs.append(int(template.mirror[v]))
    if len(set(vs)) != len(vs):
        node.fail("two handles (or a handle and its mirror) pull the same vertex")
