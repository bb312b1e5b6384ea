"""How local can an edit be on this data? The most local directions in the data's own shape space.

    python benchmarks/locality_bound.py --data data/ict1000 --out benchmarks/results/locality_bound.json

The training faces span a linear space (for `facegen data ict`, the kit's 100 identity modes:
every face is mean + B w). A decoder that reconstructs them well stays near that space, and an
edit that moves only one part is a direction in it whose displacement lies inside the part. For
each part, this finds the 8 directions of the principal subspace (the first 64 principal
components, and the whole span) with the largest share of their squared displacement inside the
part: the top eigenvalues of U^T M_p U (U the orthonormal principal directions, M_p the part's
vertex mask). A share well under 1 means the data has no such shape: moving the part moves
the rest of the face with it, and a model can make the edit local only by leaving the space it
learned from.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import write_result  # noqa: E402

from facegen.data import load_dataset  # noqa: E402


def part_shares(basis: np.ndarray, part_ids: np.ndarray, part: int, count: int = 8) -> np.ndarray:
    """basis (k, 3V) orthonormal rows -> the ``count`` largest inside-part energy shares of its span."""
    mask = np.repeat(part_ids == part, 3).astype(np.float64)
    gram = (basis * mask) @ basis.T
    return np.linalg.eigvalsh(gram)[::-1][:count]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="dataset folder (facegen data ict / import)")
    ap.add_argument("--ranks", type=int, nargs="+", default=[64, 100], help="principal subspaces to search")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/locality_bound.json"))
    args = ap.parse_args()
    ds = load_dataset(args.data)
    template = ds.template()
    train, val = ds.split()
    x = np.asarray(ds.vertices[train], np.float64).reshape(len(train), -1)
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    v = np.asarray(ds.vertices[val], np.float64).reshape(len(val), -1) - mean
    result = {"data": str(args.data), "train_faces": len(train), "parts": list(template.parts.names),
              "explained_variance": {}, "reconstruction_mm": {}, "shares": {}}
    pid = np.asarray(template.part_ids)
    for k in args.ranks:
        k = min(k, len(vt))
        basis = vt[:k]
        err = v - (v @ basis.T) @ basis
        result["explained_variance"][k] = float((s[:k] ** 2).sum() / (s ** 2).sum())
        result["reconstruction_mm"][k] = float(np.linalg.norm(err.reshape(len(val), -1, 3), axis=2).mean())
        result["shares"][k] = {name: [round(float(a), 3) for a in part_shares(basis, pid, p)]
                               for p, name in enumerate(template.parts.names)}
    write_result(args.out, result, indent=1)
    for k, shares in result["shares"].items():
        print(f"first {k} principal directions (validation error {result['reconstruction_mm'][k]:.3f} mm):")
        for name, a in shares.items():
            print(f"  {name:12s} " + " ".join(f"{x:.2f}" for x in a))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
