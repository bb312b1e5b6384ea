"""The run report of a batch run: report.json and a self-contained report.html.

Built from the merged manifest (what is on disk) and the shards' logs (timings, failures), so
`facegen report OUT` rebuilds it after shards ran on different machines and were copied into
one folder.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write_bytes
from .manifest import read_jsonl


def _logs(out: Path) -> tuple[dict[int, dict], dict[int, dict]]:
    """(latest ok row, latest failed row) per item index over every shard log."""
    ok: dict[int, dict] = {}
    failed: dict[int, dict] = {}
    for path in sorted((out / "logs").glob("*.jsonl")) if (out / "logs").is_dir() else []:
        for row in read_jsonl(path):
            i = row.get("index")
            if not isinstance(i, int):
                continue
            if row.get("status") == "ok":
                ok[i] = row
                failed.pop(i, None)
            else:
                failed[i] = row
    return ok, failed


def build_report(out: Path, run: dict, rows: list[dict]) -> dict:
    """``run``: the run folder's run.json (models, seed, item ids)."""
    ok_logs, failed_logs = _logs(out)
    present = {r["index"] for r in rows}
    items = []
    for r in rows:
        log = ok_logs.get(r["index"], {})
        items.append({**r, "seconds": log.get("seconds"), "wall_seconds": log.get("wall_seconds")})
    timed = [it for it in items if it["seconds"]]
    timing = None
    if timed:
        keys = sorted({k for it in timed for k in it["seconds"]})
        timing = {"items": len(timed),
                  "mean_item_seconds": float(np.mean([it["wall_seconds"] for it in timed])),
                  "median_item_seconds": float(np.median([it["wall_seconds"] for it in timed])),
                  "breakdown_mean_seconds": {k: float(np.mean([it["seconds"].get(k, 0.0) for it in timed]))
                                             for k in keys}}
    edits = [e for it in items for e in it["metrics"].get("edits", [])]
    summary = None
    if edits:
        summary = {"edits": len(edits), **{k: float(np.mean([e[k] for e in edits]))
                                           for k in ("delta_in_mm", "delta_out_mm", "residual_mm")}}
    return {
        "format": "facegen-run-report", "version": 1,
        "recipe": run.get("recipe") or "facegen sample (options)",
        "seed": run["seed"], "count": len(run["ids"]), "models": run["models"],
        "written": len(rows),
        "missing": [aid for i, aid in enumerate(run["ids"]) if i not in present],
        "failed": [{"index": i, "id": f["id"], "error": f["error"]} for i, f in sorted(failed_logs.items())
                   if i not in present],
        "timing": timing, "edits": summary, "items": items,
    }


def write_report(out: Path, run: dict, rows: list[dict]) -> dict:
    report = build_report(out, run, rows)
    atomic_write_bytes(out / "report.json", (json.dumps(report, indent=1) + "\n").encode())
    atomic_write_bytes(out / "report.html", report_html(report).encode())
    return report


def report_html(report: dict) -> str:
    """A page for artists: thumbnails of every head, the edits with their heat maps, failures."""
    e = html.escape
    out = ["<!doctype html><meta charset='utf-8'><title>facegen run report</title>",
           "<style>body{font-family:sans-serif;margin:2em;color:#222}table{border-collapse:collapse;margin:1em 0}"
           "td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}td:first-child,th:first-child{text-align:left}"
           ".grid{display:flex;flex-wrap:wrap;gap:10px}.head{font-size:12px;width:512px}"
           ".head img{width:512px;display:block}.heat{max-width:100%;display:block;margin:.3em 0 1em}"
           ".bad{color:#a00}</style>",
           f"<h1>facegen run</h1><p>recipe <code>{e(report['recipe'])}</code>, seed {report['seed']}, "
           f"{report['written']} of {report['count']} assets written.</p>",
           "<p>models: " + ", ".join(f"{e(k)} <code>{e(str(v))}</code>" for k, v in sorted(report["models"].items()))
           + "</p>"]
    t = report.get("timing")
    if t:
        parts = ", ".join(f"{e(k)} {1000 * v:.0f} ms" for k, v in t["breakdown_mean_seconds"].items())
        out.append(f"<p>time per asset: mean {t['mean_item_seconds']:.2f} s, median {t['median_item_seconds']:.2f} s "
                   f"over {t['items']} ({parts}).</p>")
    if report["failed"]:
        out.append("<h2 class='bad'>Failed</h2><ul>" + "".join(
            f"<li class='bad'>{e(f['id'])} (item {f['index']}): {e(f['error'])}</li>" for f in report["failed"]) + "</ul>")
    if report["missing"] and len(report["missing"]) > len(report["failed"]):
        out.append(f"<p>{len(report['missing'])} items not written yet (other shards, or a run to resume).</p>")
    s = report.get("edits")
    if s:
        out.append(f"<h2>Edits</h2><p>{s['edits']} edits: mean δ<sub>in</sub> {s['delta_in_mm']:.2f} mm, "
                   f"δ<sub>out</sub> {s['delta_out_mm']:.3f} mm, handle residual {s['residual_mm']:.2f} mm. "
                   "δ<sub>in</sub> / δ<sub>out</sub>: mean displacement of the vertices inside / outside the edited "
                   "part(s) (thesis section 3.3).</p>")
        out.append("<table><tr><th>head</th><th>edit</th><th>parts</th><th>δ<sub>in</sub> mm</th>"
                   "<th>δ<sub>out</sub> mm</th><th>residual mm</th><th>iterations</th></tr>")
        for it in report["items"]:
            for r in it["metrics"].get("edits", []):
                out.append(f"<tr><td>{e(it['id'])}</td><td>{e(r['name'])}</td><td>{e(', '.join(r['parts']))}</td>"
                           f"<td>{r['delta_in_mm']:.2f}</td><td>{r['delta_out_mm']:.3f}</td>"
                           f"<td>{r['residual_mm']:.2f}</td><td>{r['iterations']}</td></tr>")
        out.append("</table>")
    out.append("<h2>Heads</h2><div class='grid'>")
    for it in report["items"]:
        aid = it["id"]
        files = it["files"]
        links = " ".join(f"<a href='{e(aid)}/{e(n)}'>{e(n.rsplit('.', 1)[-1])}</a>" for n in files
                         if n in (f"{aid}.glb", f"{aid}.obj"))
        cell = ["<div class='head'>"]
        if f"{aid}_thumb.png" in files:
            cell.append(f"<img src='{e(aid)}/{e(aid)}_thumb.png' alt='{e(aid)}'>")
        m = it["metrics"]
        what = e(m.get("base", "random head"))
        cell.append(f"<b>{e(aid)}</b> — {what} {links}")
        for r in m.get("edits", []):
            if "heat_map" in r:
                cell.append(f"<img class='heat' src='{e(aid)}/{e(r['heat_map'])}' alt='{e(r['name'])}'>")
        cell.append("</div>")
        out.append("".join(cell))
    out.append("</div>")
    return "\n".join(out) + "\n"
