"""Measure a trained shape model for its model card (issue: Shape model, "Numbers to reach").

    python benchmarks/shape_model.py --model models/shape-ict --baseline models/shape-ict-coma \
        --data data/ict1000 --wide data/ict-wide --out benchmarks/results/shape_model.json \
        --card models/shape-ict/MODEL_CARD.md

data/ict-wide: `facegen data ict --count 200 --seed 1 --spread 1.5 --out data/ict-wide`.

Writes every figure to --out (JSON) and, with --card, the model card built from them. The
sample grid goes to docs/samples.png (with --grid).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import cpu_name  # noqa: E402

from facegen.data import load_dataset  # noqa: E402
from facegen.io import kit
from facegen.io.checkpoint import read_config
from facegen.shape.evaluate import locality_report, recon_report, sample_report
from facegen.shape.fidelity import fidelity_report
from facegen.shape.load import load_shape_model
from facegen.shape.sample import DECODE_CHUNK, latents, sample_faces


def decode_throughput(model, batch: int = DECODE_CHUNK, repeats: int = 12) -> dict:
    z = torch.from_numpy(latents(0, range(batch), model.config.latent_size))
    with torch.no_grad():
        model.decode(z)  # warm-up
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            model.decode(z)
            times.append(time.perf_counter() - t)
    med = statistics.median(times)
    return {"batch": batch, "repeats": repeats, "median_s": med, "faces_per_second": batch / med,
            "threads": torch.get_num_threads()}



def linear_floors(data, template, dims: int = 64, per_part: int | list[int] = 8) -> dict:
    """Validation error (mean per-vertex, mm) of the best linear models fitted on the training
    split: one PCA of ``dims`` components on the whole face, and one PCA of ``per_part``
    components per part on that part's vertices alone (what a decoder whose sub-latents each
    move only their own part could at best do, if it were linear). ``per_part``: one size for
    every part, or one per part in the parts' order (a model's ``part_dims``)."""
    dataset = load_dataset(data)
    train_idx, val_idx = dataset.split(0.2)
    x = np.asarray(dataset.vertices[train_idx], dtype=np.float64)
    y = np.asarray(dataset.vertices[val_idx], dtype=np.float64)
    mean = x.mean(0)

    def pca_error(ids, k):
        a = (x[:, ids] - mean[ids]).reshape(len(x), -1)
        b = (y[:, ids] - mean[ids]).reshape(len(y), -1)
        vt = np.linalg.svd(a, full_matrices=False)[2][:k]
        return np.linalg.norm((b - (b @ vt.T) @ vt).reshape(len(y), len(ids), 3), axis=2)

    whole = pca_error(np.arange(x.shape[1]), dims).mean()
    err = np.zeros((len(y), x.shape[1]))
    sizes = [per_part] * len(template.parts.names) if isinstance(per_part, int) else list(per_part)
    for k, size in enumerate(sizes):
        ids = np.nonzero(template.part_ids == k)[0]
        err[:, ids] = pca_error(ids, size)
    return {"whole_pca_dims": dims, "whole_pca_val_mm": round(float(whole), 4),
            "per_part_pca_dims": per_part, "per_part_pca_val_mm": round(float(err.mean()), 4)}


def fidelity(model, dataset, template, wide: str | None, count: int = 300) -> dict:
    """Damped modes, smoothness, worst vertex and (with ``wide``) wider faces: shape.fidelity."""
    train_idx, val_idx = dataset.split(0.2)
    basis = kit.read_identity_basis(kit.find_kit())
    wide_faces = np.asarray(load_dataset(wide).vertices) if wide else None
    report = fidelity_report(model, template, basis, np.asarray(dataset.vertices[train_idx]),
                             np.asarray(dataset.vertices[val_idx]), sample_faces(model, count, 0), wide_faces)
    if wide:
        report["wide"]["data"] = load_dataset(wide).meta.get("source", {}).get("sampler", str(wide))
    return report


def measure(model_path, data, template, samples: int, wide: str | None = None) -> dict:
    dataset = load_dataset(data)
    model = load_shape_model(model_path, template)
    config = read_config(model_path)
    return {
        "fidelity": fidelity(model, dataset, template, wide),
        "model": str(model_path),
        "recon": recon_report(model, dataset, template),
        "samples": sample_report(model, dataset, samples),
        "locality": locality_report(model, dataset, template),
        "decode": decode_throughput(model),
        "training": {"minutes": config["metrics"]["train_minutes"], "epochs": config["metrics"]["epochs_done"],
                     "recipe": config["training"]},
        "weights_mb": round((Path(model_path) / "weights.safetensors").stat().st_size / 2**20, 1),
        "prior": config.get("prior"),
        "architecture": config["architecture"],
        "allocation": config.get("allocation"),
    }


def part_sizes(arch: dict) -> list[int]:
    """Each part's sub-latent size from a model's architecture (older configs: one size for all)."""
    return list(arch.get("part_dims") or [arch["latent_per_part"]] * len(arch["part_names"]))


def latent_words(arch: dict) -> str:
    """'8 parts x 8 numbers = 64-number latent' or the per-part sizes, for the card's text."""
    sizes = part_sizes(arch)
    if len(set(sizes)) == 1:
        return f"{len(sizes)} parts x {sizes[0]} numbers = {sum(sizes)}-number latent"
    each = ", ".join(f"{n} {d}" for n, d in zip(arch["part_names"], sizes))
    return f"sub-latents of {each}: a {sum(sizes)}-number latent"


