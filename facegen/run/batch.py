"""Batch runs of a recipe: shards, resume, worker processes, Ray, manifests (docs/batch.md).

Output folder (the names are facegen.run.names):

    run.json                      the recipe's models, item ids and items' hash (written first)
    recipe.yaml                   the recipe as run
    <id>/                         one folder per asset (facegen.run.heads.make_item)
    manifest/shard-K-of-N.jsonl   one line per finished item, appended after its folder is in place
    logs/shard-K-of-N.jsonl       per item: status, timings, the error of a failed one
    locks/                        run.lock, held briefly around the shared files; shard-K-of-N.lock
                                  while shard K/N runs (it holds the pid)
    manifest.jsonl                all shards' lines merged, by item (rewritten at the end of a run)
    report.json, report.html      the run report (facegen.run.report)

An item is computed in ``.staging/shard-K-of-N/`` and renamed into place, and its manifest line
is written only after that, so a run killed at any moment leaves whole assets and a manifest
that lists only those; ``--resume`` skips the items whose line still verifies (file hashes, the
item's recipe hash, the model hashes) and redoes the rest.

Shards may share a folder while they run: each holds its shard's lock for the whole run (a
second process on the same shard is refused), and the files they share (run.json, recipe.yaml,
manifest.jsonl, the report) are written only under the folder lock. A shard that joins running
shards must run the same recipe with the same N, and leaves run.json and recipe.yaml as they are.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..core.errors import BadInputError, WriteError
from ..io.lock import FileLock, holder_pid, lock_holder
from .manifest import append_line, manifest_entries, merge_manifests, verifies
from .names import (
    LOCKS_DIR,
    LOGS_DIR,
    MANIFEST_DIR,
    MANIFEST_JSONL,
    RECIPE_YAML,
    REPORT_HTML,
    REPORT_JSON,
    RUN_JSON,
    STAGING_DIR,
)
from .recipe import Recipe, hair_setting, item_id, item_spec, spec_hash
from .worker import init_worker, run_item, use_models

RUN_FORMAT = "facegen-run"
RUN_LOCK = "run.lock"  # in locks/: held while a process reads and writes the files every shard shares
_SHARD_LOCK = re.compile(r"^shard-(\d+)-of-(\d+)\.lock$")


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


def _shard_stem(shard) -> str:
    return f"shard-{shard[0]}-of-{shard[1]}"


def _shard_name(shard) -> str:
    return f"{_shard_stem(shard)}.jsonl"


def check_run_options(*, resume: bool, overwrite: bool) -> None:
    """--resume keeps what verifies and --overwrite redoes everything: one or the other."""
    if resume and overwrite:
        raise BadInputError("--resume keeps the items that verify, --overwrite redoes every item: pass one of them",
                            key="--overwrite")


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
    path = Path(out) / RUN_JSON
    try:
        run = json.loads(path.read_text())
    except FileNotFoundError:
        raise BadInputError("holds no facegen run (run.json)", path=out) from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise BadInputError("is not valid JSON", path=path) from None
    if not isinstance(run, dict) or run.get("format") != RUN_FORMAT or not isinstance(run.get("ids"), list):
        raise BadInputError(f"is not a {RUN_FORMAT} file", path=path)
    return run


def run_document(recipe: Recipe, models, specs: list[str]) -> dict:
    """run.json: the models, the seed, the item ids and one hash of every item's recipe hash
    (``specs``), so two runs with equal documents make the same items."""
    return {"format": RUN_FORMAT, "version": 1, "models": models.hashes, "seed": recipe.seed,
            "recipe": Path(recipe.file).name if recipe.file else None,
            "ids": [item_id(recipe, i) for i in range(recipe.count)],
            "items_hash": hashlib.sha256(" ".join(specs).encode()).hexdigest()[:16]}


def same_run(a: dict, b: dict) -> bool:
    """Do two run.json documents describe the same items? (The recipe's file name aside: a
    shard may run a copy of it.)"""
    return {k: v for k, v in a.items() if k != "recipe"} == {k: v for k, v in b.items() if k != "recipe"}


def check_folder(out: Path, run_doc: dict, items: list[int], shard: tuple[int, int], *, resume: bool,
                 overwrite: bool, running: dict[str, int] | None = None) -> None:
    """Refuse (exit 2) an output folder this shard must not write into; reads only.

    ``running``: {shard lock name: pid} of the other shards writing into the folder now (known
    only under the folder lock).
    """
    if out.exists() and not out.is_dir():
        raise BadInputError("is a file, expected an output folder", path=out)
    try:
        names = [p.name for p in out.iterdir()] if out.is_dir() else []
    except OSError as e:
        raise WriteError(f"cannot read the output folder ({e.strerror})", path=out) from None
    # Hidden staging and the locks are all a run killed before its run.json leaves.
    if not [n for n in names if not n.startswith(".") and n != LOCKS_DIR]:
        return
    if not (out / RUN_JSON).is_file():
        raise BadInputError("is not empty and holds no facegen run (run.json); choose another folder", path=out)
    try:
        earlier: dict | None = read_run(out)
    except BadInputError:
        earlier = None
    same = earlier is not None and same_run(earlier, run_doc)
    for name, pid in sorted((running or {}).items()):
        m = _SHARD_LOCK.match(name)
        who = f"shard {m.group(1)}/{m.group(2)} (process {pid})" if m else f"process {pid}"
        if not same:
            raise BadInputError(f"{who} is writing another recipe's run here: wait for it to finish or choose "
                                "another folder", path=out)
        if overwrite:
            raise BadInputError(f"--overwrite would delete the manifests {who} is writing: wait for it to finish",
                                path=out)
        if m and int(m.group(2)) != shard[1]:
            raise BadInputError(f"{who} is writing here: shards that run at the same time must split the items "
                                f"the same way (--shard K/{m.group(2)}), or both would compute the same items", path=out)
    if resume or overwrite:
        return
    if not same:
        raise BadInputError("holds an earlier run of another recipe (run.json): pass --resume to continue it with "
                            "this recipe or --overwrite to redo every item", path=out)
    done = manifest_entries(out).keys() & set(items)
    if done:
        raise BadInputError(f"holds an earlier run of these items ({len(done)} of the {len(items)} of shard "
                            f"{shard[0]}/{shard[1]} are done): pass --resume to continue it or --overwrite to redo "
                            "every item", path=out)


# --- disk space -------------------------------------------------------------------------------

# What one asset's files take, measured on the shipped models (docs/batch.md, "Disk space"): the
# largest of 3 heads per configuration, rounded up. Mesh files grow with the vertices written
# (the skin's, or the complete head's), albedo PNGs with their pixels.
OBJ_BYTES_PER_VERT = 105  # OBJ: 96.7 (skin, 11 248 vertices), 101.7 (head, 26 719)
GLB_BYTES_PER_VERT = 50  # GLB without its maps: 45.2 and 46.8
MORPH_BYTES_PER_VERT = 13  # GLB, per expression shape: 12.5 and 9.4
ALBEDO_BYTES_PER_PX = {"gan": 0.7, "procedural": 1.1}  # PNG: at most 0.68 (GAN) and 1.04 (procedural)
FLAT_ALBEDO_BYTES = 1_000  # textures off: a 64 px grey map, 239 bytes
INTERIOR_MAPS_BYTES = 500_000  # eyes, lashes, teeth and gums, sockets, occlusion: 489 223 (in the GLB again)
MTL_BYTES = 1_000  # 890
THUMB_BYTES = 80_000  # 67 k
HEAT_MAP_BYTES = 100_000  # per edit: 79 k
HAIR_MAP_BYTES = 60_000  # the strand map of a head with hair cards: 46 k (in the GLB again)
ITEM_BOOKKEEPING_BYTES = 16_000  # its manifest and log lines, its share of the report
RUN_BYTES = 1_000_000  # run.json, recipe.yaml, the report's frame
HEADROOM = 1.25  # other models and maps compress differently


def item_bytes(recipe: Recipe, models, index: int, pictures: bool) -> int:
    """The estimated size of item ``index``'s files (before the headroom)."""
    verts = len(models.interior.neutral) if models.interior is not None else models.template.n_verts
    tex = recipe.textures
    if not tex.enabled:
        albedo = FLAT_ALBEDO_BYTES
    else:
        px = tex.resolution or 1024
        if tex.resolution is None and tex.source == "gan" and models.gan is not None:
            from .heads import full_tile_px

            px = full_tile_px(models.gan, models.upscaler)
        albedo = int(ALBEDO_BYTES_PER_PX.get(tex.source, 1.5) * 2 * px * px)
    maps = INTERIOR_MAPS_BYTES if models.interior is not None else 0
    hair = hair_setting(recipe)
    if models.hair is not None and hair is not None:  # the item's own style: cards or none
        from .heads import random_key

        style = hair.style_for(recipe.seed, random_key(recipe, index))
        if style != "none":
            verts += models.hair.get(style, hair.density).topology.n_verts
            maps += HAIR_MAP_BYTES
    # Each level of detail repeats a share of the head's vertices (in the GLB, and as its own OBJ).
    verts += sum(len(lod.used) for lod in models.lods)
    size = albedo + maps + ITEM_BOOKKEEPING_BYTES  # the PNG files are written with either format
    if "obj" in recipe.formats:
        size += OBJ_BYTES_PER_VERT * verts + MTL_BYTES
    if "glb" in recipe.formats:
        size += GLB_BYTES_PER_VERT * verts + albedo + maps  # the GLB embeds the maps
        if recipe.expressions:
            size += MORPH_BYTES_PER_VERT * verts * len(models.expressions or ())
    if pictures:
        size += THUMB_BYTES
    if index < len(recipe.faces) and recipe.faces[index].edits:
        size += OBJ_BYTES_PER_VERT * models.template.n_verts  # the head before its edits
        size += HEAT_MAP_BYTES * len(recipe.faces[index].edits) if pictures else 0
    return size


