"""Recipes: one YAML schema for `facegen sample`, `facegen edit` and `facegen validate`.

    version: 1
    model: shape-ict              # optional: shape model name or folder
    out: out/crowd                # optional: output folder, relative to the recipe
    seed: 0                       # optional: the recipe seed; item i depends only on (seed, i)
    formats: [obj, glb]           # optional: which files each asset gets
    expressions: false            # optional: the kit's 53 ARKit shapes as glTF morph targets
    interior: true                # optional: eyes, teeth, mouth interior (default on the ICT template)
    lods: 4                       # optional: LOD 0 and LODs at ~50 / 25 / 12 % of the triangles (default 0)
    hair: {style: random}         # optional: hair cards on complete heads (default: random styles); false: none;
                                  # style: buzz_cut, short, medium, long_tied, receding, none or random;
                                  # density: 0.25-2 (cards); grey: 0-1 (default: the albedo parameters')
    textures:                     # optional: albedo maps (default on, 1024 px per UDIM tile)
      enabled: true
      source: procedural          # the default: the chromophore skin model (docs/textures.md: it measures
                                  # closest to real maps); gan: the texture GAN and upscaler (naming
                                  # a model or upscaler without a source means gan)
      model: texture-gan
      upscaler: texture-upscaler  # or none: the GAN's own resolution
      resolution: 1024            # px per tile: the GAN's, the upscaler's, or a power-of-two step between
      psi: 1.0                    # truncation (below 1: more average maps)
    options: {w_reg: 3}           # optional: defaults for every edit (solver: local, or adam)
    random:                       # optional: random heads after the listed faces
      count: 100
      temperature: 1.0
      parts: {nose: {temperature: 1.4}}
    faces:                        # optional: named heads, each from a base face, with edits
      - name: wide-nose
        base: {seed: 3}           # or {seed: 3, index: 7}, {obj: head.obj}, {dataset: data/ict1000, index: 12}
        parts:                    # optional: part-wise control of the latent
          nose: {temperature: 0.5}
          mouth: {from: {seed: 4}}    # take the part from another face (a base, or the name of a face above)
          eyes: {resample: true}      # draw this part anew from (seed, item)
        texture: {seed: 5, index: 0}  # optional: another item's albedo
        edits:
          - name: wider nose
            options: {lr: 0.05}   # optional: overrides for this edit
            handles:
              - {vertex: nose_wing_left, displacement: [3, 0, 0], symmetric: true}

Items are the listed faces (0 .. F-1) then the random heads (F .. F+count-1). Everything is
checked, base meshes included, before anything is computed or written; an error names
``recipe.yaml:line`` and the key path. The JSON Schema is facegen/schemas/recipe.schema.json.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.errors import BadInputError, FacegenError
from ..hair.styles import HairSetting
from ..io.yamlfile import Located, read_yaml_located
from ..shape.problem import EditOptions, Handle
from .limits import (
    MAX_ITERATIONS,
    MAX_RANDOM_COUNT,
    MAX_RECIPE_BYTES,
    MAX_RECIPE_DEPTH,
    MAX_RECIPE_NODES,
    MAX_RESOLUTION,
    MAX_SEED,
)
from .names import RESERVED, reserved

if TYPE_CHECKING:
    from ..template import Template

RECIPE_VERSION = 1
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._ -]*$")
OPTION_KEYS = ("iterations", "lr", "w_reg", "scope", "regularize", "solver")
FORMATS = ("obj", "glb")
TEXTURE_SOURCES = ("gan", "procedural")
TOP_KEYS = ("version", "model", "out", "seed", "formats", "expressions", "interior", "textures", "options", "random",
            "faces", "lods", "hair")
MAX_LODS = 4  # facegen.assets.layout.MAX_LODS: LOD 0 and three coarser levels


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

    def fingerprint(self) -> dict:
        """What identifies this base for resuming: for files, their content."""
        if self.kind == "seed":
            return {"seed": self.seed, "index": self.index}
        digest = hashlib.sha256(np.ascontiguousarray(self.verts, "<f8").tobytes()).hexdigest()[:16]
        return {self.kind: str(self.path), "index": self.index, "verts": digest}


@dataclass(frozen=True)
class EditStep:
    name: str
    handles: tuple[Handle, ...]
    options: EditOptions


@dataclass(frozen=True)
class PartControl:
    """Part-wise control of one sub-latent: scale it about the prior mean, draw it anew, or take
    it from another face (``source``: a BaseFace or the name of a face listed earlier)."""

    temperature: float = 1.0
    resample: bool = False
    source: BaseFace | str | None = None


@dataclass(frozen=True)
class FaceRecipe:
    name: str
    base: BaseFace
    edits: tuple[EditStep, ...] = ()
    parts: tuple[tuple[str, PartControl], ...] = ()
    texture: tuple[int, int] | None = None  # (seed, index) of the albedo; default the item's own


@dataclass(frozen=True)
class Textures:
    enabled: bool = True
    # "procedural" (default; measures closest to held-out maps, docs/textures.md): the chromophore model of
    # facegen data albedo; "gan": the texture GAN (+ upscaler)
    source: str = "procedural"
    model: str | None = None  # texture GAN (default texture-gan)
    upscaler: str | None = None  # default texture-upscaler; "none" keeps the GAN's resolution
    resolution: int | None = None  # px per UDIM tile; None: the upscaler's (or the GAN's) full size
    psi: float = 1.0


@dataclass(frozen=True)
class Recipe:
    file: Path | None
    model: str | None
    out: Path
    faces: tuple[FaceRecipe, ...] = ()
    seed: int = 0
    random_count: int = 0
    random_temperature: float = 1.0
    random_parts: tuple[tuple[str, PartControl], ...] = ()
    textures: Textures = Textures()
    formats: tuple[str, ...] = FORMATS
    expressions: bool = False
    interior: bool | None = None  # None: on for the ICT template, off for a studio template
    lods: int = 0  # levels of detail written, LOD 0 included (0 and 1: the full head only)
    hair: HairSetting | None = None  # None: the default (HAIR_DEFAULT, on complete heads)
    options: EditOptions = EditOptions()  # the top-level 'options': each edit's are these and its own

    @property
    def count(self) -> int:
        return len(self.faces) + self.random_count


def _options(node: Located, base: EditOptions) -> EditOptions:
    node.mapping(optional=OPTION_KEYS)
    changes: dict[str, Any] = {}
    if "iterations" in node.value:
        changes["iterations"] = node.child("iterations").integer(minimum=0, maximum=MAX_ITERATIONS)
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
    if not _NAME.fullmatch(name) or len(name) > 80:  # fullmatch: '$' alone lets a final newline through
        node.fail("use letters, digits, spaces, '.', '_' or '-' (it names output files), at most 80 characters")
    return name


def _handle(node: Located, template: Template) -> Handle:
    node.mapping(required=("vertex",), optional=("displacement", "target", "symmetric"))
    v = node.child("vertex")
    if isinstance(v.value, bool) or not isinstance(v.value, (int, str)):
        v.fail("expected a vertex index or a landmark name")
    if isinstance(v.value, str) and (len(v.value) > 80 or not v.value.isprintable()):  # not echoed back as is
        v.fail("expected a landmark name (see `facegen info` for the landmarks)")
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
    if symmetric:
        s = node.child("symmetric")
        if template.mirror is None:
            s.fail("the template has no mirror map (it is not left-right symmetric); drop 'symmetric'")
        i = template.vertex(v.value)
        if int(template.mirror[i]) == i:
            s.fail(f"vertex {i} lies on the mid-plane: it is its own mirror, so the pair would pull it twice; "
                   "drop 'symmetric'")
    return Handle(vertex=v.value, symmetric=symmetric, **{kind: vec})


def _base(node: Located, template: Template) -> BaseFace:
    if not isinstance(node.value, dict):
        node.fail("expected a mapping: {seed: S}, {obj: FILE} or {dataset: FOLDER, index: I}")
    kinds = [k for k in ("seed", "obj", "dataset") if k in node.value]
    if len(kinds) != 1:
        node.fail("give exactly one of 'seed', 'obj' or 'dataset'")
    kind = kinds[0]
    if kind == "seed":
        node.mapping(required=("seed",), optional=("index",))
        index = node.child("index").integer(minimum=0, maximum=MAX_SEED) if "index" in node.value else 0
        return BaseFace("seed", seed=node.child("seed").integer(minimum=0, maximum=MAX_SEED), index=index)
    if kind == "obj":
        node.mapping(required=("obj",))
        p = node.child("obj")
        verts = _read_base_obj(p, template)
        return BaseFace("obj", path=p.path(), verts=verts)
    node.mapping(required=("dataset", "index"))
    p = node.child("dataset")
    from ..data import load_dataset

    try:
        ds = load_dataset(p.path())
    except FacegenError as e:
        p.fail(str(e), error=type(e))  # a folder that is not there stays a missing input (exit 3)
    if ds.template_hash != template.hash:
        p.fail(f"dataset is on template {ds.template_hash}, the model's is {template.hash}")
    i = node.child("index")
    index = i.integer(minimum=0)
    if index >= len(ds):
        i.fail(f"the dataset has {len(ds)} items")
    return BaseFace("dataset", index=index, path=p.path(), verts=np.asarray(ds.vertices[index], np.float64))


def _read_base_obj(p: Located, template: Template) -> np.ndarray:
    from ..io.obj import read_obj

    try:
        mesh = read_obj(p.path())
    except FacegenError as e:
        p.fail(str(e), error=type(e))  # a file that is not there stays a missing input (exit 3)
    if len(mesh.verts) != template.n_verts or mesh.polys.shape != template.polys.shape \
            or not np.array_equal(mesh.polys, template.polys):
        p.fail(f"{p.path()}: not on the template's topology ({len(mesh.verts)} vertices and {len(mesh.polys)} "
               f"polygons; the template has {template.n_verts} and {len(template.polys)} in a fixed order)")
    if not np.all(np.isfinite(mesh.verts)):
        p.fail(f"{p.path()}: vertex positions contain NaN or infinity")
    return mesh.verts




def recipe_model(path) -> str | None:
    """The recipe's ``model`` (checked), read before the template it needs is known."""
    doc = read_recipe_file(path)
    return doc.child("model").name_or_path() if "model" in doc.value else None