def train_flags(result: dict) -> str:
    """The options of `facegen train shape` that rebuild the model's architecture and recipe."""
    arch, recipe = result["architecture"], result["training"]["recipe"]
    flags = []
    if recipe.get("epochs", 70) != 70:
        flags.append(f"--epochs {recipe['epochs']}")
    if "allocation" in result and result["allocation"].get("dims"):
        flags.append(f"--latent-budget {sum(result['allocation']['dims'].values())}")
    elif arch.get("part_dims"):
        flags.append("--part-dims " + ",".join(f"{n}={d}" for n, d in zip(arch["part_names"], arch["part_dims"])))
    if arch.get("decoder_fc", "dense") != "dense":
        flags.append(f"--decoder-fc {arch['decoder_fc']}")
    if arch.get("encoder_head_channels"):
        flags.append(f"--encoder-head-channels {arch['encoder_head_channels']}")
    if recipe.get("part_mix"):
        flags.append(f"--part-mix {recipe['part_mix']:g}")
    if recipe.get("augment", "none") != "none":
        flags.append(f"--augment {recipe['augment']}")
    return "".join(" " + f for f in flags)


def _verdict(result: dict, base: dict | None) -> str:
    """The card's verdict, from the numbers alone."""
    r, s, d, f = result["recon"], result["samples"], result["decode"], result["fidelity"]
    ident, rough, worst = f["identity_weight_std"], f["roughness_mm"], f["worst_vertex_mm"]
    checks = [("validation reconstruction", f"{r['val']['mean_mm']:.3f} mm against <= 0.90", r["val"]["mean_mm"] <= 0.90),
              ("realism ratio", f"{s['realism_ratio']:.2f} against <= 1.5", s["realism_ratio"] <= 1.5),
              ("diversity ratio", f"{s['diversity_ratio']:.2f} against >= 0.8", s["diversity_ratio"] >= 0.8),
              ("identity weight std of samples", f"{ident['samples']:.2f} against >= 0.9", ident["samples"] >= 0.9),
              ("smoothness of reconstructions", f"{rough['reconstructions_ratio']:.2f}x against <= 1.1x",
               rough["reconstructions_ratio"] <= 1.1),
              ("smoothness of samples", f"{rough['samples_ratio']:.2f}x against <= 1.1x", rough["samples_ratio"] <= 1.1),
              ("worst vertex", f"{worst['ratio']:.2f}x PCA-64's against <= 2x", worst["ratio"] <= 2.0),
              ("decoding", f"{d['faces_per_second']:.0f} faces/s against >= 200"
               + (" (measured on a shared machine, see the table)" if result.get("decode_note") else ""),
               d["faces_per_second"] >= 200),
              ("training time", f"{result['training']['minutes']:.1f} min against <= 90", result["training"]["minutes"] <= 90)]
    if "wide" in f:
        checks.append(("faces at 1.5x spread", f"{f['wide']['ratio']:.2f}x PCA-64's error against <= 1.5x",
                       f["wide"]["ratio"] <= 1.5))
    missed = [f"{name} {text}" for name, text, ok in checks if not ok]
    if not missed:
        return "Every target above is met."
    return f"Missed: {'; '.join(missed)}."


