"""Latency of one vertex-drag edit (thesis eq. 2.7): every solver side by side, in one run.

    .venv/bin/python benchmarks/edit_latency.py --model PATH --out benchmarks/results/edit_latency.json \
        [--repeats 20] [--ref-repeats 5] [--threads 2] [--note TEXT]

Each case is one mirrored handle pair on a landmark off the mid-plane, on a face from a fixed
latent; only the handles' part's sub-latent moves. Variants, run interleaved in one process
(the machine's speed drifts over minutes), all through ``facegen.shape.edit``:
- ``reference``: ``solver="reference"`` (autograd through the model, torch.optim.Adam, 50 iterations);
- ``adam``: the same method on the frozen fast decoder (facegen/shape/fastedit.py);
- ``lm``: Levenberg-Marquardt on a smoothed eq. 2.7, full-mesh Jacobian at every step;
- ``local``: LM on the decoder restricted to the free sub-latent's support
  (facegen/shape/localedit.py), as in an interactive drag: the face's activations and its
  Jacobian at z0 are kept between calls on the same face;
- ``local_new_face``: the same on a second editor whose caches are emptied before every edit
  (one full decoder pass for the face and the Jacobian pass are in the time);
- ``local_chain``: the three cases as one ``edit_sequence`` (each edit from the last result,
  earlier handles pinned) on that second editor, emptied before each chain, timed per edit:
  each edit after the first starts from the previous result's activations (no full pass), its
  Jacobian is computed;
- ``local_drag_chain``: per case, one handle dragged three times (a third of the displacement
  each), each release an edit of the last result with the earlier handles pinned, as an artist
  drags in ``facegen studio``: the first face's Jacobian is cached, each later face starts from
  the one carried along the chain (``Base.carried``). Timed per edit.
Times are of the whole edit call (face, handles, optimization, final face, metrics). Reported
per variant: median / 95th percentile / min ms, the median's ratio to the reference's, the
solver's breakdown (median ms: full decoder pass for the face, Jacobian passes, other passes,
backward, step solves), and per case the exact eq. 2.7 loss at the returned z, the loss
relative to ``adam``'s, the handle residual, delta_in / delta_out (mm) and max |dz| against
the reference.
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
from common import machine_info  # noqa: E402

from facegen.shape.edit import EditOptions, Handle, edit, edit_sequence, fast_editor
from facegen.shape.fastedit import FastEditor
from facegen.shape.load import load_shape_model
from facegen.template import load_template

# (landmark, displacement mm): all off the mid-plane, each mirrored (symmetric=True)
CASES = [
    ("mouth_corner_left", (1.5, 1.0, 2.0)),
    ("eye_left_outer_corner", (1.0, 1.5, 0.0)),
    ("brow_left_middle", (0.0, 2.0, 1.5)),
]
BREAKDOWN = ("base_s", "jacobian_s", "forward_s", "backward_s", "step_s")


def _loss(result, face0, w_reg):
    """The exact eq. 2.7 loss (mm) of an EditResult's face."""
    others = np.ones(len(face0), bool)
    others[result.vertices] = False
    return float(np.linalg.norm(result.verts[result.vertices] - result.targets, axis=1).mean()
                 + w_reg * np.abs(result.verts[others] - face0[others]).mean())


