"""Running an edit recipe: meshes, heat maps, and the report (JSON and an HTML page).

Output folder layout (written into a staging folder that replaces ``out`` only when complete):

    report.json, report.html
    <face>/00-base.obj            the base face as the model decodes it
    <face>/NN-<edit>.obj          after edit NN (each edit starts from the previous result)
    <face>/NN-<edit>-heat.png     displacement magnitude of that edit, front and side
    <face>/face.mtl
"""

from __future__ import annotations

import html
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .edit import edit
from .edit_recipe import EditRecipe, FaceRecipe
from .io.atomic import atomic_dir, atomic_write_bytes
from .io.obj import mtl_bytes, obj_bytes

HEADER = "units: millimetres; axes: +y up, +z forward, +x subject's left"


def _slug(name: str) -> str:
    return name.replace(" ", "-")


def base_latent(model, face: FaceRecipe) -> tuple[np.ndarray, float | None]:
    """(z (Z,), encoding error in mm or None): the seed's z, or the encoder's mean for a mesh."""
    from .sample import sample_latents

    if face.base.kind == "seed":
        return sample_latents(model, face.base.seed, [face.base.index])[0], None
    verts = torch.as_tensor(face.base.verts, dtype=torch.float32)[None]
    with torch.no_grad():
        mu, _ = model.encode(verts)
        decoded = model.decode(mu)[0]
    error = float((decoded - verts[0]).norm(dim=1).mean())
    return mu[0].numpy(), error


def run_recipe(recipe: EditRecipe, model, template, *, overwrite: bool = False, pictures: bool = True,
               progress: bool = True) -> dict:
    """Apply every face's edits and write meshes, heat maps and the report to ``recipe.out``."""
    from .render import heat_map
    from .io.images import write_image

    report = {"recipe": str(recipe.file), "model": str(getattr(model, "source", "")), "template": template.hash,
              "faces": []}
    total = sum(len(f.edits) for f in recipe.faces)
    bar = tqdm(total=total, desc="editing", unit="edit", disable=not progress)
    with atomic_dir(recipe.out, overwrite=overwrite) as stage:
        for face in recipe.faces:
            folder = stage / _slug(face.name)
            folder.mkdir()
            atomic_write_bytes(folder / "face.mtl", mtl_bytes("skin"))
            z, enc_error = base_latent(model, face)
            with torch.no_grad():
                verts = model.decode(torch.as_tensor(z)[None])[0].numpy().astype(np.float64)

            def write(name, v, note):
                body = obj_bytes(template.polymesh(v), header=f"facegen edit: {face.name}, {note}\n{HEADER}",
                                 mtl_name="face.mtl", material="skin")
                atomic_write_bytes(folder / name, body)
                return f"{folder.name}/{name}"

            entry = {"name": face.name, "base": face.base.describe(), "encoding_error_mm": enc_error,
                     "base_mesh": write("00-base.obj", verts, face.base.describe()), "edits": []}
            for k, step in enumerate(face.edits, start=1):
                start = time.perf_counter()
                result = edit(model, template, z, list(step.handles), step.options)
                stem = f"{k:02d}-{_slug(step.name)}"
                moved = np.linalg.norm(result.verts - verts, axis=1)
                row = {
                    "name": step.name,
                    "parts": list(result.parts),
                    "handles": [{"vertex": int(v), "target_mm": [round(float(c), 4) for c in t]}
                                for v, t in zip(result.vertices, result.targets)],
                    "delta_in_mm": result.delta_in,
                    "delta_out_mm": result.delta_out,
                    "residual_mm": result.residual,
                    "max_displacement_mm": float(moved.max()),
                    "iterations": result.iterations,
                    "seconds": result.seconds,
                    "loss_first": result.losses[0] if result.losses else None,
                    "loss_last": result.losses[-1] if result.losses else None,
                    "options": {"iterations": step.options.iterations, "lr": step.options.lr,
                                "w_reg": step.options.w_reg, "scope": step.options.scope,
                                "regularize": step.options.regularize, "solver": step.options.solver},
                    "mesh": write(f"{stem}.obj", result.verts, f"after edit {k} '{step.name}'"),
                }
                if pictures:
                    pic = heat_map(result.verts, template.tris, moved,
                                   title=f"{face.name} / {step.name}: in {result.delta_in:.2f}  out {result.delta_out:.2f} mm")
                    write_image(folder / f"{stem}-heat.png", pic)
                    row["heat_map"] = f"{folder.name}/{stem}-heat.png"
                row["wall_seconds"] = time.perf_counter() - start
                entry["edits"].append(row)
                z, verts = result.z, result.verts
                bar.update(1)
            report["faces"].append(entry)
        bar.close()
        edits = [e for f in report["faces"] for e in f["edits"]]
        if edits:
            report["summary"] = {k: float(np.mean([e[k] for e in edits]))
                                 for k in ("delta_in_mm", "delta_out_mm", "residual_mm", "seconds")}
            report["summary"]["edits"] = len(edits)
        atomic_write_bytes(stage / "report.json", (json.dumps(report, indent=1) + "\n").encode())
        atomic_write_bytes(stage / "report.html", report_html(report).encode())
    return report