def card(result: dict, base: dict | None, template, license_text: str) -> str:
    r, s, d, t = result["recon"], result["samples"], result["decode"], result["training"]
    prior = result.get("prior")
    prior_row = (f"z = m + L eps, eps ~ N(0, 1) from (seed, index): the latent standardized per dimension and a full "
                 f"Gaussian fitted to the {prior['faces']} training faces' latents at export (their mean absolute "
                 f"correlation is {prior['mean_abs_correlation']:.2f}; docs/shape-model.md)") if prior else "z ~ N(0, 1)"
    recipe = t["recipe"]
    parts = template.parts.names
    rows = "\n".join(
        f"| {name} | {r['train']['parts'][name]:.3f} | {r['val']['parts'][name]:.3f} | "
        f"{result['locality'][name]['delta_in_mm']:.2f} | {result['locality'][name]['delta_out_mm']:.3f} |"
        for name in parts)
    augment = recipe.get("augment", "none")
    augment_row = ("`rotate`: each batch face is mean + cos t (x_i - mean) + sin t (x_j - mean) with another training "
                   "face j, t ~ U(0, 2 pi), which keeps a Gaussian shape distribution (docs/shape-model.md measures it "
                   "against the thesis's plain faces)") if augment == "rotate" else "none (the training faces as they are)"
    verdict = _verdict(result, base)
    f = result["fidelity"]
    wide_row = (f"| faces at 1.5x the identity spread ({f['wide']['count']} unseen, `facegen data ict --spread 1.5`), mean error | "
                f"{f['wide']['model_mm']:.3f} mm vs PCA-64 {f['wide']['pca64_mm']:.3f} mm ({f['wide']['ratio']:.2f}x) | <= 1.5x |\n"
                ) if "wide" in f else ""
    arch = result["architecture"]
    fc_words = (f"block FC (each sub-latent feeds its part's coarse vertices and a {arch.get('fc_band_mm', 10.0):g} mm "
                f"band; facegen/shape/blockfc.py)" if arch.get("decoder_fc") == "block" else "FC")
    floors = result["linear_floors"]
    baseline = ""
    if base:
        br = base["recon"]
        base_aug = base["training"]["recipe"].get("augment", "none")
        baseline = f"""
## Baseline: CoMA-style global VAE, same data and budget

One encoder of the same shape on the whole mesh, the same {sum(part_sizes(base['architecture']))}-number latent and decoder, no
contrastive term, the same recipe ({base['training']['epochs']} epochs, augmentation `{base_aug}`, {base['training']['minutes']:.1f} min here).

| model | train mm | validation mm | resampled sub-latent: δ_in mm | δ_out mm | δ_out / δ_in |
|---|---|---|---|---|---|
| this model (part-based) | {r['train']['mean_mm']:.3f} | {r['val']['mean_mm']:.3f} | {result['locality']['mean']['delta_in_mm']:.2f} | {result['locality']['mean']['delta_out_mm']:.3f} | {result['locality']['mean']['ratio']:.3f} |
| CoMA-style global VAE | {br['train']['mean_mm']:.3f} | {br['val']['mean_mm']:.3f} | {base['locality']['mean']['delta_in_mm']:.2f} | {base['locality']['mean']['delta_out_mm']:.3f} | {base['locality']['mean']['ratio']:.3f} |

For the global model the "parts" of the latent are just consecutive slices of those sizes; its δ_out
shows that nothing ties them to a region.
"""
    return f"""# shape-ict: part-based graph VAE on the ICT-FaceKit skin

The default shape model of facegen: the part-based graph VAE of Aliari (2023), sections 2.3-2.5,
with one Chebyshev encoder per part ({latent_words(arch)}) and one decoder.

| | |
|---|---|
| template | `{template.name}`, hash `{template.hash}` (11,248 vertices, 8 parts) |
| data | `facegen data ict --count 1000 --seed 0`: 1,000 identities from the kit's 100 identity modes, w ~ N(0, 1); first 800 train, last 200 validation |
| architecture | part encoders Cheb(16) . down x2 . Cheb(32) . down x2 . FC -> mu, logvar (the part's size); decoder {fc_words} . Cheb(32) . up . Cheb(16) . up . Cheb(3); K = 6, ELU; hierarchy 11,248 / 5,624 / 2,812 vertices |
| normalization | (x - mean face of the training split) / one global std ({result.get('std_mm', 0):.3f} mm) |
| recipe | L1 + {recipe['w_kl']:g} KL + w_con x contrastive (eq. 2.6, U(-{recipe['contrastive_range']:g}, {recipe['contrastive_range']:g})), w_con {recipe['w_con']:g} x {recipe['w_con_growth']:g} per epoch; Adam {recipe['lr']:g}, x{recipe['lr_decay']:g} per epoch, {recipe['warmup_steps']}-step linear warm-up; batch {recipe['batch_size']}; {recipe['epochs']} epochs; seed {recipe['seed']} |
| loss reduction | `{recipe.get('reduction', 'mean')}`: {"the L1 terms of eq. 2.4 and 2.6 as written, norms summed over the 3V coordinates (mean over the batch), so the 1e-3 KL is weak against them" if recipe.get('reduction') == 'sum' else "L1 terms averaged over coordinates"} |
| contrastive term | `{recipe['contrastive']}`: {"one random part per face per step, scaled by the part count (an unbiased estimate of the sum over parts with one extra decode instead of eight; docs/shape-model.md compares it with the full sum)" if recipe['contrastive'] == 'sampled' else recipe['contrastive']} |
| augmentation | {augment_row} |
| sampling prior | {prior_row} |
| training time | {t['minutes']:.1f} minutes, {t['epochs']} epochs, on this 2-core CPU ({result['cpu']}), torch {torch.__version__}, {result.get('training_threads', 2)} thread(s){'; ' + result['training_note'] if result.get('training_note') else ''} |
| weights | `weights.safetensors`, {result['weights_mb']} MB (float16; decoded in float32) |

## Numbers (measured by `benchmarks/shape_model.py`, results in `benchmarks/results/shape_model.json`)

| measure | value | target |
|---|---|---|
| validation reconstruction, mean per-vertex error | **{r['val']['mean_mm']:.3f} mm** (train {r['train']['mean_mm']:.3f} mm) | <= 0.90 mm |
| realism: median distance of a sample to its nearest training face | {s['sample_to_train_median_mm']:.3f} mm vs {s['val_to_train_median_mm']:.3f} mm for validation faces (ratio {s['realism_ratio']:.2f}) | ratio <= 1.5 |
| diversity: mean pairwise distance, samples vs dataset | {s['sample_pairwise_mean_mm']:.3f} mm vs {s['data_pairwise_mean_mm']:.3f} mm (ratio {s['diversity_ratio']:.2f}) | ratio >= 0.8 |
| damped modes: std of the kit's identity weights fitted to {f['identity_weight_std']['count']} samples (reconstructions; real faces) | {f['identity_weight_std']['samples']:.2f} ({f['identity_weight_std']['reconstructions']:.2f}; {f['identity_weight_std']['real']:.2f}) | >= 0.9 |
| smoothness: umbrella-Laplacian magnitude of the displacement from the mean face, reconstructions / samples vs real | {f['roughness_mm']['reconstructions_ratio']:.2f}x / {f['roughness_mm']['samples_ratio']:.2f}x ({f['roughness_mm']['real']:.3f} mm real) | <= 1.1x |
| largest single-vertex validation error | {f['worst_vertex_mm']['model']:.1f} mm vs PCA-64 {f['worst_vertex_mm']['pca64']:.1f} mm ({f['worst_vertex_mm']['ratio']:.2f}x) | <= 2x |
{wide_row}| decoding, batches of {d['batch']} | {d['faces_per_second']:.0f} faces/s{' (' + result['decode_note'] + ')' if result.get('decode_note') else ''} | >= 200 |
| training time | {t['minutes']:.1f} min | <= 90 min |

{verdict}

Samples: {s['count']} faces, seed {s['seed']}. For scale: the best {floors['whole_pca_dims']}-number linear model on this data
(PCA of the training split) errs {floors['whole_pca_val_mm']:.2f} mm on the validation faces; the best
linear model that, like a perfectly local decoder, rebuilds each part from its own numbers alone
errs {floors['per_part_pca_val_mm']:.2f} mm (the kit's identity modes move the whole face together); the thesis
reports 1.51 mm on its 892 scans.

Per part (mean per-vertex error, and how far the part moves when its own sub-latent is
redrawn from N(0, 1) on 50 validation faces, inside (δ_in) and outside (δ_out) the part):

| part | train mm | validation mm | δ_in mm | δ_out mm |
|---|---|---|---|---|
{rows}
{baseline}
![samples](../../docs/samples.png)

Reproduce: `facegen data ict --count 1000 --seed 0 --out data/ict1000` then
`facegen train shape --data data/ict1000 --out runs/shape-ict{train_flags(result)}` and
`facegen train export runs/shape-ict models/shape-ict`, and
`facegen eval recon --model models/shape-ict --data data/ict1000`.

## Licence

facegen is MIT. These weights were trained on shapes made from the ICT-FaceKit, whose licence
follows:

```
{license_text.strip()}
```
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--baseline")
    ap.add_argument("--data", required=True)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--out", required=True)
    ap.add_argument("--card")
    ap.add_argument("--grid", help="write a sample grid PNG here")
    ap.add_argument("--wide", help="dataset of faces at a larger identity spread (facegen data ict --spread 1.5)")
    ap.add_argument("--training-note", default="", help="what the card should say about how the run shared the machine")
    ap.add_argument("--training-threads", type=int, default=2, help="threads the training run used")
    ap.add_argument("--card-from", help="rebuild the card from this --out JSON instead of measuring")
    ap.add_argument("--decode-note", default="", help="what the card should say about the decoding measurement")
    args = ap.parse_args()
    torch.set_num_threads(2)
    dataset = load_dataset(args.data)
    template = dataset.template()
    if args.card_from:
        saved = json.loads(Path(args.card_from).read_text())
        result, base = saved["model"], saved["baseline"]
        result["decode_note"] = args.decode_note or result.get("decode_note", "")
        Path(args.card).write_text(card(result, base, template, kit.license_text(kit.find_kit())))
        return
    result = measure(args.model, args.data, template, args.samples, args.wide)
    result["cpu"] = cpu_name()
    result["training_note"] = args.training_note
    result["training_threads"] = args.training_threads
    result["std_mm"] = float(load_shape_model(args.model, template).std)
    sizes = part_sizes(result["architecture"])
    result["linear_floors"] = linear_floors(args.data, template, dims=64, per_part=sizes)
    base = measure(args.baseline, args.data, template, args.samples, args.wide) if args.baseline else None
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"model": result, "baseline": base}, indent=2) + "\n")
    print(json.dumps({"val_mm": result["recon"]["val"]["mean_mm"], **{k: result["samples"][k] for k in ("realism_ratio", "diversity_ratio")},
                      "faces_per_second": result["decode"]["faces_per_second"],
                      "baseline_val_mm": base["recon"]["val"]["mean_mm"] if base else None}, indent=1))
    if args.card:
        Path(args.card).write_text(card(result, base, template, kit.license_text(kit.find_kit())))
    if args.grid:
        from facegen.io.images import write_image
        from facegen.render import contact_sheet
        from facegen.shape.sample import sample_faces

        model = load_shape_model(args.model, template)
        faces = sample_faces(model, 12, seed=0)
        write_image(args.grid, contact_sheet(faces, template.tris, cols=3, size=240,
                                             labels=[f"seed 0 #{i}" for i in range(12)]))


if __name__ == "__main__":
    main()
