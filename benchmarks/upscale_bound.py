"""What the upscaler's two quality targets ask for together, measured without any network.

    python benchmarks/upscale_bound.py --heldout data/albedo-held100 --maps 8 \
        --out benchmarks/results/upscale_bound.json

On held-out maps shrunk x8 as in `facegen eval texture` (facegen.texture.evaluate), compare
bicubic with bicubic plus detail of the right energy that is not the map's own: the
high-pass of the next held-out map (x - G_sigma(x), the band the high-frequency energy
measure counts), scaled so the sum holds the real map's high-frequency energy. Any output whose fine detail is not predictable from the low-resolution
input stands where the second one does: its high-frequency energy can match the real maps',
but each unit of that energy adds to the squared error instead of removing it. The gap between
the two PSNRs is what matching the energy costs when the detail cannot be predicted.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import write_result  # noqa: E402

from facegen.io.images import read_image  # noqa: E402
from facegen.texture.evaluate import high_frequency_energy, psnr  # noqa: E402
from facegen.texture.upscaler import atlas_downscale, bicubic_up  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heldout", type=Path, required=True, help="folder of held-out albedo maps (PNG)")
    ap.add_argument("--maps", type=int, default=8)
    ap.add_argument("--scale", type=int, default=8)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/upscale_bound.json"))
    args = ap.parse_args()
    files = sorted(args.heldout.glob("*.png"), key=lambda p: int(p.stem.rsplit("_", 1)[-1]))[: args.maps + 1]
    if len(files) < 2:
        sys.exit(f"{args.heldout}: need at least 2 PNG maps, found {len(files)}")
    hr = [np.asarray(read_image(f), dtype=np.float64)[..., :3] / 255.0 for f in files]
    s = args.scale
    rows = []
    for i in range(len(hr) - 1):
        x, other = hr[i], hr[i + 1]
        t = torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1), dtype=np.float32))[None]
        bi = bicubic_up(atlas_downscale(t, s), s).clamp(0, 1)[0].permute(1, 2, 0).numpy().astype(np.float64)
        detail = other - ndimage.gaussian_filter(other, sigma=(s / 2, s / 2, 0), mode="nearest")
        e = high_frequency_energy(x, s)
        # Scaled so bicubic's own high band plus this one hold the real map's energy (ratio ~1).
        detail *= np.sqrt(max(0.0, e - high_frequency_energy(bi, s)) / float((detail**2).mean()))
        rows.append({"map": files[i].name, "psnr_bicubic_db": psnr(bi, x), "psnr_bicubic_plus_detail_db": psnr(bi + detail, x),
                     "hf_ratio_bicubic": high_frequency_energy(bi, s) / e,
                     "hf_ratio_bicubic_plus_detail": high_frequency_energy(np.clip(bi + detail, 0, 1), s) / e})
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "map"}
    mean["psnr_change_db"] = mean["psnr_bicubic_plus_detail_db"] - mean["psnr_bicubic_db"]
    result = {"what": __doc__.split("\n\n")[2].replace("\n", " "), "scale": s, "maps": len(rows),
              "mean": mean, "per_map": rows}
    write_result(args.out, result)
    print(json.dumps(mean, indent=1))


if __name__ == "__main__":
    main()
