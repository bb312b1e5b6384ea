"""Fast vertex-drag editing (thesis eq. 2.7) on a frozen decoder.

``facegen.edit.edit`` is the exact, straightforward reference: PyTorch autograd through the
whole ``MeshDecoder`` for every Adam step. Here the decoder's weights are frozen and only a few
latent dimensions move, which allows (see ``../shared/PERF.md``):

- the FC layer as an affine map of the free dimensions: ``fc(z) = fc(z0) + W_free (z_f - z0_f)``,
  ``fc(z0)`` computed once per edit;
- channel mixing before up-sampling (``T_k(L) U X W_k = T_k(L) U (X W_k)``), so up-sampling and
  mixing run on the coarser level, then Clenshaw's recurrence on C_out channels;
- a hand-written backward without autograd: for the symmetric scaled Laplacian, the gradient
  with respect to the mixed Chebyshev coefficients is ``T_k(L) dy`` (a three-term recurrence on
  C_out channels); the transposes of the up-sampling matrices are built once; the ELU
  derivative comes from the saved outputs (``exp(x) = elu(x) + 1`` where ``x <= 0``);
- an in-place Adam on the few free numbers, the same update as ``torch.optim.Adam``.

``solver="adam"`` is the thesis's method and reproduces the reference's result (float32
round-off). ``solver="lm"`` is an option beside it: Levenberg-Marquardt / Gauss-Newton on a
smoothed eq. 2.7 (Charbonnier ``sqrt(r^2 + eps^2)`` for both the handle distances and the L1
term), using the exact Jacobian of the free dimensions from one batched forward of
``1 + n_free`` (primal and forward-mode tangents); each linearized sub-problem is solved by
iteratively reweighted least squares in the n_free-dimensional space. Its losses are reported
on the exact (unsmoothed) eq. 2.7 so the two solvers can be compared.

All sparse matrices are the model's own CSR buffers (int32 indices); nothing here modifies the
model.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
from torch.nn import functional as F

from .edit import EditOptions, EditResult, edited_parts, resolve_handles
from .errors import BadInputError

SOLVERS = ("adam", "lm")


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

    def __init__(self, dec: "FrozenDecoder"):
        n_c, c0 = dec.coarse
        self.a0 = torch.empty(n_c * c0)  # FC pre-activation, then (in place) its ELU
        self.pre, self.mix, self.c, self.stack, self.t, self.up_t, self.dtmp = [], [], [], [], [], [], []
        for layer in dec.layers:
            width = layer.K * layer.c_out
            self.pre.append(torch.empty(layer.n_in, width) if layer.up is not None else None)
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
    """Preallocated activations of the batched pass with B = 1 + n slots (primal, tangents)."""

    def __init__(self, dec: "FrozenDecoder", batch: int):
        n_c, c0 = dec.coarse
        self.batch = batch
        self.x0 = torch.empty(n_c, batch, c0)
        self.pre, self.mix, self.c, self.rot, self.y, self.dtmp = [], [], [], [], [], []
        for layer in dec.layers:
            width = layer.K * layer.c_out
            self.pre.append(torch.empty(layer.n_in * batch, width) if layer.up is not None else None)
            mix = torch.empty(layer.n, batch * width)
            self.mix.append(mix)
            self.c.append([mix.view(layer.n, batch, layer.K, layer.c_out)[:, :, k] for k in range(layer.K)])
            self.rot.append([torch.empty(layer.n, batch, layer.c_out) for _ in range(3)])
            self.y.append(torch.empty(layer.n, batch, layer.c_out))
            self.dtmp.append(torch.empty(layer.n_in, layer.c_in))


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
        self.fc_weight = dec.fc.weight.detach()  # (n_coarse * C_0, Z)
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
    def forward(self, h0: torch.Tensor, w: torch.Tensor, dz: torch.Tensor) -> torch.Tensor:
        """Output (V, 3) normalized for the FC pre-activation h0 + w @ dz (w: the free columns).

        The result is a view into the buffers; ``backward`` uses what this pass left there.
        """
        ws = self.primal_buffers()
        e = torch.addmv(h0, w, dz, out=ws.a0)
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
                torch.mm(layer.up, ws.pre[i], out=ws.mix[i])
            c = ws.c[i]
            # Clenshaw in place: b_k = c_k + 2 L b_{k+1} - b_{k+2}; y = c_0 + L b_1 - b_2
            for k in range(layer.K - 2, -1, -1):
                if k + 2 < layer.K:
                    c[k].sub_(c[k + 2])
                c[k].addmm_(layer.lap, c[k + 1], alpha=2.0 if k else 1.0)
            y = c[0]
            if layer.bias is not None:
                y.add_(layer.bias)
            if i < last:
                F.elu_(y)
                e = y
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
                torch.mm(layer.lap, t[0], out=t[1])
            for k in range(2, layer.K):
                torch.addmm(t[k - 2], layer.lap, t[k - 1], beta=-1.0, alpha=2.0, out=t[k])
            src = ws.stack[i]
            if layer.up_t is not None:
                torch.mm(layer.up_t, src, out=ws.up_t[i])
                src = ws.up_t[i]
            target = ws.de0 if i == 0 else ws.t[i - 1][0]
            torch.mm(src, layer.wcat_t, out=target)
            # ELU'(x) = 1 where x > 0, exp(x) = elu(x) + 1 elsewhere: from the saved output e.
            e = ws.a0.view(self.coarse) if i == 0 else ws.c[i - 1][0]
            torch.clamp(e, max=0.0, out=ws.dtmp[i])
            target.addcmul_(target, ws.dtmp[i])
        return ws.de0.view(-1)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z (Z,) -> verts (V, 3) mm, a new tensor; equals ``model.decode(z[None])[0]`` up to
        round-off."""
        y = self.forward(self.fc(z), self.fc_weight[:, :0], z[:0])
        return torch.add(self.mean_face, y, alpha=self.std)

    # ---- the batched pass: output and Jacobian --------------------------------------------
    def jacobian(self, a0: torch.Tensor, tangents: torch.Tensor) -> torch.Tensor:
        """FC pre-activation a0 (n_coarse * C_0,) and n tangents of it (n_coarse, n, C_0) ->
        (V, 1 + n, 3) normalized: slot 0 the output, slots 1.. its directional derivatives,
        in one batched pass (forward mode). The result is a view into the buffers."""
        batch = 1 + tangents.shape[1]
        if batch not in self._tangent:
            self._tangent[batch] = _TangentBuffers(self, batch)
        ws = self._tangent[batch]
        x = ws.x0
        x[:, 0].copy_(a0.view(self.coarse))
        x[:, 1:].copy_(tangents)
        for i, layer in enumerate(self.layers):
            prim = x[:, 0]
            F.elu_(prim)
            dt = torch.clamp(prim, max=0.0, out=ws.dtmp[i])
            x[:, 1:].addcmul_(x[:, 1:], dt.unsqueeze(1))  # tangents times ELU' = elu(x).clamp(max=0) + 1
            width = layer.K * layer.c_out
            flat = x.view(-1, layer.c_in)
            if layer.up is None:
                torch.mm(flat, layer.wcat, out=ws.mix[i].view(-1, width))
            else:
                torch.mm(flat, layer.wcat, out=ws.pre[i])
                torch.mm(layer.up, ws.pre[i].view(layer.n_in, batch * width), out=ws.mix[i])
            # Clenshaw; c_k are strided (V, B, C) views, so b_k rotates through three buffers
            c, rot, y = ws.c[i], ws.rot[i], ws.y[i]
            n, bc = layer.n, batch * layer.c_out
            if layer.K == 1:
                y.copy_(c[0])
            else:
                b1, b2 = rot[0].copy_(c[layer.K - 1]), None
                for s, k in enumerate(range(layer.K - 2, -1, -1), start=1):
                    out = y if k == 0 else rot[s % 3]
                    if b2 is None:
                        out.copy_(c[k])
                    else:
                        torch.sub(c[k], b2, out=out)
                    out.view(n, bc).addmm_(layer.lap, b1.view(n, bc), alpha=2.0 if k else 1.0)
                    b1, b2 = out, b1
            if layer.bias is not None:
                y[:, 0].add_(layer.bias)  # the bias moves the primal only
            x = y
        return x