def _folder_bytes(folder: Path) -> int:
    try:
        return sum(p.stat().st_size for p in folder.iterdir() if p.is_file())
    except OSError:
        return 0


def _to_do(out: Path, recipe: Recipe, items: list[int], specs: list[str], models, resume: bool) -> list[int]:
    """The items a run will write, at a glance: with --resume, those its manifests do not list
    as done (no file is hashed here; a tampered item is redone within the headroom)."""
    if not resume or not out.is_dir():
        return items
    entries = manifest_entries(out)

    def done(i):
        e = entries.get(i)
        return (e is not None and e.get("id") == item_id(recipe, i) and e.get("recipe") == specs[i]
                and e.get("models") == models.hashes and (out / str(e["id"])).is_dir())

    return [i for i in items if not done(i)]


def check_space(out: Path, recipe: Recipe, models, todo: list[int], pictures: bool) -> None:
    """Refuse (exit 4) a run whose assets cannot fit in the free space of ``out``'s disk. An item
    that is redone replaces its folder, so that folder's size counts as free."""
    try:
        present = {p.name for p in out.iterdir()} if out.is_dir() else set()
    except OSError:
        present = set()
    random_head = item_bytes(recipe, models, len(recipe.faces), pictures)  # every random head's estimate
    need = 0.0
    for i in todo:
        aid = item_id(recipe, i)
        size = HEADROOM * (random_head if i >= len(recipe.faces) else item_bytes(recipe, models, i, pictures))
        need += max(0.0, size - _folder_bytes(out / aid)) if aid in present else size
    if not need:
        return
    need += RUN_BYTES
    probe = out
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return  # no figure to check against; the writes themselves still stop at a full disk (exit 4)
    if need > free:
        raise WriteError(f"{len(todo)} assets need about {_size(need)} (about {_size(need / len(todo))} each, with "
                         f"headroom), and {_size(free)} is free: free some space, choose another folder, lower the "
                         "count or the texture resolution, or pass --no-space-check", path=out)


