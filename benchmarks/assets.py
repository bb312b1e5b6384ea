"""End-to-end cost of textured assets: `facegen sample` as a whole process, per asset, and its
scaling with --jobs; the per-stage breakdown from the run report.

    python benchmarks/assets.py --count 40 --out benchmarks/results/assets.json
    python benchmarks/assets.py --count 41 --repeats 5 --compare=--no-interior \
        --out benchmarks/results/assets-interior.json

Each configuration runs `facegen sample --count N` into a fresh folder (default models: shape,
texture GAN, upscaler; OBJ + glTF + thumbnails) and is timed from outside (wall clock, process
start and model loading included). Per-asset time = (wall - wall of a 1-asset run) / (N - 1),
so start-up is not spread over the crowd; the report's breakdown is the mean inside one item.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import cpu_name  # noqa: E402


def run_sample(count: int, jobs: int, extra: list[str]) -> tuple[float, dict]:
    out = Path(tempfile.mkdtemp(prefix="facegen-bench-")) / "heads"
    cmd = [sys.executable, "-c", "import sys; from facegen.commands import main; sys.exit(main())", "sample",
           "--count", str(count), "--seed", "0", "--out", str(out), "--jobs", str(jobs), *extra]
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    report = json.loads((out / "report.json").read_text())
    shutil.rmtree(out.parent, ignore_errors=True)
    return wall, report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=40)
    ap.add_argument("--jobs", default="1,2", help="comma-separated --jobs values")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/assets.json"))
    ap.add_argument("--extra", default="", help="more `facegen sample` options, e.g. '--expressions'")
    ap.add_argument("--compare", default="",
                    help="instead: per-item cost of leaving these options out, e.g. '--no-interior' "
                         "(--repeats pairs of runs in turn; median item times)")
    args = ap.parse_args()
    extra = args.extra.split()
    if args.compare:
        return compare(args, extra, args.compare.split())
    rows = []
    base = min(run_sample(1, 1, extra)[0] for _ in range(args.repeats))
    for jobs in (int(j) for j in args.jobs.split(",")):
        walls, report = [], None
        for _ in range(args.repeats):
            wall, report = run_sample(args.count, jobs, extra)
            walls.append(wall)
        wall = min(walls)
        rows.append({"jobs": jobs, "count": args.count, "wall_s": round(wall, 2), "walls_s": [round(w, 2) for w in walls],
                     "per_asset_s": round((wall - base) / (args.count - 1), 3),
                     "assets_per_minute": round(60 * args.count / wall, 1),
                     "breakdown_mean_s": {k: round(v, 4) for k, v in report["timing"]["breakdown_mean_seconds"].items()},
                     "item_mean_s": round(report["timing"]["mean_item_seconds"], 3)})
        print(json.dumps(rows[-1]))
    result = {"command": "python benchmarks/assets.py " + " ".join(sys.argv[1:]), "cpu": cpu_name(),
              "cores": os.cpu_count(), "one_asset_run_s": round(base, 2), "runs": rows,
              "note": "min over repeats; per_asset_s excludes process start and model loading"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


def compare(args, extra: list[str], options: list[str]) -> None:
    """A (``extra``) against B (``extra`` + ``options``), run in turn A B A B ...: the difference
    of their run reports' median item times (inside the process: start-up, model loading and the
    first item's one-off work are left out; whole-process walls of short runs vary by seconds)."""
    pairs = []
    for _ in range(args.repeats):
        _, ra = run_sample(args.count, 1, extra)
        _, rb = run_sample(args.count, 1, extra + options)
        ta, tb = ra["timing"], rb["timing"]
        pairs.append({"a_median_item_s": round(ta["median_item_seconds"], 4),
                      "b_median_item_s": round(tb["median_item_seconds"], 4),
                      "a_minus_b_ms": round(1e3 * (ta["median_item_seconds"] - tb["median_item_seconds"]), 1),
                      "a_breakdown_mean_s": {k: round(v, 4) for k, v in ta["breakdown_mean_seconds"].items()},
                      "b_breakdown_mean_s": {k: round(v, 4) for k, v in tb["breakdown_mean_seconds"].items()}})
        print(json.dumps(pairs[-1]))
    diffs = sorted(p["a_minus_b_ms"] for p in pairs)
    result = {"command": "python benchmarks/assets.py " + " ".join(sys.argv[1:]), "cpu": cpu_name(),
              "cores": os.cpu_count(), "a": ["facegen", "sample", *extra], "b": ["facegen", "sample", *extra, *options],
              "count": args.count, "jobs": 1, "pairs": pairs,
              "a_minus_b_median_item_ms": {"median": diffs[len(diffs) // 2], "min": diffs[0], "max": diffs[-1]},
              "note": "median item time of each run's report (facegen sample --jobs 1), A and B in turn"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
