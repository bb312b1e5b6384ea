"""Import a studio's own registered scans (OBJ or PLY, all in the template's topology).

Each mesh must have the template's vertex count and connectivity: the same polygons, in any
order, or a triangulation of them. The first file that does not is named in the error and
nothing is written.
"""

from __future__ import annotations

import json
import os
import shutil
from itertools import combinations
from pathlib import Path
from typing import cast

import numpy as np
from tqdm import tqdm

from ..core.errors import BadInputError, MissingInputError
from ..io.atomic import atomic_dir
from ..io.obj import read_obj
from .dataset import base_meta, load_dataset, write_meta

MESH_SUFFIXES = (".obj", ".ply")
UNIT_SCALE = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


def read_mesh_any(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Positions (V, 3) and polygons (list of index arrays) of an OBJ or PLY, order kept."""
    if path.suffix.lower() == ".obj":
        mesh = read_obj(path)
        polys = [row[row >= 0] for row in mesh.polys]
        return mesh.verts, polys
    import trimesh

    try:
        loaded = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    except Exception as e:  # trimesh raises many types for damaged files
        raise BadInputError(f"cannot read mesh ({e})", path=path) from None
    tm = cast("trimesh.Trimesh", loaded)  # force="mesh" gives one Trimesh
    verts = np.asarray(tm.vertices, dtype=np.float64)
    faces = np.asarray(tm.faces, dtype=np.int64)
    if not np.all(np.isfinite(verts)):
        bad = int(np.nonzero(~np.isfinite(verts).all(1))[0][0])
        raise BadInputError(f"vertex {bad} is not finite (NaN or inf)", path=path)
    return verts, list(faces)


class TopologyCheck:
    """Decides whether a mesh's polygons are the template's (in any order, or triangulated)."""

    def __init__(self, template_polys: np.ndarray):
        self.n_polys = len(template_polys)
        self.key_to_poly: dict[tuple, int] = {}
        for i, row in enumerate(template_polys):
            corners = row[row >= 0]
            self.key_to_poly[tuple(sorted(corners))] = i
            if len(corners) == 4:
                for tri in combinations(corners, 3):
                    self.key_to_poly[tuple(sorted(tri))] = i

    def problem(self, polys: list[np.ndarray]) -> str | None:
        covered = np.zeros(self.n_polys, dtype=bool)
        for j, poly in enumerate(polys):
            i = self.key_to_poly.get(tuple(sorted(int(x) for x in poly)))
            if i is None:
                return f"polygon {j} ({' '.join(str(int(x)) for x in poly)}) is not a polygon of the template"
            covered[i] = True
        if not covered.all():
            return f"{int((~covered).sum())} template polygons are missing (first: {int(np.argmin(covered))})"
        return None


def import_scans(
    folder: str | os.PathLike,
    out: str | os.PathLike,
    *,
    template_mesh: str | os.PathLike | None = None,
    parts: str | os.PathLike | None = None,
    landmarks: str | os.PathLike | None = None,
    units: str = "mm",
    src=None,
    overwrite: bool = False,
    progress: bool = True,
):
    """Import every .obj/.ply in ``folder`` (sorted by name) into a dataset at ``out``.

    Without ``template_mesh`` the scans must be in the ICT-FaceKit skin topology.
    ``units`` is the unit of the scans (and of the template mesh): mm, cm or m.
    """
    from ..template import load_template

    folder = Path(folder)
    if not folder.is_dir():
        raise MissingInputError("scan folder not found", path=folder)
    if units not in UNIT_SCALE:
        raise BadInputError(f"unknown unit '{units}', expected mm, cm or m", key="units")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    if not files:
        raise BadInputError("no .obj or .ply meshes in this folder", path=folder)
    template = (
        load_template(mesh=template_mesh, parts=parts, landmarks=landmarks, units=units)
        if template_mesh
        else load_template(src, parts=parts)
    )
    check = TopologyCheck(template.polys)
    scale = UNIT_SCALE[units]
    with atomic_dir(out, overwrite=overwrite) as stage:
        verts = np.lib.format.open_memmap(
            stage / "vertices.npy", mode="w+", dtype=np.float32, shape=(len(files), template.n_verts, 3)
        )
        for i, path in enumerate(tqdm(files, desc="importing scans", unit="mesh", disable=not progress)):
            v, polys = read_mesh_any(path)
            if len(v) != template.n_verts:
                raise BadInputError(
                    f"has {len(v)} vertices, the template ({template.name}) has {template.n_verts}", path=path
                )
            problem = check.problem(polys)
            if problem:
                raise BadInputError(f"connectivity differs from the template: {problem}", path=path)
            verts[i] = (v * scale).astype(np.float32)
        verts.flush()
        del verts
        template_info = {}
        if template_mesh and parts:  # load_template refused a studio mesh without parts
            (stage / "template").mkdir()
            shutil.copyfile(template_mesh, stage / "template" / "template.obj")
            shutil.copyfile(parts, stage / "template" / "parts.yaml")
            files_info = {"mesh": "template.obj", "parts": "parts.yaml"}
            if landmarks:
                shutil.copyfile(landmarks, stage / "template" / "landmarks.yaml")
                files_info["landmarks"] = "landmarks.yaml"
            template_info = {"files": files_info, "units": units}
        (stage / "names.json").write_text(json.dumps([p.name for p in files], indent=1) + "\n")
        meta = base_meta(template, len(files), {"kind": "studio-import", "folder": str(folder.resolve()), "units": units})
        meta["template"].update(template_info)
        write_meta(stage, meta)
    return load_dataset(out)
