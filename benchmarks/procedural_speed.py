"""Seconds per atlas of the procedural albedo painter (issue 20), with its stage breakdown.

    OMP_NUM_THREADS=1 python benchmarks/procedural_speed.py --count 10 --threads 1 \
        --out benchmarks/results/procedural_speed.json

Times ``make_albedo(template, seed, index, tile_px)`` on items ``--start`` .. ``--start + --count - 1``
of set ``--seed`` after a warm-up item (which builds the per-size caches: texel surface, painter
plan), each also with ``to_srgb8`` (what `facegen sample` stores). Reports the median, minimum
and quartiles per atlas, the first (cold) item, and the median seconds per stage as the painter
reports them (``timings``). ``--threads`` sets the BLAS / OpenMP / torch threads (the painter
is numpy, one thread but for its BLAS products; a second thread splitting its blocks measured
no faster on the 2-core machine: the GIL between numpy calls). Against a painter without ``timings`` (the code before issue 20) the
breakdown comes from wrapping its known functions instead, and says so.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tile", type=int, default=1024, help="tile_px (atlas is tile x 2 tile)")
    ap.add_argument("--count", type=int, default=10, help="items timed after the warm-up")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=1, help="first timed index (the warm-up is index start - 1)")
    ap.add_argument("--threads", type=int, default=1, help="BLAS / OpenMP / torch threads")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/procedural_speed.json"))
    ap.add_argument("--label", default="", help="a note stored with the result (e.g. 'before')")
    return ap.parse_args()


def _wrap_stages(proc, stages: dict[str, float]) -> None:
    """Breakdown for a painter without ``timings``: time its known helpers by wrapping them."""
    import functools

    def timed(name, fn):
        @functools.wraps(fn)
        def inner(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                stages[name] = stages.get(name, 0.0) + time.perf_counter() - t
        return inner

    for attr, name in (("texel_surface", "surface"), ("region_geometry", "regions"),
                       ("_coarse_fields", "coarse_noise+upsample"), ("freckles_and_moles", "spots")):
        if hasattr(proc, attr):
            setattr(proc, attr, timed(name, getattr(proc, attr)))
    lut = proc.SkinLUT
    lut.lookup_log = timed("skin_lut", lut.lookup_log)
    noise_cls = proc.SurfaceNoise
    call, stretched = noise_cls.__call__, noise_cls.stretched

    def by_field(fn):
        def inner(self, name, *a, **k):
            key = f"noise:{name.rstrip('0123456789')}"
            t = time.perf_counter()
            try:
                return fn(self, name, *a, **k)
            finally:
                stages[key] = stages.get(key, 0.0) + time.perf_counter() - t
        return inner

    noise_cls.__call__ = by_field(call)
    noise_cls.stretched = by_field(stretched)


def main() -> None:
    args = _args()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)
    import inspect

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(Path(__file__).parent))
    from common import cpu_name

    from facegen.io import kit
    from facegen.template import load_template
    from facegen.texture import procedural as proc
    from facegen.texture.params import sample_albedo_params
    from facegen.texture.pixels import to_srgb8

    template = load_template(kit.find_kit())
    native = "timings" in inspect.signature(proc.render_albedo).parameters
    wrapped: dict[str, float] = {}
    if not native:
        _wrap_stages(proc, wrapped)

    def paint(index: int) -> tuple[float, float, dict[str, float]]:
        params = sample_albedo_params(args.seed, index)
        stages: dict[str, float] = {}
        wrapped.clear()
        t0 = time.perf_counter()
        if native:
            img = proc.render_albedo(template, params, args.tile, timings=stages)
        else:
            img = proc.render_albedo(template, params, args.tile)
        t1 = time.perf_counter()
        to_srgb8(img)
        t2 = time.perf_counter()
        if not native:
            stages = dict(wrapped)
            stages["other"] = (t1 - t0) - sum(v for k, v in stages.items() if not k.startswith("noise:"))
        return t1 - t0, t2 - t1, stages

    load_before = os.getloadavg()
    cold, cold_srgb, _ = paint(args.start - 1)
    times, srgb, per_stage = [], [], []
    for i in range(args.start, args.start + args.count):
        dt, ds, stages = paint(i)
        times.append(dt)
        srgb.append(ds)
        per_stage.append(stages)
        print(f"item {i}: {dt:.3f} s  (+ to_srgb8 {ds:.3f} s)", flush=True)
    load_after = os.getloadavg()
    names = list(dict.fromkeys(k for s in per_stage for k in s))
    breakdown = {k: round(statistics.median(s.get(k, 0.0) for s in per_stage), 4) for k in names}
    q = np.percentile(times, [25, 75])
    result = {
        "what": "procedural albedo painter, seconds per atlas (make_albedo), warm caches",
        "label": args.label,
        "tile_px": args.tile,
        "atlas": [args.tile, 2 * args.tile],
        "items": {"seed": args.seed, "indices": [args.start, args.start + args.count - 1]},
        "median_s": round(statistics.median(times), 4),
        "min_s": round(min(times), 4),
        "iqr_s": [round(float(q[0]), 4), round(float(q[1]), 4)],
        "to_srgb8_median_s": round(statistics.median(srgb), 4),
        "cold_first_item_s": round(cold, 3),
        "cold_to_srgb8_s": round(cold_srgb, 4),
        "stage_median_s": breakdown,
        "stage_source": "render_albedo(timings=...)" if native else "wrapped helpers (painter without timings)",
        "threads": args.threads,
        "machine": {"cpu": cpu_name(), "cpu_count": os.cpu_count(), "numpy": np.__version__,
                    "loadavg_before_after": [list(load_before), list(load_after)]},
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    print(json.dumps({k: result[k] for k in ("median_s", "min_s", "to_srgb8_median_s", "cold_first_item_s")}))
    for k, v in breakdown.items():
        print(f"  {k:24s} {1000 * v:8.1f} ms")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
