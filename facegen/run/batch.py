"""Batch runs of a recipe: shards, resume, worker processes, Ray, manifests (docs/batch.md).

Output folder:

    run.json                      the recipe's models and template (written first)
    recipe.yaml                   the recipe as run
    <id>/                         one folder per asset (facegen.run.heads.make_item)
    manifest/shard-K-of-N.jsonl   one line per finished item, appended after its folder is in place
    logs/shard-K-of-N.jsonl       per item: status, timings, the error of a failed one
    manifest.jsonl                all shards' lines merged, by item (rewritten at the end of a run)
    report.json, report.html      the run report (facegen.run.report)

An item is computed in ``.staging/`` and renamed into place, and its manifest line is written
only after that, so a run killed at any moment leaves whole assets and a manifest that lists
only those; ``--resume`` skips the items whose line still verifies (file hashes, the item's
recipe hash, the model hashes) and redoes the rest.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..core.errors import BadInputError
from .manifest import append_line, manifest_entries, merge_manifests, verifies
from .recipe import Recipe, item_id, item_spec, spec_hash
from .worker import init_worker, run_item, use_models

RUN_FORMAT = "facegen-run"


def parse_shard(text: str | None) -> tuple[int, int]:
    """'k/n' (1-based) -> (k, n)."""
    if text is None:
        return 1, 1
    try:
        k, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise BadInputError(f"'{text}': expected K/N, e.g. 2/3", key="--shard") from None
    if not 1 <= k <= n:
        raise BadInputError(f"'{text}': K must be between 1 and N", key="--shard")
    return k, n


def shard_items(count: int, shard: tuple[int, int]) -> list[int]:
    """Items of shard k of n: every n-th item starting at k-1 (balances named faces and edits)."""
    k, n = shard
    return list(range(k - 1, count, n))


def _shard_name(shard) -> str:
    return f"shard-{shard[0]}-of-{shard[1]}.jsonl"


# --- manifests ----------------------------------------------------------------------------------


# --- one item, in whichever process -------------------------------------------------------------


# --- the run ----------------------------------------------------------------------------------

@dataclass
class RunResult:
    out: Path
    done: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    seconds: float = 0.0


def read_run(out: Path) -> dict:
    """A run folder's run.json, checked."""
    path = Path(out) / "run.json"
    try:
        run = json.loads(path.read_text())
    except FileNotFoundError:
        raise BadInputError("holds no facegen run (run.json)", path=out) from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise BadInputError("is not valid JSON", path=path) from None
    if not isinstance(run, dict) or run.get("format") != RUN_FORMAT or not isinstance(run.get("ids"), list):
        raise BadInputError(f"is not a {RUN_FORMAT} file", path=path)
    return run


def prepare_out(out: Path, recipe: Recipe, run_doc: dict, *, resume: bool, overwrite: bool) -> None:
    """Check the output folder and write run.json and recipe.yaml. Nothing is written on a refusal."""
    from ..io.atomic import atomic_write_bytes

    if out.exists() and not out.is_dir():
        raise BadInputError("is a file, expected an output folder", path=out)
    run_json = out / "run.json"
    if out.is_dir() and any(p for p in out.iterdir() if not p.name.startswith(".")):
        if not run_json.is_file():
            raise BadInputError("is not empty and holds no facegen run (run.json); choose another folder", path=out)
        if not (resume or overwrite):
            raise BadInputError("holds an earlier run: pass --resume to continue it or --overwrite to redo "
                                "every item", path=out)
    if overwrite and (out / "manifest").is_dir():
        for p in (out / "manifest").glob("*.jsonl"):
            p.unlink()
        (out / "manifest.jsonl").unlink(missing_ok=True)
    atomic_write_bytes(run_json, (json.dumps(run_doc, indent=1, sort_keys=True) + "\n").encode())
    atomic_write_bytes(out / "recipe.yaml", recipe_text(recipe).encode())


