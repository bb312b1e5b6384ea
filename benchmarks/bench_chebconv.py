"""Time a decoder-like stack on the template's hierarchy: FC -> Cheb 32 -> up -> Cheb 16 -> up -> Cheb 3.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_chebconv.py [--batch 16] [--repeats 30]

K = 6, float32, ELU between layers, as the thesis decoder (sec. 2.3). Two variants run
interleaved in one process (the machine's speed drifts over minutes):
- ``facegen``: facegen.shape.chebconv (CSR int32 in a custom autograd.Function, transposes
  built once, Clenshaw with channel mixing first);
- ``naive``: a straightforward port (COO ``torch.sparse.mm`` under PyTorch's autograd, the
  T_k(L) x recurrence on the input channels, then one linear map of the K stacked terms).
Both compute the same function from the same weights (checked before timing). Medians are
written to benchmarks/results/chebconv.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch
from common import cpu_name, summary_ms  # noqa: E402
from torch import nn
from torch.nn import functional as F

from facegen.meshops import hierarchy_for_template
from facegen.shape.chebconv import ChebConv, SparseOperator
from facegen.template import load_template

LATENT = 56
K = 6
RESULTS = Path(__file__).parent / "results" / "chebconv.json"


class Decoder(nn.Module):
    """z (B, 56) -> (B, n_0, 3) through levels 2, 1, 0 of the hierarchy."""

    def __init__(self, hierarchy):
        super().__init__()
        sizes = hierarchy.sizes
        self.n_coarse = sizes[2]
        self.fc = nn.Linear(LATENT, sizes[2] * 32)
        self.conv2 = ChebConv(32, 32, K, hierarchy.levels[2].laplacian)
        self.up1 = SparseOperator(hierarchy.up[1])
        self.conv1 = ChebConv(32, 16, K, hierarchy.levels[1].laplacian)
        self.up0 = SparseOperator(hierarchy.up[0])
        self.conv0 = ChebConv(16, 3, K, hierarchy.levels[0].laplacian)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self.fc(z).view(len(z), self.n_coarse, 32)
        x = self.up1(F.elu(self.conv2(x)))
        x = self.up0(F.elu(self.conv1(x)))
        return self.conv0(x)


def _coo(matrix: sp.spmatrix) -> torch.Tensor:
    m = sp.coo_matrix(matrix)
    idx = torch.from_numpy(np.stack([m.row, m.col]).astype(np.int64))
    return torch.sparse_coo_tensor(idx, torch.from_numpy(m.data).float(), size=m.shape, check_invariants=True).coalesce()


def _naive_cheb(x, lap, weight, bias):
    """x (B, V, Cin); recurrence on the inputs, then (B, V, K*Cin) @ (K*Cin, Cout)."""
    b, v, c = x.shape
    x0 = x.transpose(0, 1).reshape(v, b * c)
    terms = [x0]
    if weight.shape[0] > 1:
        terms.append(torch.sparse.mm(lap, x0))
    while len(terms) < weight.shape[0]:
        terms.append(2 * torch.sparse.mm(lap, terms[-1]) - terms[-2])
    stacked = torch.stack(terms, 0).view(len(terms), v, b, c).permute(2, 1, 0, 3).reshape(b, v, -1)
    return stacked @ weight.reshape(-1, weight.shape[-1]) + bias


def _naive_apply(matrix, x):
    b, v, c = x.shape
    return torch.sparse.mm(matrix, x.transpose(0, 1).reshape(v, b * c)).view(-1, b, c).transpose(0, 1)


class NaiveDecoder(nn.Module):
    """The same function as Decoder, sharing its parameters, the straightforward way."""

    def __init__(self, hierarchy, twin: Decoder):
        super().__init__()
        self.twin = twin
        self.laps = [_coo(level.laplacian) for level in hierarchy.levels]
        self.ups = [_coo(u) for u in hierarchy.up]

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        t = self.twin
        x = t.fc(z).view(len(z), t.n_coarse, 32)
        x = _naive_apply(self.ups[1], F.elu(_naive_cheb(x, self.laps[2], t.conv2.weight, t.conv2.bias)))
        x = _naive_apply(self.ups[0], F.elu(_naive_cheb(x, self.laps[1], t.conv1.weight, t.conv1.bias)))
        return _naive_cheb(x, self.laps[0], t.conv0.weight, t.conv0.bias)


def _train_step(model, z, target):
    model.zero_grad(set_to_none=True)
    loss = (model(z) - target).abs().mean()
    loss.backward()


def _time(fn, repeats):
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out




def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=30, help="timed runs per variant and case")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()

    torch.manual_seed(0)
    template = load_template()
    t0 = time.perf_counter()
    hierarchy = hierarchy_for_template(template, (2, 2))
    hierarchy_s = time.perf_counter() - t0
    model = Decoder(hierarchy)
    naive = NaiveDecoder(hierarchy, model)
    z = torch.randn(args.batch, LATENT)
    target = torch.randn(args.batch, hierarchy.sizes[0], 3)
    with torch.no_grad():
        diff = (model(z) - naive(z)).abs().max().item()
    assert diff < 1e-3, f"variants disagree by {diff}"

    cases = {
        f"train_step_b{args.batch}": (lambda m: (lambda: _train_step(m, z, target))),
        f"forward_nograd_b{args.batch}": (lambda m: (lambda: _no_grad(m, z))),
        "train_step_b1": (lambda m: (lambda: _train_step(m, z[:1], target[:1]))),
    }
    variants = {"facegen": model, "naive": naive}
    samples = {case: {name: [] for name in variants} for case in cases}
    for make in cases.values():
        for m in variants.values():
            _time(make(m), 3)  # warm-up
    rounds = max(1, args.repeats // 5)
    for _ in range(rounds):  # interleave variants in short bursts against drift
        for case, make in cases.items():
            for name, m in variants.items():
                samples[case][name] += _time(make(m), 5)

    result = {
        "what": "decoder-like stack FC -> Cheb32 (L2) -> up -> Cheb16 (L1) -> up -> Cheb3 (L0), K=6, ELU, float32",
        "train_step": "forward + L1 loss + backward (all parameter gradients), no optimizer step",
        "sizes": list(hierarchy.sizes),
        "laplacian_nnz": [int(level.laplacian.nnz) for level in hierarchy.levels],
        "parameters": sum(p.numel() for p in model.parameters()),
        "hierarchy_seconds": round(hierarchy_s, 3),
        "max_abs_difference_between_variants": diff,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu": cpu_name(),
        "cpu_count": os.cpu_count(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "results": {case: {name: summary_ms(s) for name, s in per.items()} for case, per in samples.items()},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, args.out)
    for case, per in result["results"].items():
        print(case, "  ".join(f"{name} {s['median_ms']} ms" for name, s in per.items()))
    print(f"written {args.out}")


def _no_grad(model, z):
    with torch.no_grad():
        model(z)


if __name__ == "__main__":
    main()