def summary(samples_ms, ref_median=None) -> dict:
    out = {"median_ms": round(statistics.median(samples_ms), 2),
           "p95_ms": round(float(np.percentile(samples_ms, 95)), 2),
           "min_ms": round(min(samples_ms), 2), "n": len(samples_ms)}
    if ref_median:
        out["ratio_to_reference"] = round(out["median_ms"] / ref_median, 4)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="shape model folder or name")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "edit_latency.json")
    parser.add_argument("--repeats", type=int, default=20, help="timed runs per fast variant and case")
    parser.add_argument("--ref-repeats", type=int, default=5, help="timed runs of the (slow) reference per case")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=50)
    parser.add_argument("--note", default="", help="free text stored in the JSON (e.g. machine load)")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    template = load_template()
    model = load_shape_model(args.model, template)
    t0 = time.perf_counter()
    editor = fast_editor(model)  # the one facegen.shape.edit.edit uses
    build_s = time.perf_counter() - t0
    options = EditOptions(iterations=args.iterations)
    rng = np.random.default_rng(0)
    z = (0.5 * rng.normal(size=model.config.latent_size)).astype(np.float32)
    with torch.no_grad():
        face0 = model.decode(torch.as_tensor(z)[None])[0].numpy().astype(np.float64)
    handles = {name: [Handle(name, displacement=d, symmetric=True)] for name, d in CASES}

    # a second editor for the cold variants, so that emptying its caches leaves the drag's warm
    cold = FastEditor(model)

    def new_face(h):
        cold.clear_bases()
        return cold.edit(template, z, h, replace(options, solver="local"))

    def chain():
        cold.clear_bases()  # the chain's first face: as new
        model._fast_editor, warm = cold, model._fast_editor  # edit_sequence -> edit -> this editor
        try:
            return edit_sequence(model, template, z, list(handles.values()), replace(options, solver="local"))
        finally:
            model._fast_editor = warm

    def drag_chain(h):
        """One handle dragged three times, each release an edit from the last result (earlier
        handles pinned): the face's own Jacobian is cached (untimed edit first), the later faces
        start from the one carried along the chain."""
        cold.clear_bases()
        model._fast_editor, warm = cold, model._fast_editor
        try:
            edit(model, template, z, h, replace(options, solver="local"))  # the face as in a drag: cached
            step = [replace(x, displacement=tuple(v / 3.0 for v in x.displacement)) for x in h]
            return edit_sequence(model, template, z, [step] * 3, replace(options, solver="local"))
        finally:
            model._fast_editor = warm

    variants = {name: (lambda h, s=name: edit(model, template, z, h, replace(options, solver=s)))
                for name in ("reference", "adam", "lm", "local")}
    variants["local_new_face"] = new_face

    # warm-up (allocator, MKL, the per-mask caches: supports, restricted operators)
    t0 = time.perf_counter()
    for h in handles.values():
        edit(model, template, z, h, replace(options, solver="local"))
    plan_s = time.perf_counter() - t0
    for h in handles.values():
        for fn in variants.values():
            fn(h)
    chain()
    drag_chain(handles[CASES[0][0]])

    times = {name: [] for name in [*variants, "local_chain", "local_drag_chain"]}
    breakdown = {name: {k: [] for k in BREAKDOWN} for name in times if name != "reference"}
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
                    timing = (cold if name == "local_new_face" else editor).last_timing
                    for k in BREAKDOWN:
                        breakdown[name][k].append(timing.get(k, 0.0) * 1e3)
        if rep < args.repeats:
            for case, r in zip(handles, chain()):
                times["local_chain"].append(r.seconds * 1e3)
                last[("local_chain", case)] = r
            for case, h in handles.items():
                for r in drag_chain(h):
                    times["local_drag_chain"].append(r.seconds * 1e3)
                last[("local_drag_chain", case)] = r
            # the per-edit breakdown of a chain is not kept (edit_sequence makes three calls)
    load_after = os.getloadavg()

    ref_median = statistics.median(times["reference"])
    cases = {}
    for case in handles:
        ref = last[("reference", case)]
        adam_loss = _loss(last[("adam", case)], face0, options.w_reg)
        cases[case] = {}
        for name in times:
            r = last[(name, case)]
            base = face0 if name not in ("local_chain", "local_drag_chain") else None
            entry = {
                "residual_mm": round(r.residual, 4),
                "delta_in_mm": round(r.delta_in, 4),
                "delta_out_mm": round(r.delta_out, 4),
                "iterations": r.iterations,
                "parts": list(r.parts),
            }
            if base is not None:  # a chain's later edits start from another face
                entry["loss"] = round(_loss(r, base, options.w_reg), 5)
                entry["loss_vs_adam"] = round(entry["loss"] / adam_loss, 4)
                entry["max_abs_dz_vs_reference"] = float(np.abs(r.z - ref.z).max())
            cases[case][name] = entry
    plan_sizes = {}
    for case in handles:
        r = last[("local", case)]
        free = np.zeros(model.config.latent_size, bool)
        for p in r.parts:
            free[model.config.part_slices()[template.parts.index(p)]] = True
        plan_sizes[case] = editor.plan(free).sizes
    result = {
        "what": f"one eq. 2.7 edit: mirrored handle pair, the handles' part's sub-latent free; reference / adam: "
                f"{args.iterations} Adam iterations at lr {options.lr}; lm / local: Levenberg-Marquardt",
        "model": str(args.model),
        "decoder_fc": model.config.decoder_fc,
        "n_verts": int(model.n_verts),
        "latent_size": int(model.config.latent_size),
        **machine_info(args.threads, load_before, load_after, args.note),
        "editor_build_s": round(build_s, 4),
        "first_local_edits_s": round(plan_s, 3),  # includes building the three masks' supports
        "supports": plan_sizes,
        "results": {name: summary(t, ref_median) for name, t in times.items()},
        "breakdown_median_ms": {name: {k.replace("_s", "_ms"): round(statistics.median(v), 2) for k, v in parts.items() if v}
                                for name, parts in breakdown.items() if "chain" not in name},
        "cases": cases,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(args.out)
    print(f"{'solver':<16}{'median ms':>10}{'p95 ms':>9}{'min ms':>9}{'/ ref':>8}")
    for name, s in result["results"].items():
        print(f"{name:<16}{s['median_ms']:>10.1f}{s['p95_ms']:>9.1f}{s['min_ms']:>9.1f}{s.get('ratio_to_reference', 1.0):>8.4f}")
    print(json.dumps({"breakdown_median_ms": result["breakdown_median_ms"], "supports": plan_sizes}, indent=1))
    for case, per in cases.items():
        print(case, {n: (e.get("loss_vs_adam"), e["residual_mm"], e["delta_out_mm"]) for n, e in per.items()})


if __name__ == "__main__":
    main()