def read_recipe_file(path) -> Located:
    """The recipe's YAML, within the bounds of docs/recipes.md (size, values, nesting)."""
    return read_yaml_located(path, "recipe", max_bytes=MAX_RECIPE_BYTES, max_nodes=MAX_RECIPE_NODES,
                             max_depth=MAX_RECIPE_DEPTH)


def _temperature(node: Located) -> float:
    return node.number(minimum=0)


def _part_controls(node: Located, template: Template, earlier: set[str], allow_from: bool) -> tuple[tuple[str, PartControl], ...]:
    node.mapping(optional=tuple(template.parts.names))
    out = []
    for name in template.parts.names:  # latent order, whatever the file's order
        if name not in node.value:
            continue
        c = node.child(name)
        c.mapping(optional=("temperature", "resample", "from") if allow_from else ("temperature", "resample"))
        t = _temperature(c.child("temperature")) if "temperature" in c.value else 1.0
        resample = c.child("resample").boolean() if "resample" in c.value else False
        source: str | BaseFace | None = None
        if "from" in c.value:
            f = c.child("from")
            if isinstance(f.value, str):
                if _name(f) not in earlier:
                    f.fail(f"no face named '{f.value}' is listed before this one")
                source = f.value
            else:
                source = _base(f, template)
        if resample and source is not None:
            c.fail("give 'resample' or 'from', not both")
        out.append((name, PartControl(t, resample, source)))
    return tuple(out)


