"""Fast vertex-drag editing (thesis eq. 2.7) on a frozen decoder.

``facegen.shape.edit.edit`` is the exact, straightforward reference: PyTorch autograd through the
whole ``MeshDecoder`` for every Adam step. Here the decoder's weights are frozen and only a few
latent dimensions move, which allows (measured in benchmarks/edit_latency.py, docs/editing.md):

- the FC layer as an affine map of the free dimensions: ``fc(z) = fc(z0) + W_free (z_f - z0_f)``,
  ``fc(z0)`` computed once per edit;
- channel mixing before up-sampling (``T_k(L) U X W_k = T_k(L) U (X W_k)``), so up-sampling and
  mixing run on the coarser level, then Clenshaw's recurrence on C_out channels;
- a hand-written backward without autograd: for the symmetric scaled Laplacian, the gradient
  with respect to the mixed Chebyshev coefficients is ``T_k(L) dy`` (a three-term recurrence on
  C_out channels); the transposes of the up-sampling matrices are built once; the ELU
  derivative comes from the saved outputs (``exp(x) = elu(x) + 1`` where ``x <= 0``);
- an in-place Adam on the few free numbers, the same update as ``torch.optim.Adam``;
- every multi-MB activation preallocated and written in place (``out=``, ``addmm_(beta=0)``):
  fresh large temporaries cost page faults, and ``mm(sparse, dense, out=)`` zero-fills and
  copies; activations that go through ELU stay contiguous (a strided ELU is ~5x slower).

``solver="adam"`` is the thesis's method and reproduces the reference's result (float32
round-off). ``solver="lm"`` is an option beside it: Levenberg-Marquardt / Gauss-Newton on a
smoothed eq. 2.7 (Charbonnier ``sqrt(r^2 + eps^2)`` for both the handle distances and the L1
term), using the exact Jacobian of the free dimensions from one batched forward of
``1 + n_free`` (primal and forward-mode tangents); each linearized sub-problem is solved by
iteratively reweighted least squares in the n_free-dimensional space. Its losses are reported
on the exact (unsmoothed) eq. 2.7 so the two solvers can be compared. ``solver="local"`` is
the same method on the decoder restricted to the free sub-latent's support, with the Jacobian
computed once per face and mask and then updated (facegen.shape.localedit); the editor keeps
the latest faces' full activations for it.

All sparse matrices are the model's own CSR buffers (int32 indices); nothing here modifies the
model.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch.nn import functional as F

from ..core.errors import BadInputError
from .localedit import Base, LocalPlan, LocalProblem, irls_step, solve_local
from .problem import EditOptions, EditResult, edit_result, edited_parts, free_mask, handle_weights, resolve_handles

if TYPE_CHECKING:
    from ..template import Template

SOLVERS = ("adam", "lm", "local")
# The `local` solver's L1 weights inside / outside the edited parts. Eq. 2.7's own optimum leaks
# 8.7 % more out of the part than 50 Adam iterations stop at (docs/editing.md, "The optimizer");
# weighted this way the solver lands below Adam's eq. 2.7 loss *and* its delta_out, with
# delta_in and the handle residual no worse (benchmarks/edit_quality.py).
INSIDE_WEIGHT = 0.25
OUTSIDE_WEIGHT = 4.0


def _as_mask(free, size: int) -> np.ndarray:
    mask = np.asarray(free)
    if mask.dtype != bool:
        raise BadInputError("expected a boolean mask over the latent", key="free")
    if mask.shape != (size,):
        raise BadInputError(f"expected a mask of shape ({size},), got {mask.shape}", key="free")
    if not mask.any():
        raise BadInputError("no latent dimension is free", key="free")
    return mask


class _Layer:
    """One frozen ChebConv with the up-sampling before it (None for the first layer).

    wcat (C_in, K * C_out): column k * C_out + c multiplies T_k, as ``cheb_conv`` lays it out;
    wcat_t its transpose for the backward pass.
    """

    def __init__(self, conv, up):
        w = conv.weight.detach()
        self.K, self.c_in, self.c_out = w.shape
        self.wcat = w.permute(1, 0, 2).reshape(self.c_in, self.K * self.c_out).contiguous()
        self.wcat_t = self.wcat.t().contiguous()
        self.w = w.contiguous()  # (K, C_in, C_out), per-k mixing of the batched pass
        self.bias = conv.bias.detach().clone() if conv.bias is not None else None
        self.lap = conv.laplacian  # symmetric: its own transpose
        self.n = self.lap.shape[0]
        if up is None:
            self.up = self.up_t = None
            self.n_in = self.n
        else:
            self.up = up.matrix
            self.up_t = up.matrix if up.symmetric else up.matrix_t
            self.n_in = self.up.shape[1]


class _PrimalBuffers:
    """Preallocated activations of the B = 1 pass (forward and backward).

    Fresh multi-MB temporaries cost page faults at every call, more than the arithmetic on
    them; here every big tensor is written in place. Clenshaw runs in place on the mixing's
    output: b_k overwrites c_k (a column block of a (V, K * C) buffer); sparse and dense
    products take and write such strided blocks directly (BLAS / MKL leading dimensions).
    """

    def __init__(self, dec: FrozenDecoder):
        n_c, c0 = dec.coarse
        self.a0 = torch.empty(n_c * c0)  # FC pre-activation, then (in place) its ELU
        self.pre, self.mix, self.c, self.y, self.stack, self.t, self.up_t, self.dtmp = ([] for _ in range(8))
        for layer in dec.layers:
            width = layer.K * layer.c_out
            self.pre.append(torch.empty(layer.n_in, width) if layer.up is not None else None)
            self.y.append(torch.empty(layer.n, layer.c_out))  # contiguous: strided ELU is ~5x slower
            mix = torch.empty(layer.n, width)
            stack = torch.empty(layer.n, width)
            self.mix.append(mix)
            self.stack.append(stack)
            self.c.append([mix[:, k * layer.c_out:(k + 1) * layer.c_out] for k in range(layer.K)])
            self.t.append([stack[:, k * layer.c_out:(k + 1) * layer.c_out] for k in range(layer.K)])
            self.up_t.append(torch.empty(layer.n_in, width) if layer.up is not None else None)
            self.dtmp.append(torch.empty(layer.n_in, layer.c_in))
        self.de0 = torch.empty(n_c, c0)
        self.r = torch.empty(dec.n_verts, 3)
        self.g = torch.empty(dec.n_verts, 3)


class _TangentBuffers:
    """Preallocated activations of the batched pass with B = 1 + n slots (primal, tangents).

    The mixed coefficients are laid out (K, V, B * C): each c_k is contiguous, so Clenshaw
    runs in place as in the primal pass (a (V, B, K, C) layout makes every c_k strided, and
    strided elementwise passes cost more than the sparse products).
    """

    def __init__(self, dec: FrozenDecoder, batch: int):
        n_c, c0 = dec.coarse
        self.batch = batch
        self.x0 = torch.empty(n_c, batch, c0)
        self.pre, self.mix, self.y = [], [], []
        for layer in dec.layers:
            bc = batch * layer.c_out
            self.pre.append(torch.empty(layer.K, layer.n_in, bc) if layer.up is not None else None)
            self.mix.append(torch.empty(layer.K, layer.n, bc))
            self.y.append(torch.empty(layer.n, batch, layer.c_out))


class FrozenDecoder:
    """The model's decoder as fixed tensors, with a hand-written forward, backward and JVP.

    Computes ``model.decoder`` (FC, ELU, then per level: ChebConv, ELU, up-sampling, ...,
    final ChebConv) on one latent, in normalized units; ``std`` / ``mean_face`` give mm.
    Not thread-safe: the passes write preallocated buffers, and the primal pass's outputs
    (views into them) are valid until its next call.
    """

    def __init__(self, model):
        dec = model.decoder
        if len(dec.ups) != len(dec.convs) - 1:
            raise ValueError("expected one up-sampling between consecutive convolutions")
        self.coarse = tuple(dec.coarse)  # (n_coarse, C_0)
        # (n_coarse * C_0, Z); a block FC as its dense equivalent (zeros outside the blocks), so
        # the solvers and the free-column maps below are the same for both kinds
        self.fc_weight = dec.fc_weight().contiguous()
        self.fc_bias = dec.fc.bias.detach()
        self.layers = [_Layer(conv, dec.ups[i - 1] if i > 0 else None) for i, conv in enumerate(dec.convs)]
        if self.layers[0].n_in != self.coarse[0] or self.layers[0].c_in != self.coarse[1]:
            raise ValueError("the first convolution does not match the FC output")
        self.std = float(model.std)
        self.mean_face = model.mean_face.detach()
        self.n_verts = self.mean_face.shape[0]
        self.latent_size = self.fc_weight.shape[1]
        self._primal: _PrimalBuffers | None = None
        self._tangent: dict[int, _TangentBuffers] = {}

    def primal_buffers(self) -> _PrimalBuffers:
        if self._primal is None:
            self._primal = _PrimalBuffers(self)
        return self._primal

    def fc(self, z: torch.Tensor) -> torch.Tensor:
        """z (Z,) -> the FC pre-activation (n_coarse * C_0,)."""
        return torch.addmv(self.fc_bias, self.fc_weight, z)

    # ---- the B = 1 pass ------------------------------------------------------------------
    def forward(self, h0: torch.Tensor, w_t: torch.Tensor, dz: torch.Tensor, keep: list | None = None) -> torch.Tensor:
        """Output (V, 3) normalized for the FC pre-activation h0 + w_t.T @ dz (w_t (n, .): the
        free columns' rows, a row-vector product that streams them, 2x faster than addmv).

        The result is a buffer; ``backward`` uses what this pass left in the buffers. keep: a
        list that receives, per layer, copies of the convolution's output before and after
        its ELU (None after the last), for facegen.shape.localedit.Base.
        """
        ws = self.primal_buffers()
        e = torch.addmm(h0.unsqueeze(0), dz.unsqueeze(0), w_t, out=ws.a0.unsqueeze(0)).view(-1)
        F.elu_(e)
        e = e.view(self.coarse)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            # channel mixing first (and before up-sampling): the sparse products then run on
            # C_out channels, and up-sampling on the coarser level
            if layer.up is None:
                torch.mm(e, layer.wcat, out=ws.mix[i])
            else:
                torch.mm(e, layer.wcat, out=ws.pre[i])
                ws.mix[i].addmm_(layer.up, ws.pre[i], beta=0.0)  # mm(out=) would zero-fill and copy
            c, y = ws.c[i], ws.y[i]
            # Clenshaw in place: b_k = c_k + 2 L b_{k+1} - b_{k+2} (over c_k); y = c_0 + L b_1 - b_2
            for k in range(layer.K - 2, 0, -1):
                if k + 2 < layer.K:
                    c[k].sub_(c[k + 2])
                c[k].addmm_(layer.lap, c[k + 1], alpha=2.0)
            if layer.K == 1:
                y.copy_(c[0])
            else:
                if layer.K > 2:
                    c[0].sub_(c[2])
                torch.addmm(c[0], layer.lap, c[1], out=y)
            if layer.bias is not None:
                y.add_(layer.bias)
            if keep is not None:
                keep.append(y.clone())
            if i < last:
                F.elu_(y)
                e = y
            if keep is not None:
                keep.append(y.clone() if i < last else None)
        return y

    def grad_output_buffer(self) -> torch.Tensor:
        """Where the caller writes d loss / d output (V, 3) before ``backward``."""
        return self.primal_buffers().t[-1][0]

    def backward(self) -> torch.Tensor:
        """The gradient w.r.t. the FC pre-activation (n_coarse * C_0,), from the gradient in
        ``grad_output_buffer()`` and the last ``forward``'s saved activations."""
        ws = self.primal_buffers()
        for i in range(len(self.layers) - 1, -1, -1):
            layer = self.layers[i]
            t = ws.t[i]
            # d loss / d c_k = T_k(L)^T dy = T_k(L) dy (L symmetric): the three-term recurrence
            # on C_out channels, written where the mixing's gradient expects it
            if layer.K > 1:
                t[1].addmm_(layer.lap, t[0], beta=0.0)
            for k in range(2, layer.K):
                torch.addmm(t[k - 2], layer.lap, t[k - 1], beta=-1.0, alpha=2.0, out=t[k])
            src = ws.stack[i]
            if layer.up_t is not None:
                ws.up_t[i].addmm_(layer.up_t, src, beta=0.0)
                src = ws.up_t[i]
            target = ws.de0 if i == 0 else ws.t[i - 1][0]
            torch.mm(src, layer.wcat_t, out=target)
            # ELU'(x) = 1 where x > 0, exp(x) = elu(x) + 1 elsewhere: from the saved output e.
            e = ws.a0.view(self.coarse) if i == 0 else ws.y[i - 1]
            torch.clamp(e, max=0.0, out=ws.dtmp[i])
            target.addcmul_(target, ws.dtmp[i])
        return ws.de0.view(-1)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z (Z,) -> verts (V, 3) mm, a new tensor; equals ``model.decode(z[None])[0]`` up to
        round-off."""
        y = self.forward(self.fc(z), self.fc_weight[:, :0].t(), z[:0])
        return (y * self.std).add_(self.mean_face)  # rounded as model.denormalize

    # ---- the batched pass: output and Jacobian --------------------------------------------
    def jacobian(self, a0: torch.Tensor, tangents: torch.Tensor) -> torch.Tensor:
        """FC pre-activation a0 (n_coarse * C_0,) and n tangents of it (n_coarse, n, C_0) ->
        (V, 1 + n, 3) normalized: slot 0 the output, slots 1.. its directional derivatives,
        in one batched pass (forward mode). The result is a buffer, valid until the next call."""
        batch = 1 + tangents.shape[1]
        if batch not in self._tangent:
            self._tangent[batch] = _TangentBuffers(self, batch)
        ws = self._tangent[batch]
        x = ws.x0
        x[:, 0].copy_(a0.view(self.coarse))
        x[:, 1:].copy_(tangents)
        for i, layer in enumerate(self.layers):
            e = F.elu(x[:, 0])
            x[:, 1:].mul_(e.clamp(max=0.0).add_(1.0).unsqueeze(1))  # tangents times ELU'(x)
            x[:, 0].copy_(e)
            flat = x.view(-1, layer.c_in)
            n, bc = layer.n, batch * layer.c_out
            mix = ws.mix[i]
            for k in range(layer.K):  # channel mixing, c_k = x W_k, each into its own slab
                if layer.up is None:
                    torch.mm(flat, layer.w[k], out=mix[k].view(-1, layer.c_out))
                else:
                    torch.mm(flat, layer.w[k], out=ws.pre[i][k].view(-1, layer.c_out))
                    mix[k].addmm_(layer.up, ws.pre[i][k], beta=0.0)
            y = ws.y[i]
            for k in range(layer.K - 2, 0, -1):  # Clenshaw in place, as in ``forward``
                if k + 2 < layer.K:
                    mix[k].sub_(mix[k + 2])
                mix[k].addmm_(layer.lap, mix[k + 1], alpha=2.0)
            if layer.K == 1:
                y.view(n, bc).copy_(mix[0])
            else:
                if layer.K > 2:
                    mix[0].sub_(mix[2])
                torch.addmm(mix[0], layer.lap, mix[1], out=y.view(n, bc))
            if layer.bias is not None:
                y[:, 0].add_(layer.bias)  # the bias moves the primal only
            x = y
        return x


class _Problem:
    """Per-edit constants of eq. 2.7 on the normalized output y (V, 3):
    F = y * std + mean_face (mm), r = F - face0, loss = sum_h hw_h ||F_h - t_h|| + sum reg_w * |r|
    (hw: 1 / H, eq. 2.7's mean, unless given; reg_w = w_reg / (3 * n_other) off the handles, 0 on
    them, all 0 without regularization)."""

    def __init__(self, dec: FrozenDecoder, handle_idx, targets, face0, w_reg, regularize, weights=None):
        self.std = dec.std
        self.mean_face = dec.mean_face
        self.face0 = face0 = torch.as_tensor(np.asarray(face0), dtype=torch.float32)
        self.hv = torch.as_tensor(np.asarray(handle_idx, dtype=np.int64)).reshape(-1)
        tgt = torch.as_tensor(np.asarray(targets), dtype=torch.float32).reshape(-1, 3)
        if len(tgt) != len(self.hv) or len(self.hv) == 0:
            raise BadInputError("expected one (x, y, z) target per handle vertex", key="targets")
        self.tgt = tgt
        self.hoff = face0[self.hv] - tgt  # F_h - t_h = r_h + hoff
        self.n_h = len(self.hv)
        self.weighted = weights is not None
        if weights is None:
            self.hw = torch.full((self.n_h,), 1.0 / self.n_h)
        else:
            self.hw = torch.as_tensor(np.asarray(weights), dtype=torch.float32).reshape(-1)
            if self.hw.shape != (self.n_h,):
                raise BadInputError("expected one weight per handle vertex", key="weights")
        n_other = dec.n_verts - self.n_h
        self.regularize = bool(regularize) and n_other > 0
        self.reg_w = torch.full((dec.n_verts, 3), float(w_reg) / (3 * n_other) if self.regularize else 0.0)
        self.reg_w[self.hv] = 0.0

    def loss_and_grad(self, y: torch.Tensor, r: torch.Tensor, g: torch.Tensor, grad_out: torch.Tensor):
        """y (V, 3) -> the loss (0-d); d loss / d y is written into grad_out (V, 3).
        r, g: (V, 3) scratch buffers."""
        self.residual(y, out=r)
        if self.regularize:
            torch.sign(r, out=g)  # |x|' = sign(x), 0 at 0 like autograd's abs
            g.mul_(self.reg_w)
            loss = torch.dot(g.view(-1), r.view(-1))  # sum reg_w |r|
        else:
            g.zero_()
            loss = None
        dh = r[self.hv].add_(self.hoff)
        dist = dh.norm(dim=1)
        # d||d||/dd = d / ||d|| (0 at d = 0, like autograd's norm); the mean as the reference
        # rounds it unless there are weights (pins)
        if self.weighted:
            term = torch.dot(dist, self.hw)
            g[self.hv] = dh * (self.hw / dist.clamp_min(1e-30)).unsqueeze(1)
        else:
            term = dist.mean()
            g[self.hv] = dh / (dist * self.n_h).clamp_min_(1e-30).unsqueeze(1)
        loss = term if loss is None else loss + term
        torch.mul(g, self.std, out=grad_out)
        return loss

    def residual(self, y: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """r = F - face0 (V, 3) mm, with F rounded as ``model.denormalize``: at z = z0 and
        face0 from the same decoder, r is exactly 0 (so is the regularizer's gradient, as in
        the reference's first step)."""
        r = torch.mul(y, self.std, out=out)
        return r.add_(self.mean_face).sub_(self.face0)

    def value(self, y: torch.Tensor) -> float:
        """The exact loss at y (V, 3)."""
        r = self.residual(y)
        loss = torch.dot((r[self.hv] + self.hoff).norm(dim=1), self.hw)
        if self.regularize:
            loss = loss + torch.dot(r.abs().view(-1), self.reg_w.view(-1))
        return float(loss)


class FastEditor:
    """Eq. 2.7 edits on a frozen ShapeVAE; per-free-mask tensors are built once and cached.

    Build once per model (its weights must not change afterwards); ``solve`` takes any free
    mask (a part's sub-latent, several, or all of z for the global ablation). Not thread-safe.

    The ``local`` solver keeps the full activations of the latest faces (``Base``, at most
    ``BASES``): a face edited again (a drag that goes on, or the next edit of a chain, whose
    base is the previous result: its activations come from the restricted deltas) needs no
    full forward pass.
    """

    BASES = 4

    def __init__(self, model):
        self.model = model
        self.decoder = FrozenDecoder(model)
        self._free_cache: dict[bytes, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        self._plans: dict[bytes, LocalPlan] = {}
        self._bases: dict[bytes, Base] = {}
        self.last_timing: dict = {}  # the latest solve's timing (``edit`` does not return it)

    def _free_maps(self, free: np.ndarray):
        """For the free mask: W_f (n_coarse * C_0, n) for addmv, its transpose (n, n_coarse * C_0)
        for the gradient, and the FC tangents (n_coarse, n, C_0) for the Jacobian; cached."""
        key = free.tobytes()
        if key not in self._free_cache:
            d = self.decoder
            w = d.fc_weight[:, torch.as_tensor(free)].contiguous()
            w_t = w.t().contiguous()
            tan = w_t.view(-1, *d.coarse).permute(1, 0, 2).contiguous()
            self._free_cache[key] = (w, w_t, tan)
        return self._free_cache[key]

    def plan(self, free: np.ndarray) -> LocalPlan:
        """The supports and restricted operators of a free mask (facegen.shape.localedit), cached."""
        free = _as_mask(free, self.decoder.latent_size)
        key = free.tobytes()
        if key not in self._plans:
            self._plans[key] = LocalPlan(self.decoder, free)
        return self._plans[key]

    def base(self, z: np.ndarray | torch.Tensor) -> Base:
        """The full activations at latent z (Z,): from the cache, or one full forward pass."""
        z_t = torch.as_tensor(np.asarray(z, dtype=np.float32)).reshape(-1)
        key = z_t.numpy().tobytes()
        base = self._bases.pop(key, None)
        if base is None:
            with torch.no_grad():
                base = Base(self.decoder, z_t)
        self._remember(key, base)
        return base

    def _remember(self, key: bytes, base: Base) -> None:
        self._bases[key] = base  # the newest last; the oldest goes first
        while len(self._bases) > self.BASES:
            del self._bases[next(iter(self._bases))]

    def clear_bases(self) -> None:
        """Forget the cached activations (the next edit of any face runs a full forward)."""
        self._bases.clear()

    def solve(self, z0: np.ndarray, free: np.ndarray, handle_idx: np.ndarray, targets: np.ndarray,
              face0: np.ndarray | None = None, w_reg: float = 3.0, regularize: bool = True, iterations: int = 50,
              lr: float = 0.1, solver: str = "adam", lm_iterations: int = 6, eps: float = 0.05,
              weights: np.ndarray | None = None) -> tuple[np.ndarray, list[float], dict]:
        """Minimize eq. 2.7 over the free dimensions of z, starting at z0.

        z0 (Z,); free (Z,) bool; handle_idx (H,) vertex indices; targets (H, 3) mm; face0 (V, 3)
        mm, the face before the edit (the regularizer's reference); None: decoded from z0 here,
        which makes the regularizer exactly 0 at z0 as in the reference (a face0 from
        ``model.decode`` differs by float round-off, whose signs the L1 gradient then sees in
        the first step). weights (H,): each handle's weight in the handle term (None: 1 / H,
        eq. 2.7's mean). ``solver="adam"``: the thesis's ``iterations`` Adam steps at ``lr``
        (torch.optim.Adam's defaults otherwise), as ``facegen.shape.edit.edit``. ``solver="lm"``:
        at most ``lm_iterations`` Levenberg-Marquardt steps on eq. 2.7 smoothed with ``eps`` mm
        (see the module docstring); ``solver="local"``: the same on the decoder restricted to
        the free dims' support (facegen.shape.localedit), at most ``lm_iterations`` steps.

        Returns (z (Z,) float32, losses, timing {forward_s, backward_s, step_s}). losses: the
        exact eq. 2.7 loss at every iterate, before its step: ``iterations`` values for "adam"
        (as the reference), one more than the steps taken for "lm" / "local" (the last at the
        returned z). The Jacobian passes count as forward, the sub-problem solves as step.
        """
        if solver not in SOLVERS:
            raise BadInputError(f"'{solver}', expected one of {', '.join(SOLVERS)}", key="solver")
        dec = self.decoder
        free = _as_mask(free, dec.latent_size)
        z0_t = torch.as_tensor(np.asarray(z0, dtype=np.float32)).reshape(-1)
        if z0_t.shape[0] != dec.latent_size:
            raise BadInputError(f"expected a latent of size {dec.latent_size}", key="z")
        with torch.no_grad():
            if solver == "local":
                z, losses, timing, _ = self._solve_local(z0_t, free, handle_idx, targets, face0, w_reg, regularize,
                                                         int(lm_iterations), float(eps), weights)
                self.last_timing = timing
                return z.numpy(), losses, timing
            if face0 is None:
                face0 = dec.decode(z0_t)
            problem = _Problem(dec, handle_idx, targets, face0, w_reg, regularize, weights)
            if solver == "adam":
                p, losses, timing = self._adam(z0_t, free, problem, int(iterations), float(lr))
            else:
                p, losses, timing = self._lm(z0_t, free, problem, int(lm_iterations), float(eps))
        z = z0_t.clone()
        z[torch.as_tensor(free)] = p
        self.last_timing = timing
        return z.numpy(), losses, timing

    def _solve_local(self, z0, free, handle_idx, targets, face0, w_reg, regularize, iterations, eps, weights,
                     in_part: np.ndarray | None = None, inside_weight: float | None = None,
                     outside_weight: float | None = None, **local_args):
        """The ``local`` solver: (z (Z,), losses, timing, the face at z (V, 3) mm); the base at
        the result joins the cache, so the next edit of the result starts without a full pass.

        in_part (V,) bool: the edited parts' vertices. Given, the L1 term is weighted
        ``inside_weight`` on them and ``outside_weight`` off them (the part-weighted eq. 2.7 the
        solver minimizes, and ``losses`` are of; module docstring); None: eq. 2.7 itself."""
        dec = self.decoder
        t0 = time.perf_counter()
        plan = self.plan(free)
        base = self.base(z0)
        t_base = time.perf_counter() - t0
        face0_t = base.face if face0 is None else torch.as_tensor(np.asarray(face0), dtype=torch.float32)
        problem = _Problem(dec, handle_idx, targets, face0_t, w_reg, regularize, weights)
        reg_w = problem.reg_w
        if in_part is not None:
            inside = INSIDE_WEIGHT if inside_weight is None else inside_weight
            outside = OUTSIDE_WEIGHT if outside_weight is None else outside_weight
            scale = torch.where(torch.as_tensor(in_part), float(inside), float(outside))
            reg_w = reg_w * scale.unsqueeze(1)
        local = LocalProblem(dec, plan, base.face, face0_t, problem.hv, problem.tgt, problem.hw,
                             reg_w, problem.regularize)
        key = free.tobytes()
        jac0 = base.jacobians.get(key)
        exact = jac0 is not None
        if jac0 is None:
            jac0 = base.carried.get(key)  # an earlier face's, along a chain of edits: a first guess
        dp, losses, timing, da, dy, deltas, jac0 = solve_local(dec, plan, base, local, iterations, eps,
                                                              jac0=jac0, jac0_exact=exact, **local_args)
        if jac0 is not None:
            base.jacobians[key] = jac0  # at z0 whatever the handles: a drag that goes on reuses it
        free_t = torch.as_tensor(free)
        z = z0.clone()
        z[free_t] += dp
        face = base.face.clone()
        face[plan.support] += dy * dec.std
        self._remember(z.numpy().tobytes(), base.moved(plan, da, deltas, dp, free_t, face))
        timing = {**timing, "base_s": t_base}
        return z, losses, timing, face

    def _adam(self, z0, free, problem, iterations, lr, betas=(0.9, 0.999), adam_eps=1e-8):
        dec = self.decoder
        ws = dec.primal_buffers()
        grad_out = dec.grad_output_buffer()
        w, w_t, _ = self._free_maps(free)
        p0 = z0[torch.as_tensor(free)].clone()
        h0 = dec.fc(z0)  # the fixed part of the FC, once per edit
        p = p0.clone()
        m, v, dz, grad = (torch.zeros_like(p) for _ in range(4))
        b1, b2 = betas
        losses = []
        t_fwd = t_bwd = t_step = 0.0
        clock = time.perf_counter
        for step in range(1, iterations + 1):
            t0 = clock()
            torch.sub(p, p0, out=dz)
            y = dec.forward(h0, w_t, dz)
            losses.append(problem.loss_and_grad(y, ws.r, ws.g, grad_out))
            t1 = clock()
            torch.mv(w_t, dec.backward(), out=grad)
            t2 = clock()
            # torch.optim.Adam's single-tensor update, in place on the n_free numbers
            m.lerp_(grad, 1 - b1)
            v.mul_(b2).addcmul_(grad, grad, value=1 - b2)
            denom = (v.sqrt() / math.sqrt(1 - b2 ** step)).add_(adam_eps)
            p.addcdiv_(m, denom, value=-lr / (1 - b1 ** step))
            t3 = clock()
            t_fwd += t1 - t0
            t_bwd += t2 - t1
            t_step += t3 - t2
        return p, [float(x) for x in losses], {"forward_s": t_fwd, "backward_s": t_bwd, "step_s": t_step}

    def _lm(self, z0, free, problem, iterations, eps, inner=6, tol=1e-5):
        """Levenberg-Marquardt on the Charbonnier-smoothed eq. 2.7 (see the module docstring).

        Rows are the V * 3 coordinates; a handle's rows hold F_h - t_h, the others F - face0.
        A step is kept only if the exact loss falls; the damping adapts as usual.
        """
        dec = self.decoder
        w, _, tangents = self._free_maps(free)
        p0 = z0[torch.as_tensor(free)].clone()
        n = p0.shape[0]
        h0 = dec.fc(z0)
        std, n_h = dec.std, problem.n_h
        rows_h = (problem.hv[:, None] * 3 + torch.arange(3)).reshape(-1)
        shift = torch.zeros(dec.n_verts * 3)
        shift[rows_h] = problem.hoff.reshape(-1)
        reg = problem.reg_w.reshape(-1)
        eye = np.eye(n)
        wj = torch.empty(n, dec.n_verts * 3)
        clock = time.perf_counter
        t_fwd = t_step = 0.0

        def linearize(p):
            """Residuals R (V * 3,) mm and their Jacobian, transposed (n, V * 3), mm per unit
            of z, at p."""
            out = dec.jacobian(torch.addmv(h0, w, p - p0), tangents)  # (V, 1 + n, 3)
            res = problem.residual(out[:, 0]).view(-1).add_(shift)
            jac_t = out[:, 1:].permute(1, 0, 2).reshape(n, -1).mul_(std)
            return res, jac_t

        def exact(res):
            val = torch.dot(res[rows_h].view(n_h, 3).norm(dim=1), problem.hw)
            if problem.regularize:
                val = val + torch.dot(res.abs(), reg)
            return float(val)

        def sub_problem(res, jac_t, mu):
            return irls_step(res, jac_t, mu, reg=reg, rows_h=rows_h, hw=problem.hw, regularize=problem.regularize,
                             eps=eps, inner=inner, wj=wj, eye=eye)

        p = p0.clone()
        t0 = clock()
        res, jac = linearize(p)
        t_fwd += clock() - t0
        cur = exact(res)
        losses = [cur]
        mu, rejected = 1e-3, 0
        for _ in range(iterations):
            t0 = clock()
            d = sub_problem(res, jac, mu)
            t1 = clock()
            res_new, jac_new = linearize(p + d)
            t_fwd += clock() - t1
            t_step += t1 - t0
            new = exact(res_new)
            if new < cur:
                gain = cur - new
                p, res, jac, cur = p + d, res_new, jac_new, new
                losses.append(cur)
                mu, rejected = max(mu / 3.0, 1e-7), 0
                if gain < tol * cur:
                    break
            else:
                mu, rejected = mu * 10.0, rejected + 1
                if rejected >= 2:
                    break
        return p, losses, {"forward_s": t_fwd, "backward_s": 0.0, "step_s": t_step}

    # ---- the whole edit, like facegen.shape.edit.edit ------------------------------------------
    def edit(self, template: Template, z: np.ndarray, handles, options: EditOptions = EditOptions(),
             pins=None, **solver_args) -> EditResult:
        """``facegen.shape.edit.edit`` with the fast solvers (options.solver "adam", "lm" or
        "local"). pins: vertices held where they are (``facegen.shape.edit.edit``)."""
        start = time.perf_counter()
        z0 = np.asarray(z, dtype=np.float32).reshape(-1)
        solver = options.solver if options.solver in SOLVERS else "adam"
        t_base = time.perf_counter()
        with torch.no_grad():
            face0_t = self.base(z0).face if solver == "local" else self.decoder.decode(torch.as_tensor(z0))
        t_base = time.perf_counter() - t_base
        face0 = face0_t.numpy()
        vertices, targets = resolve_handles(template, handles, face0.astype(np.float64))
        parts = edited_parts(template, vertices)
        free = free_mask(self.model, template, parts, options.scope)
        all_idx, all_targets, weights = handle_weights(vertices, targets, pins, face0)
        face = None
        if options.iterations == 0:
            z_new, losses = z0.copy(), []
        elif solver == "local":
            with torch.no_grad():
                z_t, losses, self.last_timing, face_t = self._solve_local(
                    torch.as_tensor(z0), _as_mask(free, self.decoder.latent_size), all_idx, all_targets, None,
                    options.w_reg, options.regularize, int(solver_args.pop("lm_iterations", 10)),
                    float(solver_args.pop("eps", 0.05)), weights,
                    in_part=np.isin(template.part_ids, [template.parts.names.index(p) for p in parts]), **solver_args)
            z_new, face = z_t.numpy(), face_t.numpy()
            self.last_timing["base_s"] = t_base  # the face's activations: a full pass, or the cache
        else:
            z_new, losses, _ = self.solve(z0, free, all_idx, all_targets, face0_t, w_reg=options.w_reg,
                                          regularize=options.regularize, iterations=options.iterations,
                                          lr=options.lr, solver=solver, weights=weights, **solver_args)
        if face is None:
            with torch.no_grad():
                face = self.decoder.decode(torch.as_tensor(z_new)).numpy()
        steps = options.iterations if solver == "adam" else max(len(losses) - 1, 0)  # LM: steps taken
        return edit_result(template, z_new, face0, face, parts, vertices, targets, steps,
                           time.perf_counter() - start, losses, pins=all_idx[len(vertices):])
