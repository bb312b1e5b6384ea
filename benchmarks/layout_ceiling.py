"""How much of the upscaler's PSNR target the atlas layout can give: an oracle on the layout texels.

    python benchmarks/layout_ceiling.py --data data/albedo300 --heldout data/albedo-held100 --maps 8 \
        --out benchmarks/results/layout_ceiling.json

The upscaler's layout detail map (facegen.texture.upscaler) adds, on the texels where the
training maps' mean fine detail is largest, that mean times a gain the network predicts. This
measures what any such model could reach at best. Over the training maps it takes the residual
r = map - bilinear(box-shrunk map) on the same texels (the largest ``--fraction`` of the mean's
energy), its mean and its principal components; on each held-out map it adds to the bilinear
upsampling the mean plus the best combination of the first K components, with coefficients
fitted to that map's own residual (an oracle: the network has to guess them from the
256 x 128 input). PSNR on 8-bit sRGB against the real map, as `facegen eval texture` measures
it, beside bicubic's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import write_result  # noqa: E402

from facegen.texture.albedoset import load_albedo_set  # noqa: E402
from facegen.texture.evaluate import psnr  # noqa: E402
from facegen.texture.upscaler import atlas_downscale, bicubic_up  # noqa: E402

COMPONENTS = (0, 1, 2, 4, 8, 16)


def shrink_and_base(srgb8: np.ndarray, scale: int):
    """(H, W, 3) uint8 -> the map, its 8-bit shrunk copy and that copy's bilinear upsampling, (1, 3, ., .)."""
    hr = torch.from_numpy(srgb8).permute(2, 0, 1).float()[None] / 255.0
    low = torch.round(atlas_downscale(hr, scale) * 255.0) / 255.0
    return hr, low, F.interpolate(low, scale_factor=scale, mode="bilinear", align_corners=False)


def image(t: torch.Tensor) -> np.ndarray:
    return t[0].clamp(0, 1).permute(1, 2, 0).numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="training albedo set")
    ap.add_argument("--heldout", type=Path, required=True, help="held-out albedo set")
    ap.add_argument("--maps", type=int, default=8, help="held-out maps to measure")
    ap.add_argument("--scale", type=int, default=8)
    ap.add_argument("--fraction", type=float, default=0.08, help="share of the texels (as --layout-fraction)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/layout_ceiling.json"))
    args = ap.parse_args()
    train, held = load_albedo_set(args.data), load_albedo_set(args.heldout)
    s = args.scale
    residuals = []
    for i in range(len(train)):
        hr, _, base = shrink_and_base(train.image(i, linear=False), s)
        residuals.append((hr - base)[0].reshape(3, -1).numpy())
    r = np.stack(residuals)  # (n, 3, texels)
    mean = r.mean(0)
    texels = int(round(args.fraction * mean.shape[1]))
    keep = np.sort(np.argsort((mean ** 2).sum(0))[::-1][:texels])
    a = r[:, :, keep].reshape(len(r), -1).astype(np.float64)
    m = a.mean(0)
    a -= m
    w, v = np.linalg.eigh(a @ a.T)
    w, v = w[::-1], v[:, ::-1]
    k_max = min(max(COMPONENTS), int((w > 1e-12 * w[0]).sum()))
    pcs = (v[:, :k_max].T @ a) / np.sqrt(w[:k_max])[:, None]  # orthonormal rows
    rows = []
    for i in range(min(args.maps, len(held))):
        hr, low, base = shrink_and_base(held.image(i, linear=False), s)
        own = (hr - base)[0].reshape(3, -1).numpy()[:, keep].ravel() - m
        row = {"map": held.files[i].name, "psnr_bicubic_db": psnr(image(bicubic_up(low, s)), image(hr))}
        for k in (c for c in COMPONENTS if c <= k_max):
            add = m + (pcs[:k].T @ (pcs[:k] @ own) if k else 0.0)
            y = base.clone()[0].reshape(3, -1)
            y[:, keep] += torch.from_numpy(add.reshape(3, -1)).float()
            row[f"psnr_layout_k{k}_db"] = psnr(image(y.reshape(1, *base.shape[1:])), image(hr))
        rows.append(row)
    gains = {k: float(np.mean([r[k] - r["psnr_bicubic_db"] for r in rows])) for k in rows[0] if k.startswith("psnr_layout")}
    result = {"what": __doc__.split("\n\n")[2].replace("\n", " "), "scale": s, "fraction": args.fraction,
              "texels": texels, "train_maps": len(train), "maps": len(rows),
              "variance_share_of_components": [round(float(x), 4) for x in (w[:k_max] / w.sum())],
              "gain_over_bicubic_db": gains, "per_map": rows}
    write_result(args.out, result)
    print(json.dumps(gains, indent=1))


if __name__ == "__main__":
    main()