def report_html(report: dict) -> str:
    """A self-contained page (pictures by relative path) for artists to look at."""
    e = html.escape
    out = ["<!doctype html><meta charset='utf-8'><title>facegen edit report</title>",
           "<style>body{font-family:sans-serif;margin:2em;color:#222}table{border-collapse:collapse;margin:1em 0}"
           "td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}td:first-child,th:first-child{text-align:left}"
           "img{max-width:100%;display:block;margin:.5em 0 1.5em}</style>",
           f"<h1>Edit report</h1><p>recipe <code>{e(report['recipe'])}</code>, model <code>{e(report['model'])}</code>, "
           f"template <code>{e(report['template'])}</code></p>",
           "<p>δ<sub>in</sub> / δ<sub>out</sub>: mean displacement of the vertices inside / outside the edited "
           "part(s), mm (thesis section 3.3). Residual: mean distance of the handles to their targets.</p>"]
    if "summary" in report:
        s = report["summary"]
        out.append(f"<p><b>{s['edits']} edits</b>: mean δ<sub>in</sub> {s['delta_in_mm']:.2f} mm, "
                   f"δ<sub>out</sub> {s['delta_out_mm']:.3f} mm, residual {s['residual_mm']:.2f} mm, "
                   f"{1000 * s['seconds']:.0f} ms per edit</p>")
    for face in report["faces"]:
        enc = f", encoding error {face['encoding_error_mm']:.2f} mm" if face["encoding_error_mm"] is not None else ""
        out.append(f"<h2>{e(face['name'])}</h2><p>base: {e(face['base'])}{enc}; mesh <code>{e(face['base_mesh'])}</code></p>")
        if not face["edits"]:
            continue
        out.append("<table><tr><th>edit</th><th>parts</th><th>handles</th><th>δ<sub>in</sub> mm</th>"
                   "<th>δ<sub>out</sub> mm</th><th>residual mm</th><th>iterations</th><th>ms</th></tr>")
        for r in face["edits"]:
            out.append(f"<tr><td>{e(r['name'])}</td><td>{e(', '.join(r['parts']))}</td><td>{len(r['handles'])}</td>"
                       f"<td>{r['delta_in_mm']:.2f}</td><td>{r['delta_out_mm']:.3f}</td><td>{r['residual_mm']:.2f}</td>"
                       f"<td>{r['iterations']}</td><td>{1000 * r['seconds']:.0f}</td></tr>")
        out.append("</table>")
        for r in face["edits"]:
            if "heat_map" in r:
                out.append(f"<img src='{e(r['heat_map'])}' alt='{e(r['name'])}'>")
    return "\n".join(out) + "\n"
