"""Same bytes before and after a refactor: the sha256 of every asset file of two reference runs.

Runs `facegen sample --count 6 --seed 3` and the example edit recipe (recipes/nose-and-lips.yaml)
into a scratch folder, hashes every file of every asset folder (meshes, materials, maps,
thumbnails, heat maps), and writes the list. With --compare it also reads an earlier list and
prints every file that differs, is missing or is new; exit 1 when any does.

    python benchmarks/asset_hashes.py --out benchmarks/results/asset_hashes-before.json
    ...refactor...
    python benchmarks/asset_hashes.py --out benchmarks/results/asset_hashes.json \
        --compare benchmarks/results/asset_hashes-before.json

Bookkeeping files (run.json, manifest.jsonl, report.*, logs/) hold timings and paths, so they
are left out; every byte an asset's user receives is in.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BOOKKEEPING = {"run.json", "manifest.jsonl", "report.json", "report.html", "logs", ".staging"}


def run_references(scratch: Path) -> dict[str, Path]:
    """Write the two reference runs under `scratch`; return {run name: output folder}."""
    runs = {"sample-6-seed-3": scratch / "sample", "edit-nose-and-lips": scratch / "edit"}
    facegen = [sys.executable, "-m", "facegen"]
    subprocess.run(facegen + ["sample", "--count", "6", "--seed", "3", "--out", str(runs["sample-6-seed-3"])],
                   check=True, cwd=ROOT)
    subprocess.run(facegen + ["edit", str(ROOT / "recipes" / "nose-and-lips.yaml"),
                              "--out", str(runs["edit-nose-and-lips"])], check=True, cwd=ROOT)
    return runs


def asset_hashes(folder: Path) -> dict[str, str]:
    """sha256 of every file under `folder` but the bookkeeping, keyed by relative path."""
    out = {}
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if path.is_file() and rel.parts[0] not in BOOKKEEPING:
            out[rel.as_posix()] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def compare(now: dict[str, dict[str, str]], before: dict[str, dict[str, str]]) -> list[str]:
    """Lines naming every file that differs between two hash lists."""
    lines = []
    for run in sorted(set(now) | set(before)):
        a, b = before.get(run, {}), now.get(run, {})
        for rel in sorted(set(a) | set(b)):
            if rel not in b:
                lines.append(f"{run}/{rel}: missing now")
            elif rel not in a:
                lines.append(f"{run}/{rel}: new")
            elif a[rel] != b[rel]:
                lines.append(f"{run}/{rel}: differs")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="where to write the hash list (JSON)")
    ap.add_argument("--compare", type=Path, help="an earlier hash list to compare against")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="facegen-hashes-") as tmp:
        runs = run_references(Path(tmp))
        hashes = {name: asset_hashes(folder) for name, folder in runs.items()}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    result = {"commit": commit, "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "files": sum(len(h) for h in hashes.values()), "runs": hashes}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"{result['files']} asset files hashed at {commit} -> {args.out}")
    if args.compare is None:
        return 0
    before = json.loads(args.compare.read_text())
    diffs = compare(hashes, before["runs"])
    print(f"against {args.compare} ({before['commit']}): {len(diffs)} of {result['files']} files differ")
    for line in diffs:
        print("  " + line)
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
