"""Adaptive discriminator augmentation (ADA, Karras et al. 2020) for UV atlases.

Every image the discriminator sees, real or generated, goes through :func:`augment` with
probability ``p`` per transform and per image; the transforms are differentiable in the image,
so the generator learns through them. Because they are applied to both sides and are
"non-leaking" for p < about 0.8, G learns the clean distribution.

Chosen transforms (for an albedo atlas, where position carries meaning):

* **integer translation** by up to 1/16 of the height, reflected at the borders: a pure shift of
  texels, no resampling blur;
* **isotropic scaling** by 2^N(0, 0.1^2) (about +-10 %), bilinear, reflected at the borders;
* **colour**: brightness (add N(0, 0.1^2)), contrast (x lognormal(0, (0.5 ln 2)^2) about the
  image mean), saturation (x lognormal(0, (ln 2)^2) about the luma) in the encoded [-1, 1]
  space. No hue rotation: skin hue is a narrow, meaningful range and the generator should not
  be pushed to model blue skin.

Left out on purpose: **x-flips** and 90-degree rotations (the atlas is not mirror-symmetric:
tile 1001 holds the face, tile 1002 the head, and left/right sides of the face sit at fixed
places; a flipped atlas is not a valid atlas and would leak), arbitrary rotation and
anisotropic scaling (they move features across islands), cutout and noise (they teach D
texture statistics that albedo maps do not have).

:class:`AdaController` holds ``p`` and adjusts it from the overfitting heuristic
r_t = E[sign(D(real))]: every ``interval`` steps, p += sign(r_t - target) x
(batch x interval) / (speed_kimg x 1000), clamped to [0, p_max]. r_t near 1 means D is sure
of every real image (overfitting): p rises; below the target p falls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class AugmentConfig:
    """Strengths of the transforms (see the module docstring)."""

    translate_frac: float = 1.0 / 16.0
    scale_std: float = 0.1
    brightness_std: float = 0.1
    contrast_std: float = 0.5
    saturation_std: float = 1.0


def _reflect_index(i: torch.Tensor, n: int) -> torch.Tensor:
    """Reflect integer indices into [0, n) (edge texel not repeated)."""
    period = 2 * (n - 1) if n > 1 else 1
    i = torch.remainder(i, period)
    return torch.where(i >= n, period - i, i)


def _translate(x: torch.Tensor, dy: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """Shift each image (N, C, H, W) by integer (dy, dx) (N,), reflecting at the borders."""
    n, c, h, w = x.shape
    rows = _reflect_index(torch.arange(h, device=x.device)[None] - dy[:, None], h)  # (N, H)
    cols = _reflect_index(torch.arange(w, device=x.device)[None] - dx[:, None], w)  # (N, W)
    x = torch.gather(x, 2, rows[:, None, :, None].expand(n, c, h, w))
    return torch.gather(x, 3, cols[:, None, None, :].expand(n, c, h, w))


def _scale(x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Zoom each image by s (N,) about its centre, bilinear, reflected at the borders."""
    n = x.shape[0]
    theta = torch.zeros(n, 2, 3, device=x.device, dtype=x.dtype)
    theta[:, 0, 0] = 1.0 / s
    theta[:, 1, 1] = 1.0 / s
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)


LUMA = (0.2126, 0.7152, 0.0722)


def augment(x: torch.Tensor, p: float, generator: torch.Generator | None = None,
            cfg: AugmentConfig = AugmentConfig()) -> torch.Tensor:
    """Augment images (N, 3, H, W) in [-1, 1]; each transform applies to each image with probability p.

    Returns a tensor of the same shape (x itself when p == 0). Differentiable in x.
    """
    if p <= 0:
        return x
    n, _, h, w = x.shape
    dev = x.device

    def chosen():
        return torch.rand(n, generator=generator, device=dev) < p

    def normal():
        return torch.randn(n, generator=generator, device=dev)

    # Geometry.
    on = chosen()
    max_dy, max_dx = max(1, round(cfg.translate_frac * h)), max(1, round(cfg.translate_frac * w))
    dy = torch.randint(-max_dy, max_dy + 1, (n,), generator=generator, device=dev) * on
    dx = torch.randint(-max_dx, max_dx + 1, (n,), generator=generator, device=dev) * on
    if bool(on.any()):
        x = _translate(x, dy, dx)
    on = chosen()
    s = torch.where(on, torch.exp2(normal() * cfg.scale_std), torch.ones(n, device=dev))
    if bool(on.any()):
        x = _scale(x, s)
    if x.shape[1] != 3:  # skin-parameter maps: brightness, contrast and saturation mean nothing there
        return x
    # Colour.
    b = normal() * cfg.brightness_std * chosen()
    x = x + b[:, None, None, None]
    c = torch.where(chosen(), torch.exp2(normal() * cfg.contrast_std), torch.ones(n, device=dev))
    mean = x.mean((1, 2, 3), keepdim=True)
    x = (x - mean) * c[:, None, None, None] + mean
    sat = torch.where(chosen(), torch.exp2(normal() * cfg.saturation_std), torch.ones(n, device=dev))
    luma = (x * torch.tensor(LUMA, device=dev, dtype=x.dtype)[None, :, None, None]).sum(1, keepdim=True)
    return (x - luma) * sat[:, None, None, None] + luma


class AdaController:
    """The augmentation probability p and its update from sign(D(real)).

    target:     the r_t the controller aims at (0.6 in the paper)
    interval:   update every this many discriminator steps
    speed_kimg: p can go from 0 to 1 in this many thousand real images
    """

    def __init__(self, p: float = 0.0, target: float = 0.6, interval: int = 4, speed_kimg: float = 100.0,
                 batch: int = 16, p_max: float = 1.0):
        self.p = float(p)
        self.target = float(target)
        self.interval = int(interval)
        self.speed_kimg = float(speed_kimg)
        self.batch = int(batch)
        self.p_max = float(p_max)
        self._sum = 0.0
        self._count = 0
        self._steps = 0
        self.last_rt = math.nan

    def observe(self, real_logits: torch.Tensor) -> None:
        """Accumulate sign(D(real)) of one discriminator step; adjust p every ``interval`` calls."""
        signs = torch.sign(real_logits.detach()).flatten()
        self._sum += float(signs.sum())
        self._count += signs.numel()
        self._steps += 1
        if self._steps >= self.interval:
            self.adjust()

    def adjust(self) -> None:
        if self._count == 0:
            return
        rt = self._sum / self._count
        step = (self.batch * self.interval) / (self.speed_kimg * 1000.0)
        self.p = float(min(max(self.p + math.copysign(step, rt - self.target) if rt != self.target else self.p, 0.0),
                           self.p_max))
        self.last_rt = rt
        self._sum, self._count, self._steps = 0.0, 0, 0

    def state(self) -> dict:
        return {"p": self.p, "target": self.target, "interval": self.interval, "speed_kimg": self.speed_kimg,
                "batch": self.batch, "p_max": self.p_max}

    @classmethod
    def from_state(cls, d: dict) -> AdaController:
        return cls(**d)