def _textures(node: Located) -> Textures:
    if isinstance(node.value, bool):
        return Textures(enabled=node.value)
    node.mapping(optional=("enabled", "source", "model", "upscaler", "resolution", "psi"))
    kw: dict[str, Any] = {}
    if "enabled" in node.value:
        kw["enabled"] = node.child("enabled").boolean()
    if "source" in node.value:
        kw["source"] = node.child("source").choice(TEXTURE_SOURCES)
    elif "model" in node.value or "upscaler" in node.value:
        kw["source"] = "gan"  # naming the GAN's networks asks for them
    for k in ("model", "upscaler"):
        if k in node.value:
            kw[k] = node.child(k).name_or_path()
    if "resolution" in node.value:
        r = node.child("resolution")
        res = r.integer(minimum=16, maximum=MAX_RESOLUTION)
        if res & (res - 1):
            r.fail(f"must be a power of two, got {res}")
        kw["resolution"] = res
    if "psi" in node.value:
        kw["psi"] = node.child("psi").number(minimum=0)
    return Textures(**kw)


def _hair(node: Located) -> HairSetting:
    from ..hair.styles import MAX_DENSITY, MIN_DENSITY, NONE, RANDOM, STYLE_NAMES

    if isinstance(node.value, bool):
        return HairSetting() if node.value else HairSetting(NONE)
    node.mapping(optional=("style", "density", "grey"))
    kw: dict[str, Any] = {}
    if "style" in node.value:
        kw["style"] = node.child("style").choice((*STYLE_NAMES, RANDOM))
    if "density" in node.value:
        d = node.child("density")
        kw["density"] = d.number(minimum=MIN_DENSITY)
        if kw["density"] > MAX_DENSITY:
            d.fail(f"must be at most {MAX_DENSITY}, got {kw['density']}")
    if "grey" in node.value:
        g = node.child("grey")
        kw["grey"] = g.number(minimum=0)
        if kw["grey"] > 1:
            g.fail(f"must be at most 1, got {kw['grey']}")
    return HairSetting(**kw)