def recipe_text(recipe: Recipe) -> str:
    if recipe.file is not None and Path(recipe.file).is_file():
        return Path(recipe.file).read_text()
    tex = recipe.textures
    lines = ["# the recipe of `facegen sample` with options", "version: 1", f"seed: {recipe.seed}",
             f"formats: [{', '.join(recipe.formats)}]", f"expressions: {str(recipe.expressions).lower()}",
             *([f"interior: {str(recipe.interior).lower()}"] if recipe.interior is not None else []),
             f"textures: {{enabled: {str(tex.enabled).lower()}, source: {tex.source}"
             + (f", resolution: {tex.resolution}" if tex.resolution else "") + "}",
             f"random: {{count: {recipe.random_count}, temperature: {recipe.random_temperature}}}"]
    if recipe.model:
        lines.insert(2, f"model: {recipe.model}")
    return "\n".join(lines) + "\n"


def run_batch(recipe: Recipe, models, *, shard=(1, 1), resume: bool = False, overwrite: bool = False,
              jobs: int = 1, backend: str = "local", pictures: bool = True, progress: bool = True,
              src=None, model_name=None) -> RunResult:
    """Run the recipe's items of ``shard`` into ``recipe.out``; see the module docstring.

    ``models`` (facegen.run.heads.Models) are loaded by the caller, so a missing model fails before
    anything is written; worker processes load their own copy.
    """
    from tqdm import tqdm

    from .report import write_report

    out = Path(recipe.out)
    started = time.perf_counter()
    run_doc = {"format": RUN_FORMAT, "version": 1, "models": models.hashes, "seed": recipe.seed,
               "recipe": Path(recipe.file).name if recipe.file else None,
               "ids": [item_id(recipe, i) for i in range(recipe.count)]}
    prepare_out(out, recipe, run_doc, resume=resume, overwrite=overwrite)
    if shard == (1, 1):
        shutil.rmtree(out / ".staging", ignore_errors=True)  # a killed run's half items; nobody else writes here
    result = RunResult(out)
    todo = []
    existing = manifest_entries(out) if resume else {}
    for i in shard_items(recipe.count, shard):
        e = existing.get(i)
        if e is not None and e.get("id") == item_id(recipe, i) and \
                verifies(out, e, spec_hash(item_spec(recipe, i)), models.hashes):
            result.skipped.append(i)
        else:
            todo.append(i)
    manifest = out / "manifest" / _shard_name(shard)
    log = out / "logs" / _shard_name(shard)
    bar = tqdm(total=len(todo), desc=f"assets (shard {shard[0]}/{shard[1]})", unit="head", disable=not progress)

    def record(row):
        append_line(log, {k: v for k, v in row.items() if k != "entry"})
        if row["status"] == "ok":
            append_line(manifest, row["entry"])  # last: the item is complete
            result.done.append(row["index"])
        else:
            result.failed.append(row)
            bar.write(f"item {row['index']} ({row['id']}) failed: {row['error']}")
        bar.update(1)

    try:
        if backend == "ray":
            from .ray_backend import run_ray

            run_ray(recipe, todo, out, pictures, src, model_name, jobs, record)
        elif jobs <= 1 or len(todo) <= 1:
            use_models(models)
            for i in todo:
                record(run_item(recipe, i, out, pictures))
        else:
            _run_pool(recipe, todo, out, pictures, src, model_name, jobs, record)
    finally:
        bar.close()
        try:
            (out / ".staging").rmdir()  # only when empty: another shard may be writing beside us
        except OSError:
            pass
    result.seconds = time.perf_counter() - started
    rows = merge_manifests(out, recipe.count)
    write_report(out, run_doc, rows)
    return result


def _run_pool(recipe, todo, out, pictures, src, model_name, jobs, record) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = mp.get_context("spawn")  # torch and OpenMP do not survive fork
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=init_worker,
                             initargs=(recipe, src, model_name)) as pool:
        futures = {pool.submit(run_item, recipe, i, out, pictures, src, model_name): i for i in todo}
        try:
            for f in as_completed(futures):
                record(f.result())
        except BaseException:
            for f in futures:
                f.cancel()
            raise
