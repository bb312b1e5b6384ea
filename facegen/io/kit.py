"""Reading the ICT-FaceKit (MIT, USC ICT) from where the user keeps it.

The kit is never copied into facegen. Its folder is found from, in order: an explicit
``src`` (the ``--src`` option), ``$FACEGEN_ICT_DIR``, or ``../shared/ICT-FaceKit`` beside the
facegen checkout. Either the kit's root or its ``FaceXModel`` folder may be given.

Kit units are centimetres; everything this module returns is in millimetres.
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import BadInputError, MissingInputError
from .obj import PolyMesh, read_obj, read_obj_vertices

CM_TO_MM = 10.0
SKIN_VERTS = 11248  # face 0-9408 plus head and neck 9409-11247
SKIN_POLYS = 11144  # polygons 0-11143, all quads
N_IDENTITIES = 100
ENV_VAR = "FACEGEN_ICT_DIR"
_NEUTRAL = "generic_neutral_mesh.obj"


def find_kit(src: str | os.PathLike | None = None) -> Path:
    """The kit's ``FaceXModel`` folder. Raises MissingInputError saying where it looked."""
    candidates: list[tuple[str, Path]] = []
    if src:
        candidates.append(("--src", Path(src)))
    elif os.environ.get(ENV_VAR):
        candidates.append((f"${ENV_VAR}", Path(os.environ[ENV_VAR])))
    else:
        repo = Path(__file__).resolve().parents[2]
        candidates.append(("default", repo.parent / "shared" / "ICT-FaceKit"))
        candidates.append(("default", Path.cwd().parent / "shared" / "ICT-FaceKit"))
    for _origin, path in candidates:
        for folder in (path, path / "FaceXModel"):
            if (folder / _NEUTRAL).is_file():
                return folder.resolve()
    where = ", ".join(f"{p} ({o})" for o, p in candidates)
    raise MissingInputError(
        f"ICT-FaceKit not found (looked for FaceXModel/{_NEUTRAL} in {where}); "
        f"pass --src DIR or set {ENV_VAR}"
    )


@functools.lru_cache(maxsize=4)
def read_neutral(folder: Path) -> PolyMesh:
    """The kit's full neutral mesh (all 26,719 vertices), positions in mm."""
    mesh = read_obj(folder / _NEUTRAL)
    return PolyMesh(
        verts=mesh.verts * CM_TO_MM, polys=mesh.polys, uvs=mesh.uvs, poly_uvs=mesh.poly_uvs, groups=mesh.groups
    )


@dataclass(frozen=True)
class IdentityBasis:
    """The kit's linear identity model restricted to the first ``vertex_count`` vertices.

    neutral: (V, 3) float64 mm; modes: (100, V, 3) float64 mm, identity_i - neutral.
    """

    neutral: np.ndarray
    modes: np.ndarray

    def shapes(self, weights: np.ndarray) -> np.ndarray:
        """weights (N, 100) -> (N, V, 3) float64 mm: neutral + sum_i w_i mode_i."""
        w = np.asarray(weights, dtype=np.float64)
        flat = w @ self.modes.reshape(len(self.modes), -1)
        return self.neutral[None] + flat.reshape(len(w), *self.neutral.shape)


@functools.lru_cache(maxsize=2)
def read_identity_basis(folder: Path, vertex_count: int = SKIN_VERTS) -> IdentityBasis:
    neutral = read_obj_vertices(folder / _NEUTRAL, vertex_count) * CM_TO_MM
    modes = identity_vertices(folder, vertex_count) * CM_TO_MM - neutral
    return IdentityBasis(neutral=neutral, modes=modes)


def identity_vertices(folder: Path, vertex_count: int) -> np.ndarray:
    """(100, vertex_count, 3) float64: the first vertices of the kit's identity files, in the
    file's units (cm), as read_obj_vertices reads them (through vertex_stack's disk cache)."""
    paths = [folder / f"identity{i:03d}.obj" for i in range(N_IDENTITIES)]
    return vertex_stack(paths, vertex_count, missing="identity shape missing from the kit")


STACK_VERSION = 1


def vertex_stack(paths: list[Path], vertex_count: int, *, missing: str) -> np.ndarray:
    """(len(paths), vertex_count, 3) float64: read_obj_vertices(path, vertex_count) of each file.

    Parsing the kit's 100 identity OBJs takes about 4 s; the stack of every file's vertices is
    kept in ``$FACEGEN_CACHE/kit/<key>.npz`` (default ``~/.cache/facegen``), ``key`` over
    each file's resolved path, size and modification time, so an edited file is read again.
    An unreadable cache is rebuilt; an unwritable one only warns. MissingInputError(``missing``)
    for a file that is not there; BadInputError as read_obj_vertices for a short or broken one.
    """
    import hashlib

    from .npzcache import cache_dir, read_arrays, write_arrays

    stats = []
    for path in paths:
        if not path.is_file():
            raise MissingInputError(missing, path=path)
        st = path.stat()
        stats.append([str(path.resolve()), st.st_size, st.st_mtime_ns])
    key = hashlib.sha256(json.dumps({"files": stats, "version": STACK_VERSION}).encode()).hexdigest()
    cache = cache_dir() / "kit" / f"{key[:32]}.npz"
    stack = (read_arrays(cache, key) or {}).get("verts")
    if stack is None or stack.ndim != 3 or len(stack) != len(paths):
        files = [read_obj_vertices(path) for path in paths]
        if len({len(v) for v in files}) != 1:  # differing files: nothing to stack, the usual reads
            return np.stack([read_obj_vertices(path, vertex_count) for path in paths])
        stack = np.stack(files)
        write_arrays(cache, key, {"verts": stack}, "kit vertices")
    if stack.shape[1] < vertex_count:
        raise BadInputError(f"has {stack.shape[1]} vertices, expected at least {vertex_count}", path=paths[0])
    return np.ascontiguousarray(stack[:, :vertex_count])


@functools.lru_cache(maxsize=4)
def read_vertex_indices(folder: Path) -> dict:
    path = folder / "vertex_indices.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise MissingInputError("landmark file missing from the kit", path=path) from None
    except json.JSONDecodeError as e:
        raise BadInputError(f"not valid JSON ({e.msg}, line {e.lineno})", path=path) from None


def license_text(folder: Path) -> str:
    """The kit's MIT notice, which must travel with anything derived from it."""
    for candidate in (folder / "LICENSE", folder.parent / "LICENSE"):
        if candidate.is_file():
            return candidate.read_text()
    raise MissingInputError("the kit's LICENSE is missing", path=folder.parent / "LICENSE")