def _texture_source(node: Located) -> tuple[int, int]:
    node.mapping(required=("seed",), optional=("index",))
    seed = node.child("seed").integer(minimum=0, maximum=MAX_SEED)
    return seed, node.child("index").integer(minimum=0, maximum=MAX_SEED) if "index" in node.value else 0


def parse_recipe(path, template: Template, *, out: str | Path | None = None, seed: int | None = None,
                 count: int | None = None) -> Recipe:
    """Read and check a recipe against ``template`` (parts, landmarks, vertices, base meshes).

    ``out``, ``seed`` and ``count`` (random heads) override the file's values.
    """
    doc = read_recipe_file(path)
    doc.mapping(required=("version",), optional=TOP_KEYS[1:])
    version = doc.child("version")
    if version.integer() != RECIPE_VERSION:
        version.fail(f"this facegen reads recipe version {RECIPE_VERSION}")
    model = doc.child("model").name_or_path() if "model" in doc.value else None
    if out is not None:
        out_path = Path(out)
    elif "out" in doc.value:
        out_path = doc.child("out").path()
    else:
        out_path = Path(path).parent / "out" / Path(path).stem
    kw: dict[str, Any] = {}
    if "seed" in doc.value:
        kw["seed"] = doc.child("seed").integer(minimum=0, maximum=MAX_SEED)
    if "formats" in doc.value:
        f = doc.child("formats")
        names = tuple(x.choice(FORMATS) for x in f.items())
        if not names or len(set(names)) != len(names):
            f.fail("list each of obj, glb at most once, at least one")
        kw["formats"] = tuple(n for n in FORMATS if n in names)
    if "expressions" in doc.value:
        kw["expressions"] = doc.child("expressions").boolean()
    if "interior" in doc.value:
        kw["interior"] = doc.child("interior").boolean()
    if "lods" in doc.value:
        kw["lods"] = doc.child("lods").integer(minimum=0, maximum=MAX_LODS)
    if "hair" in doc.value:
        kw["hair"] = _hair(doc.child("hair"))
    if "textures" in doc.value:
        kw["textures"] = _textures(doc.child("textures"))
    if "random" in doc.value:
        r = doc.child("random")
        r.mapping(required=("count",), optional=("temperature", "parts"))
        kw["random_count"] = r.child("count").integer(minimum=0, maximum=MAX_RANDOM_COUNT)
        if "temperature" in r.value:
            kw["random_temperature"] = _temperature(r.child("temperature"))
        if "parts" in r.value:
            kw["random_parts"] = _part_controls(r.child("parts"), template, set(), allow_from=False)
    defaults = _options(doc.child("options"), EditOptions()) if "options" in doc.value else EditOptions()
    faces: list[FaceRecipe] = []
    seen: set[str] = set()  # names, for 'from:'
    folders: dict[str, str] = {}  # asset folder name, case folded -> the face's name
    items = doc.child("faces").items() if "faces" in doc.value else []
    for f in items:
        f.mapping(required=("name", "base"), optional=("edits", "parts", "texture"))
        name = _face_name(f.child("name"), folders)
        base = _base(f.child("base"), template)
        parts = _part_controls(f.child("parts"), template, seen, allow_from=True) if "parts" in f.value else ()
        texture = _texture_source(f.child("texture")) if "texture" in f.value else None
        seen.add(name)
        folders[slug(name).casefold()] = name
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
        faces.append(FaceRecipe(name, base, tuple(steps), parts, texture))
    if count is not None:
        kw["random_count"] = _option(count, "--count", MAX_RANDOM_COUNT)
    if seed is not None:
        kw["seed"] = _option(seed, "--seed", MAX_SEED)
    recipe = Recipe(Path(path), model, out_path, tuple(faces), options=defaults, **kw)
    if recipe.count == 0:
        doc.fail("the recipe makes nothing: list 'faces' or give 'random: {count: N}'")
    return recipe