def _size(n: float) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e9 else f"{n / 1e6:.1f} MB"


# --- starting and finishing a shard -------------------------------------------------------------

def start_shard(out: Path, recipe: Recipe, models, run_doc: dict, specs: list[str], shard: tuple[int, int], *,
                resume: bool, overwrite: bool, pictures: bool, space_check: bool) -> FileLock:
    """Check the output folder and the free space, take the shard's lock, write run.json and
    recipe.yaml. Returns the held lock. Nothing is written on a refusal."""
    from ..io.atomic import atomic_write_bytes

    items = shard_items(recipe.count, shard)
    locks = out / LOCKS_DIR

    def check(running):
        check_folder(out, run_doc, items, shard, resume=resume, overwrite=overwrite, running=running)
        if space_check:
            todo = items if overwrite else _to_do(out, recipe, items, specs, models, resume)
            check_space(out, recipe, models, todo, pictures)

    if not locks.is_dir():
        check(None)  # before the first write: a refused folder stays as it was
    run_lock = FileLock(locks / RUN_LOCK)
    run_lock.acquire()  # no other shard starts or finishes meanwhile
    try:
        me = locks / f"{_shard_stem(shard)}.lock"
        running = {p.name: pid for p in sorted(locks.glob("shard-*.lock")) if (pid := lock_holder(p)) is not None}
        if me.name in running:
            raise BadInputError(f"shard {shard[0]}/{shard[1]} is being written by process {running[me.name] or '?'} "
                                f"(lock {me}): wait for it to finish or stop it", path=out)
        check(running)
        lock = FileLock(me)
        if not lock.acquire(wait=False):  # someone who does not wait on the folder lock
            raise BadInputError(f"shard {shard[0]}/{shard[1]} is being written by process "
                                f"{holder_pid(me) or '?'} (lock {me})", path=out)
        try:
            _clean(out, shard, alone=not running)
            if not running:  # a running shard's run.json and recipe.yaml are those of this recipe: left as they are
                if overwrite and (out / MANIFEST_DIR).is_dir():
                    for p in (out / MANIFEST_DIR).glob("*.jsonl"):
                        p.unlink()
                    (out / MANIFEST_JSONL).unlink(missing_ok=True)
                atomic_write_bytes(out / RUN_JSON, (json.dumps(run_doc, indent=1, sort_keys=True) + "\n").encode())
                atomic_write_bytes(out / RECIPE_YAML, recipe_text(recipe).encode())
        except BaseException:
            lock.release(remove=True)
            raise
    except BaseException:
        _tidy_locks(locks, run_lock)
        raise
    finally:
        run_lock.release()
    return lock


