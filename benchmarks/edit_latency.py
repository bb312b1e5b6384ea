"""Latency of one vertex-drag edit (thesis eq. 2.7): the reference against the fast solvers.

    .venv/bin/python benchmarks/edit_latency.py --model PATH --out benchmarks/results/edit_latency.json \
        [--repeats 20] [--ref-repeats 5] [--threads 2]

Each case is one mirrored handle pair on a landmark off the mid-plane, on a face from a fixed
latent; only the handles' part's 8-dim sub-latent moves. Variants, run interleaved in one
process (the machine's speed drifts over minutes):
- ``reference``: ``facegen.shape.edit.edit`` with ``solver="reference"`` (autograd through the model, torch.optim.Adam);
- ``fast_adam``: ``facegen.shape.fastedit.FastEditor.edit`` with ``solver="adam"`` (the same method);
- ``fast_lm``: the same with ``solver="lm"`` (Levenberg-Marquardt on a smoothed eq. 2.7).
Times are of the whole edit call (face decode, handles, optimization, final decode, metrics).
Reported per variant: median ms over all cases and repeats, the solver's breakdown (forward,
backward, step; fast variants only), and per case the exact eq. 2.7 loss at the returned z,
the handle residual, delta_in / delta_out (mm) and max |dz| against the reference.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from common import machine_info, summary_ms  # noqa: E402

from facegen.shape.edit import EditOptions, Handle, edit
from facegen.shape.fastedit import FastEditor
from facegen.shape.load import load_shape_model
from facegen.template import load_template

# (landmark, displacement mm): all off the mid-plane, each mirrored (symmetric=True)
CASES = [
    ("mouth_corner_left", (1.5, 1.0, 2.0)),
    ("eye_left_outer_corner", (1.0, 1.5, 0.0)),
    ("brow_left_middle", (0.0, 2.0, 1.5)),
]


def _loss(result, face0, w_reg):
    """The exact eq. 2.7 loss (mm) of an EditResult's face."""
    others = np.ones(len(face0), bool)
    others[result.vertices] = False
    return float(np.linalg.norm(result.verts[result.vertices] - result.targets, axis=1).mean()
                 + w_reg * np.abs(result.verts[others] - face0[others]).mean())




def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="shape model folder or name")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "edit_latency.json")
    parser.add_argument("--repeats", type=int, default=20, help="timed runs per fast variant and case")
    parser.add_argument("--ref-repeats", type=int, default=5, help="timed runs of the (slow) reference per case")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=50)
    parser.add_argument("--lm-iterations", type=int, default=6)
    parser.add_argument("--note", default="", help="free text stored in the JSON (e.g. machine load)")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    template = load_template()
    model = load_shape_model(args.model, template)
    t0 = time.perf_counter()
    editor = FastEditor(model)
    build_s = time.perf_counter() - t0
    options = EditOptions(iterations=args.iterations)
    rng = np.random.default_rng(0)
    z = (0.5 * rng.normal(size=model.config.latent_size)).astype(np.float32)
    with torch.no_grad():
        face0 = model.decode(torch.as_tensor(z)[None])[0].numpy().astype(np.float64)

    variants = {
        "reference": lambda h: edit(model, template, z, h, replace(options, solver="reference")),
        "fast_adam": lambda h: editor.edit(template, z, h, replace(options, solver="adam")),
        "fast_lm": lambda h: editor.edit(template, z, h, replace(options, solver="lm"), lm_iterations=args.lm_iterations),
    }
    handles = {name: [Handle(name, displacement=d, symmetric=True)] for name, d in CASES}
    for h in handles.values():  # warm-up (allocator, MKL, the per-mask cache)
        for fn in variants.values():
            fn(h)

    times = {name: [] for name in variants}
    breakdown = {name: {"forward_s": [], "backward_s": [], "step_s": []} for name in variants if name != "reference"}
    last = {}
    load_before = os.getloadavg()
    for rep in range(max(args.repeats, args.ref_repeats)):
        for case, h in handles.items():
            for name, fn in variants.items():
                if rep >= (args.ref_repeats if name == "reference" else args.repeats):
                    continue
                t = time.perf_counter()
                result = fn(h)
                times[name].append((time.perf_counter() - t) * 1e3)
                last[(name, case)] = result
                if name in breakdown:
                    for k, v in editor.last_timing.items():
                        breakdown[name][k].append(v * 1e3)
    load_after = os.getloadavg()

    cases = {}
    for case in handles:
        ref = last[("reference", case)]
        cases[case] = {}
        for name in variants:
            r = last[(name, case)]
            cases[case][name] = {
                "loss": round(_loss(r, face0, options.w_reg), 5),
                "residual_mm": round(r.residual, 4),
                "delta_in_mm": round(r.delta_in, 4),
                "delta_out_mm": round(r.delta_out, 4),
                "iterations": r.iterations,
                "max_abs_dz_vs_reference": float(np.abs(r.z - ref.z).max()),
                "parts": list(r.parts),
            }
    result = {
        "what": f"one eq. 2.7 edit: mirrored handle pair, {args.iterations} Adam iterations at lr "
                f"{options.lr} on the handles' part's sub-latent (or {args.lm_iterations} LM iterations)",
        "model": str(args.model),
        "n_verts": int(model.n_verts),
        "latent_size": int(model.config.latent_size),
        **machine_info(args.threads, load_before, load_after, args.note),
        "editor_build_s": round(build_s, 4),
        "results": {name: summary_ms(times[name]) for name in variants},
        "breakdown_median_ms": {name: {k.replace("_s", "_ms"): round(statistics.median(v), 2) for k, v in parts.items()}
                                for name, parts in breakdown.items()},
        "cases": cases,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(args.out)
    print(json.dumps({"results": result["results"], "breakdown_median_ms": result["breakdown_median_ms"]}, indent=2))


if __name__ == "__main__":
    main()
