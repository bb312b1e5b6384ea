"""Quality of each eq. 2.7 solver against the thesis's 50 Adam iterations: the ablation suite and
the example edit recipe.

    .venv/bin/python benchmarks/edit_quality.py --model PATH --data data/ict1000 \
        --out benchmarks/results/edit_quality.json [--faces 4] [--solvers adam,lm,local] \
        [--long-faces 1] [--threads 1] [--note TEXT]

Ablation suite: ``facegen.shape.ablation.edit_suite`` (24 edits, three per part) on the first
``--faces`` validation faces of the dataset, each encoded to its mean latent (as the ablation's
method (a): part scope, regularized, w_reg 3). Example recipe: the edits of
``recipes/nose-and-lips.yaml`` on its two base faces, each edit from its face's base (so every
solver solves the same problems; a recipe chains them, which ``edit_latency.py`` times).

Per solver, per edit: the exact eq. 2.7 loss at the returned face and its ratio to ``adam``'s,
delta_in, delta_out, the handle residual (mm), ms. Reported: means, the loss ratio's mean / max
and the count of edits above 1.02, and each mean against adam's. ``--long-faces N``: also 400
Adam iterations on the first N faces' suite edits, to show where a converged eq. 2.7 lies.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from common import machine_info  # noqa: E402

from facegen.data import load_dataset
from facegen.shape.ablation import edit_suite
from facegen.shape.edit import EditOptions, edit
from facegen.shape.load import load_shape_model
from facegen.shape.sample import sample_latents

RECIPE = Path(__file__).resolve().parent.parent / "recipes" / "nose-and-lips.yaml"
METRICS = ("loss", "delta_in", "delta_out", "residual")


def eq27(result, face0, w_reg: float) -> float:
    """The exact eq. 2.7 loss (mm) of an EditResult's face against the face before the edit."""
    others = np.ones(len(face0), bool)
    others[result.vertices] = False
    return float(np.linalg.norm(result.verts[result.vertices] - result.targets, axis=1).mean()
                 + w_reg * np.abs(result.verts[others] - face0[others]).mean())


def run_cases(model, template, cases, solvers: dict[str, EditOptions]) -> dict[str, list[dict]]:
    """cases: (label, z, handles, options); -> per solver, one row per case."""
    rows: dict[str, list[dict]] = {name: [] for name in solvers}
    for label, z, handles, base_options in cases:
        with torch.no_grad():
            face0 = model.decode(torch.as_tensor(z)[None])[0].numpy().astype(np.float64)
        for name, options in solvers.items():
            opts = replace(base_options, solver=options.solver, iterations=options.iterations)
            t = time.perf_counter()
            r = edit(model, template, z, list(handles), opts)
            rows[name].append({"case": label, "loss": eq27(r, face0, opts.w_reg), "delta_in": r.delta_in,
                               "delta_out": r.delta_out, "residual": r.residual,
                               "ms": (time.perf_counter() - t) * 1e3, "iterations": r.iterations})
    return rows