def _tidy_locks(locks: Path, run_lock: FileLock) -> None:
    """With the folder lock held: when no shard is running, remove the lock files and their
    folder (those a killed run left too), so a finished run folder holds none."""
    running = [p for p in locks.glob("shard-*.lock") if lock_holder(p, remove_free=True) is not None]
    if not running:
        run_lock.release(remove=True)
        try:
            locks.rmdir()
        except OSError:
            pass


def _clean(out: Path, shard, *, alone: bool) -> None:
    """Remove what killed runs left: this shard's staged items (nobody else writes there), every
    shard's when no other is running, and half-written shared files (written only under the
    folder lock, which the caller holds)."""
    staging = out / STAGING_DIR
    shutil.rmtree(staging / _shard_stem(shard), ignore_errors=True)
    if alone:
        shutil.rmtree(staging, ignore_errors=True)
    for name in (RUN_JSON, RECIPE_YAML, MANIFEST_JSONL, REPORT_JSON, REPORT_HTML):
        for tmp in out.glob(f".{name}.*.tmp"):  # facegen.io.atomic's temporary names
            tmp.unlink(missing_ok=True)


def finish_run(out: Path, count: int, run_doc: dict, shard_lock: FileLock) -> dict:
    """Merge every shard's manifest and write the report, under the folder lock (a merge that
    read fewer lines must not land after one that read more); then let go of the shard."""
    from .report import write_report

    run_lock = FileLock(out / LOCKS_DIR / RUN_LOCK)
    run_lock.acquire()
    try:
        return write_report(out, run_doc, merge_manifests(out, count))
    finally:
        shard_lock.release(remove=True)
        _tidy_locks(out / LOCKS_DIR, run_lock)
        run_lock.release()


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
    if recipe.lods:
        lines.append(f"lods: {recipe.lods}")
    if recipe.hair is not None:  # --hair given; without it the default applies on reading too
        hair = recipe.hair
        lines.append(f"hair: {{style: {hair.style}, density: {hair.density}"
                     + (f", grey: {hair.grey}" if hair.grey is not None else "") + "}")
    if recipe.model:
        lines.insert(2, f"model: {recipe.model}")
    return "\n".join(lines) + "\n"