# The random heads' ids (item_id); case-insensitive, as a folded file system compares them.
RANDOM_ID = re.compile(r"head_[0-9]+_[0-9]+", re.IGNORECASE)


def _face_name(node: Located, folders: dict[str, str]) -> str:
    """A face's name, refused where its asset folder would collide with another face's, a random
    head's or the run's own files, on a file system that folds case (macOS, Windows)."""
    name = _name(node)
    folder = slug(name)
    if folder.casefold() in folders:
        other = folders[folder.casefold()]
        same = f"two faces are named '{name}'" if other == name else f"'{name}' and '{other}' are one folder name"
        node.fail(f"{same} (names become folder names: spaces as '-', compared ignoring case)")
    if RANDOM_ID.fullmatch(folder):
        node.fail("names like head_<seed>_<index> are kept for the random heads")
    if reserved(folder):
        node.fail(f"'{name}' names the run's own files ({', '.join(RESERVED)}, in any case); choose another")
    if folder.endswith("."):
        node.fail("a name may not end in '.' (Windows drops it: 'a.' and 'a' would be one folder)")
    return name


def _option(value, option: str, maximum: int) -> int:
    """A command-line override, in the recipe key's bounds."""
    value = int(value)
    if not 0 <= value <= maximum:
        raise BadInputError(f"must be between 0 and {maximum:,}, got {value}", key=option)
    return value


def slug(name: str) -> str:
    """A face name as a file and folder name."""
    return name.replace(" ", "-")