class FastEditor:
    """Eq. 2.7 edits on a frozen ShapeVAE; per-free-mask tensors are built once and cached.

    Build once per model (its weights must not change afterwards); ``solve`` takes any free
    mask (a part's sub-latent, several, or all of z for the global ablation).
    """

    def __init__(self, model):
        self.model = model
        self.decoder = FrozenDecoder(model)
        self._free_cache: dict[bytes, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        self.last_timing: dict = {}  # the latest solve's timing (``edit`` does not return it)

    def _free_maps(self, free: np.ndarray):
        """(W_f (n_coarse * C_0, n) for addmv, its transpose (n, n_coarse * C_0), the tangents
        (n_coarse, n, C_0)) for the free mask, cached."""
        key = free.tobytes()
        if key not in self._free_cache:
            d = self.decoder
            w = d.fc_weight[:, torch.as_tensor(free)].contiguous()
            w_t = w.t().contiguous()
            tan = w_t.view(-1, d.coarse[0], d.coarse[1]).permute(1, 0, 2).contiguous()
            self._free_cache[key] = (w, w_t, tan)
        return self._free_cache[key]

    # ---- the loss of eq. 2.7 -------------------------------------------------------------
    class _Problem:
        """Per-edit constants for the loss on the normalized output y (V, 3):
        F = mean_face + std * y (mm), r = F - face0."""

        def __init__(self, dec: FrozenDecoder, handle_idx, targets, face0, w_reg, regularize):
            self.std = dec.std
            self.face0 = torch.as_tensor(np.asarray(face0), dtype=torch.float32)
            self.offset = dec.mean_face - self.face0  # r = offset + std * y
            self.hv = torch.as_tensor(np.asarray(handle_idx, dtype=np.int64))
            tgt = torch.as_tensor(np.asarray(targets), dtype=torch.float32)
            self.hoff = self.face0[self.hv] - tgt  # F_h - t_h = r_h + hoff
            self.n_h = len(self.hv)
            n_other = dec.n_verts - self.n_h
            self.regularize = bool(regularize) and n_other > 0
            w = float(w_reg) / (3 * n_other) if self.regularize else 0.0
            others = torch.full((dec.n_verts, 3), w, dtype=torch.float32)
            others[self.hv] = 0.0
            self.reg_w = others  # per coordinate weight of |r| in the loss
            self.w_reg = float(w_reg)

        def value_and_grad(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            """y (V, 3) -> (loss 0-d, d loss / d y (V, 3))."""
            r = torch.add(self.offset, y, alpha=self.std)
            dh = r[self.hv].add_(self.hoff)
            dist = dh.norm(dim=1)
            loss = dist.mean()
            if self.regularize:
                loss = loss + torch.dot(r.abs().view(-1), self.reg_w.view(-1))
                grad = r.sign_().mul_(self.reg_w)  # |x|' = sign(x), 0 at 0 like autograd's abs
            else:
                grad = torch.zeros_like(r)
            # d||d||/dd = d / ||d|| (0 at 0, like autograd's norm)
            grad[self.hv] = dh / torch.where(dist > 0, dist, torch.ones_like(dist)).mul_(self.n_h).unsqueeze(1)
            return loss, grad.mul_(self.std)

        def value(self, y: torch.Tensor) -> float:
            r = torch.add(self.offset, y, alpha=self.std)
            loss = (r[self.hv] + self.hoff).norm(dim=1).mean()
            if self.regularize:
                loss = loss + torch.dot(r.abs().view(-1), self.reg_w.view(-1))
            return float(loss)

    # ---- solvers -------------------------------------------------------------------------
    def solve(self, z0: np.ndarray, free: np.ndarray, handle_idx: np.ndarray, targets: np.ndarray,
              face0: np.ndarray, w_reg: float = 3.0, regularize: bool = True, iterations: int = 50,
              lr: float = 0.1, solver: str = "adam", lm_iterations: int = 6, eps: float = 0.05
              ) -> tuple[np.ndarray, list[float], dict]:
        """Minimize eq. 2.7 over the free dimensions of z, starting at z0.

        z0 (Z,); free (Z,) bool; handle_idx (H,) vertex indices; targets (H, 3) mm; face0 (V, 3)
        mm, the face before the edit (the regularizer's reference). ``solver="adam"``: the
        thesis's ``iterations`` Adam steps at ``lr`` (torch.optim.Adam's defaults otherwise),
        as ``facegen.edit.edit``. ``solver="lm"``: ``lm_iterations`` Levenberg-Marquardt steps on
        eq. 2.7 smoothed with ``eps`` mm (see the module docstring).

        Returns (z (Z,) float32, losses, timing {forward_s, backward_s, step_s}). losses: the
        exact eq. 2.7 loss at every iterate, before its step: ``iterations`` values for "adam"
        (as the reference), ``lm_iterations + 1`` for "lm" (the last at the returned z). The
        Jacobian passes of "lm" count as forward, its sub-problem solves as step.
        """
        if solver not in SOLVERS:
            raise BadInputError(f"'{solver}', expected one of {', '.join(SOLVERS)}", key="solver")
        dec = self.decoder
        free = _as_mask(free, dec.latent_size)
        z0_t = torch.as_tensor(np.asarray(z0, dtype=np.float32)).reshape(-1)
        if z0_t.shape[0] != dec.latent_size:
            raise BadInputError(f"expected a latent of size {dec.latent_size}", key="z")
        problem = self._Problem(dec, handle_idx, targets, face0, w_reg, regularize)
        with torch.no_grad():
            if solver == "adam":
                p, losses, timing = self._adam(z0_t, free, problem, int(iterations), float(lr))
            else:
                p, losses, timing = self._lm(z0_t, free, problem, int(lm_iterations), float(eps))
        z = z0_t.clone()
        z[torch.as_tensor(free)] = p
        self.last_timing = timing
        return z.numpy(), losses, timing

    def _adam(self, z0, free, problem, iterations, lr, betas=(0.9, 0.999), adam_eps=1e-8):
        dec = self.decoder
        w, w_t, _ = self._free_maps(free)
        p0 = z0[torch.as_tensor(free)].clone()
        h0 = dec.fc(z0)  # the fixed part of the FC, once per edit
        p = p0.clone()
        m = torch.zeros_like(p)
        v = torch.zeros_like(p)
        b1, b2 = betas
        losses = []
        t_fwd = t_bwd = t_step = 0.0
        clock = time.perf_counter
        for step in range(1, iterations + 1):
            t0 = clock()
            a0 = torch.addmv(h0, w, p - p0)
            y, saved = dec.forward_from_fc(a0)
            loss, grad_y = problem.value_and_grad(y)
            t1 = clock()
            grad = torch.mv(w_t, dec.backward_to_fc(grad_y, saved))
            t2 = clock()
            # torch.optim.Adam's single-tensor update, in place on the n_free numbers
            m.lerp_(grad, 1 - b1)
            v.mul_(b2).addcmul_(grad, grad, value=1 - b2)
            denom = (v.sqrt() / math.sqrt(1 - b2 ** step)).add_(adam_eps)
            p.addcdiv_(m, denom, value=-lr / (1 - b1 ** step))
            losses.append(loss)
            t_step += clock() - t2
            t_fwd += t1 - t0
            t_bwd += t2 - t1
        losses = [float(x) for x in losses]
        return p, losses, {"forward_s": t_fwd, "backward_s": t_bwd, "step_s": t_step}

    def _lm(self, z0, free, problem, iterations, eps, inner=8):
        """Levenberg-Marquardt on the Charbonnier-smoothed eq. 2.7 (see the module docstring)."""
        dec = self.decoder
        w, _, tangents = self._free_maps(free)
        p0 = z0[torch.as_tensor(free)].clone()
        n = p0.shape[0]
        h0 = dec.fc(z0)
        std = dec.std
        hv, n_h = problem.hv, problem.n_h
        reg = problem.reg_w  # (V, 3) per-coordinate weights, 0 at handles
        eye = torch.eye(n, dtype=torch.float64)
        clock = time.perf_counter
        t_fwd = t_step = 0.0

        def smooth(y):
            """Smoothed loss and the two residual blocks at the normalized output y (V, 3)."""
            r = torch.add(problem.offset, y, alpha=std)
            dh = r[hv] + problem.hoff
            val = torch.sqrt((dh * dh).sum(1) + eps * eps).mean()
            if problem.regularize:
                val = val + torch.dot(torch.sqrt(r * r + eps * eps).view(-1), reg.view(-1))
            return float(val), r, dh

        def linearize(p):
            out = dec.jacobian_from_fc(torch.addmv(h0, w, p - p0), tangents)  # (V, 1 + n, 3)
            y = out[:, 0]
            jac = out[:, 1:].permute(0, 2, 1).mul(std)  # (V, 3, n) mm per unit of z
            return y.contiguous(), jac

        p = p0.clone()
        t0 = clock()
        y, jac = linearize(p)
        t_fwd += clock() - t0
        cur, r, dh = smooth(y)
        losses = [problem.value(y)]
        mu = 1e-3
        for _ in range(iterations):
            t0 = clock()
            jh = jac[hv]  # (H, 3, n)
            jo = jac.reshape(-1, n)
            ro = r.reshape(-1)
            sel = reg.reshape(-1) > 0
            jo, ro, wo = jo[sel].double(), ro[sel].double(), reg.reshape(-1)[sel].double()
            jh, dh64 = jh.double(), dh.double()
            # IRLS on the linearized smoothed loss: each pass majorizes sqrt(s^2 + eps^2) by a
            # quadratic at the current step d and solves the n x n normal equations.
            d = torch.zeros(n, dtype=torch.float64)
            for _ in range(inner):
                rh = dh64 + jh @ d  # (H, 3)
                ch = 1.0 / (n_h * torch.sqrt((rh * rh).sum(1) + eps * eps))  # (H,)
                jhf = jh.reshape(-1, n)
                chf = ch.repeat_interleave(3)
                A = jhf.t() @ (jhf * chf[:, None])
                b = jhf.t() @ (chf * dh64.reshape(-1))
                if problem.regularize:
                    rr = ro + jo @ d
                    co = wo / torch.sqrt(rr * rr + eps * eps)
                    A = A + jo.t() @ (jo * co[:, None])
                    b = b + jo.t() @ (co * ro)
                scale = float(torch.diagonal(A).mean())
                d = -torch.linalg.solve(A + mu * scale * eye, b)
            t_step += clock() - t0
            # accept the step if the true (smoothed) loss falls; otherwise damp more
            t0 = clock()
            y_new, jac_new = linearize(p + d.float())
            t_fwd += clock() - t0
            new, r_new, dh_new = smooth(y_new)
            if new <= cur:
                p = p + d.float()
                y, jac, cur, r, dh = y_new, jac_new, new, r_new, dh_new
                mu = max(mu / 3.0, 1e-7)
            else:
                mu *= 10.0
            losses.append(problem.value(y))
        return p, losses, {"forward_s": t_fwd, "backward_s": 0.0, "step_s": t_step}

    # ---- the whole edit, like facegen.edit.edit ------------------------------------------
    def edit(self, template, z: np.ndarray, handles, options: EditOptions = EditOptions(),
             solver: str = "adam", **solver_args) -> EditResult:
        """``facegen.edit.edit`` with the fast solver: same handles, options and result."""
        start = time.perf_counter()
        model = self.model
        z0 = np.asarray(z, dtype=np.float32).reshape(-1)
        with torch.no_grad():
            face0 = self.decoder.decode(torch.as_tensor(z0)).numpy()
        vertices, targets = resolve_handles(template, handles, face0.astype(np.float64))
        parts = edited_parts(template, vertices)
        if options.scope == "global":
            free = np.ones(z0.shape[0], bool)
        else:
            free = np.zeros(z0.shape[0], bool)
            for name in parts:
                free[model.config.part_slices()[template.parts.index(name)]] = True
        if options.iterations == 0:
            z_new, losses = z0.copy(), []
        else:
            z_new, losses, _ = self.solve(z0, free, vertices, targets, face0, w_reg=options.w_reg,
                                          regularize=options.regularize, iterations=options.iterations,
                                          lr=options.lr, solver=solver, **solver_args)
        with torch.no_grad():
            face = self.decoder.decode(torch.as_tensor(z_new)).numpy().astype(np.float64)
        seconds = time.perf_counter() - start
        moved = np.linalg.norm(face - face0, axis=1)
        inside = np.isin(template.part_ids, [template.parts.index(p) for p in parts])
        return EditResult(
            z=z_new, verts=face, parts=parts, vertices=vertices, targets=targets,
            delta_in=float(moved[inside].mean()),
            delta_out=float(moved[~inside].mean()) if (~inside).any() else 0.0,
            residual=float(np.linalg.norm(face[vertices] - targets, axis=1).mean()),
            iterations=options.iterations if solver == "adam" else len(losses), seconds=seconds, losses=losses,
        )