def summarize(rows: dict[str, list[dict]], reference: str = "adam") -> dict:
    ref = rows[reference]
    out = {}
    for name, rs in rows.items():
        by_case = {r["case"]: r for r in ref}
        ratio = np.array([r["loss"] / by_case[r["case"]]["loss"] for r in rs])
        means = {k: float(np.mean([r[k] for r in rs])) for k in METRICS}
        ref_means = {k: float(np.mean([by_case[r["case"]][k] for r in rs])) for k in METRICS}
        out[name] = {
            "edits": len(rs),
            **{f"{k}_mean": round(v, 5) for k, v in means.items()},
            **{f"{k}_vs_{reference}": round(means[k] / ref_means[k], 4) for k in METRICS},
            "loss_ratio_mean": round(float(ratio.mean()), 4),
            "loss_ratio_max": round(float(ratio.max()), 4),
            "edits_above_1.02": int((ratio > 1.02).sum()),
            "ms_median": round(float(np.median([r["ms"] for r in rs])), 1),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="shape model folder or name")
    parser.add_argument("--data", type=Path, default=Path("data/ict1000"), help="the dataset the suite's faces come from")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "edit_quality.json")
    parser.add_argument("--faces", type=int, default=4, help="validation faces for the suite")
    parser.add_argument("--solvers", default="adam,lm,local")
    parser.add_argument("--long-faces", type=int, default=0, help="faces on which 400 Adam iterations also run")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--note", default="")
    args = parser.parse_args()
    names = [s.strip() for s in args.solvers.split(",") if s.strip()]
    if "adam" not in names:
        parser.error("--solvers must include adam (the reference of quality)")
    for s in names:
        if s not in EditOptions.SOLVERS:
            parser.error(f"unknown solver {s!r}; expected one of {', '.join(EditOptions.SOLVERS)}")

    torch.set_num_threads(args.threads)
    ds = load_dataset(args.data)
    template = ds.template()
    model = load_shape_model(args.model, template)
    _, val = ds.split(model.training_val_fraction)
    solvers = {s: EditOptions(solver=s) for s in names}
    load_before = os.getloadavg()

    suite = edit_suite(template)
    suite_cases = []
    for fi in val[: args.faces]:
        with torch.no_grad():
            z, _ = model.encode(torch.as_tensor(np.array(ds.vertices[fi]), dtype=torch.float32)[None])
        for item in suite:
            suite_cases.append((f"face {int(fi)}: {item.name}", z[0].numpy(), [item.handle], EditOptions()))
    suite_rows = run_cases(model, template, suite_cases, solvers)

    from facegen.run.recipe import parse_recipe

    recipe = parse_recipe(RECIPE, template)
    recipe_cases = []
    for face in recipe.faces:
        if face.base.kind != "seed":
            continue
        z = sample_latents(model, face.base.seed, [face.base.index])[0]
        for step in face.edits:
            recipe_cases.append((f"{face.name}: {step.name}", z, step.handles, step.options))
    recipe_rows = run_cases(model, template, recipe_cases, solvers)

    long_rows = None
    if args.long_faces:
        n = args.long_faces * len(suite)
        long_solvers = {"adam": EditOptions(solver="adam"), "adam_400": EditOptions(solver="adam", iterations=400),
                        **{s: EditOptions(solver=s) for s in names if s != "adam"}}
        long_rows = {name: rows[:n] for name, rows in suite_rows.items()}
        long_rows["adam_400"] = run_cases(model, template, suite_cases[:n], {"adam_400": long_solvers["adam_400"]})["adam_400"]
    load_after = os.getloadavg()

    result = {
        "what": "eq. 2.7 loss, delta_in, delta_out, residual (mm) per solver against 50 Adam iterations (lr 0.1)",
        "model": str(args.model),
        "decoder_fc": model.config.decoder_fc,
        "data": str(args.data),
        **machine_info(args.threads, load_before, load_after, args.note),
        "suite": {"faces": [int(i) for i in val[: args.faces]], "summary": summarize(suite_rows), "edits": suite_rows},
        "recipe": {"file": str(RECIPE.name), "summary": summarize(recipe_rows), "edits": recipe_rows},
    }
    if long_rows is not None:
        result["suite_converged"] = {"faces": args.long_faces, "summary": summarize(long_rows)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    for part in ("suite", "recipe", "suite_converged"):
        if part not in result:
            continue
        print(part)
        print(f"  {'solver':<10}{'edits':>6}{'loss/adam':>11}{'max':>8}{'>1.02':>7}{'d_in':>8}{'d_out':>8}{'resid':>8}{'ms':>8}")
        for name, s in result[part]["summary"].items():
            print(f"  {name:<10}{s['edits']:>6}{s['loss_ratio_mean']:>11.4f}{s['loss_ratio_max']:>8.4f}"
                  f"{s['edits_above_1.02']:>7}{s['delta_in_mean']:>8.3f}{s['delta_out_mean']:>8.4f}"
                  f"{s['residual_mean']:>8.4f}{s['ms_median']:>8.1f}")
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