def run_batch(recipe: Recipe, models, *, shard=(1, 1), resume: bool = False, overwrite: bool = False,
              jobs: int = 1, backend: str = "local", pictures: bool = True, progress: bool = True,
              src=None, model_name=None, space_check: bool = True) -> RunResult:
    """Run the recipe's items of ``shard`` into ``recipe.out``; see the module docstring.

    ``models`` (facegen.run.heads.Models) are loaded by the caller, so a missing model fails before
    anything is written; worker processes load their own copy. A full disk stops the run with a
    WriteError once the failed item is logged and the report written (as far as they fit).
    """
    check_run_options(resume=resume, overwrite=overwrite)
    out = Path(recipe.out)
    started = time.perf_counter()
    specs = [spec_hash(item_spec(recipe, i)) for i in range(recipe.count)]
    run_doc = run_document(recipe, models, specs)
    lock = start_shard(out, recipe, models, run_doc, specs, shard, resume=resume, overwrite=overwrite,
                       pictures=pictures, space_check=space_check)
    try:
        return _run_shard(recipe, models, out, run_doc, specs, shard, lock, started, resume=resume, jobs=jobs,
                          backend=backend, pictures=pictures, progress=progress, src=src, model_name=model_name)
    finally:
        lock.release()


def _run_shard(recipe, models, out, run_doc, specs, shard, lock, started, *, resume, jobs, backend, pictures, progress,
               src, model_name) -> RunResult:
    from tqdm import tqdm

    result = RunResult(out)
    todo = []
    existing = manifest_entries(out) if resume else {}
    for i in shard_items(recipe.count, shard):
        e = existing.get(i)
        if e is not None and e.get("id") == item_id(recipe, i) and verifies(out, e, specs[i], models.hashes):
            result.skipped.append(i)
        else:
            todo.append(i)
    manifest = out / MANIFEST_DIR / _shard_name(shard)
    log = out / LOGS_DIR / _shard_name(shard)
    stage = out / STAGING_DIR / _shard_stem(shard)
    bar = tqdm(total=len(todo), desc=f"assets (shard {shard[0]}/{shard[1]})", unit="head", disable=not progress)
    unlogged = []

    def record(row):
        try:
            append_line(log, {k: v for k, v in row.items() if k != "entry"})
        except WriteError:
            if not row.get("fatal"):
                raise
            unlogged.append(row["id"])  # the disk is full: say so with the error below
        if row.get("fatal"):
            result.failed.append(row)
            raise WriteError(f"item {row['index']} ({row['id']}): {row['error']}")
        if row["status"] == "ok":
            append_line(manifest, row["entry"])  # last: the item is complete
            result.done.append(row["index"])
        else:
            result.failed.append(row)
            bar.write(f"item {row['index']} ({row['id']}) failed: {row['error']}")
        bar.update(1)

    stopped: WriteError | None = None
    try:
        if backend == "ray":
            from .ray_backend import run_ray

            run_ray(recipe, todo, out, pictures, src, model_name, jobs, record, stage)
        elif jobs <= 1 or len(todo) <= 1:
            use_models(models)
            for i in todo:
                record(run_item(recipe, i, out, pictures, stage_root=stage))
        else:
            _run_pool(recipe, todo, out, pictures, src, model_name, jobs, record, stage)
    except WriteError as e:
        stopped = e
    finally:
        bar.close()
        for folder in (stage, stage.parent):  # only when empty: another shard may be writing beside us
            try:
                folder.rmdir()
            except OSError:
                pass
    result.seconds = time.perf_counter() - started
    try:
        finish_run(out, recipe.count, run_doc, lock)
        report_note = f"report: {out / REPORT_HTML}"
    except WriteError as e:
        if stopped is None:
            raise
        report_note = f"the report could not be written either ({e})"
    if stopped is not None:
        notes = [f"the run stopped after {len(result.done)} assets"]
        if result.failed and result.failed[-1].get("fatal"):
            notes.append(f"its log line could not be written either ({log})" if unlogged
                         else f"the failed item is logged in {log}")
        raise WriteError("; ".join([str(stopped), *notes, report_note])) from None
    return result


def _run_pool(recipe, todo, out, pictures, src, model_name, jobs, record, stage) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = mp.get_context("spawn")  # torch and OpenMP do not survive fork
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=init_worker,
                             initargs=(recipe, src, model_name)) as pool:
        futures = {pool.submit(run_item, recipe, i, out, pictures, src, model_name, stage): i for i in todo}
        try:
            for f in as_completed(futures):
                record(f.result())
        except BaseException:
            for f in futures:
                f.cancel()
            raise