def _check_distinct(node: Located, handles, template: Template) -> None:
    vs = []
    for h in handles:
        v = template.vertex(h.vertex)
        vs.append(v)
        if h.symmetric and template.mirror is not None:  # _handle refused a mid-plane vertex
            vs.append(int(template.mirror[v]))
    if len(set(vs)) != len(vs):
        node.fail("two handles (or a handle and its mirror) pull the same vertex")


def _jsonable(x):
    if isinstance(x, BaseFace):
        return x.fingerprint()
    if isinstance(x, (EditOptions, PartControl, EditStep, Handle, Textures, HairSetting)):
        return {k: _jsonable(v) for k, v in x.__dict__.items()}
    if isinstance(x, (tuple, list)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def item_spec(recipe: Recipe, index: int) -> dict:
    """Everything item ``index`` depends on, as plain JSON (hashed for resuming)."""
    common = {"seed": recipe.seed, "formats": list(recipe.formats), "expressions": recipe.expressions,
              "interior": recipe.interior, "textures": _jsonable(recipe.textures)}
    if index < len(recipe.faces):
        f = recipe.faces[index]
        spec = {"name": f.name, "base": f.base.fingerprint(), "parts": _jsonable(f.parts),
                "texture": list(f.texture) if f.texture else None, "edits": _jsonable(f.edits)}
        # A part taken from an earlier face depends on that face's spec too.
        for _, ctl in f.parts:
            if isinstance(ctl.source, str):
                k = next(i for i, g in enumerate(recipe.faces) if g.name == ctl.source)
                spec.setdefault("from_faces", {})[ctl.source] = item_spec(recipe, k)["face"]
    else:
        spec = {"random": index - len(recipe.faces), "temperature": recipe.random_temperature,
                "parts": _jsonable(recipe.random_parts)}
    if recipe.lods > 1:  # only then: the specs (and resume hashes) of runs without LODs stay as they were
        common["lods"] = recipe.lods
    if recipe.hair is None or recipe.hair.style != "none":  # without hair, the specs of earlier runs
        common["hair"] = "default" if recipe.hair is None else _jsonable(recipe.hair)
    return {"index": index, "face": spec, **common}


def spec_hash(spec: dict) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


# A recipe without `hair` (and `facegen sample` without --hair): random styles drawn per head
# (docs/recipes.md, Hair); `hair: false` / `--hair none` for bald heads.
HAIR_DEFAULT: HairSetting | None = HairSetting()


def hair_setting(recipe: Recipe) -> HairSetting | None:
    """The recipe's hair, the default filled in; None when its heads have none."""
    hair = recipe.hair if recipe.hair is not None else HAIR_DEFAULT
    return None if hair is None or hair.style == "none" else hair


def item_id(recipe: Recipe, index: int) -> str:
    if index < len(recipe.faces):
        return slug(recipe.faces[index].name)
    return f"head_{recipe.seed}_{index - len(recipe.faces):05d}"


def implicit_recipe(*, count: int, seed: int, out, model: str | None = None, temperature: float = 1.0,
                    textures: Textures = Textures(), formats=FORMATS, expressions: bool = False,
                    interior: bool | None = None, lods: int = 0, hair: HairSetting | None = None) -> Recipe:
    """The recipe `facegen sample --count N --seed S --out DIR` runs, its values in a recipe's bounds."""
    _option(count, "--count", MAX_RANDOM_COUNT)
    _option(seed, "--seed", MAX_SEED)
    if not (math.isfinite(temperature) and temperature >= 0):
        raise BadInputError(f"must be a finite number >= 0, got {temperature}", key="--temperature")
    res = textures.resolution
    if res is not None and not 16 <= res <= MAX_RESOLUTION:
        raise BadInputError(f"must be between 16 and {MAX_RESOLUTION}, got {res}", key="--resolution")
    _option(lods, "--lods", MAX_LODS)
    return Recipe(None, model, Path(out), (), seed, count, temperature, (), textures, tuple(formats), expressions,
                  interior, lods, hair)
