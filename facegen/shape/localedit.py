"""The decoder restricted to what a free sub-latent can change: supports, deltas, the `local` solver.

With a block first layer (blockfc.py) sub-latent p writes only the coarse rows of its block. A
Chebyshev convolution of order K moves a signal at most K - 1 rings (``T_k(L)`` for k <= K - 1
is a polynomial of degree K - 1 in L), ELU acts per vertex, and an up-sampling row is non-zero
only where it reads a moved vertex. So ``F(z0 + dz) - F(z0)`` with dz on the free dims is
exactly zero outside a *support*, built per level from the non-zero patterns alone:

    A_0 = the coarse rows the free columns of the FC touch
    layer i: B_i = rows of U_i reading A_i (B_0 = A_0);  O_i = B_i grown by K - 1 rings of L_i;
             A_{i+1} = O_i

Every pass here works on deltas against the base face's activations at z0 (pre-activations
and ELU outputs per layer, one full forward per base, kept by the editor and updated in place
along a chain of edits): a convolution is linear, so ``dy = conv_nobias(dx)`` with dx on A_i,
and the Clenshaw vectors stay inside O_i, so the Laplacian restricted to O_i x O_i gives the
exact result (the same sums, in another order: float round-off). The eq. 2.7 handle term and
L1 regularizer are then exact on the output support, zero outside. For a dense FC every
support is the whole mesh and the same code runs on full-size operators.

Each support is ordered by rings around B (B first, then ring 1, ...): Clenshaw's b_k, on B
grown by K - 1 - k rings, is a prefix of it, so each Laplacian product reads and writes only
the rows it can reach.

Solver ``local`` (``solve_local``): Levenberg-Marquardt on the Charbonnier-smoothed eq. 2.7 (as
``lm`` in fastedit.py). The Jacobian of the free dims comes from one restricted batched
forward-mode pass (1 + n_free slots) at z0, cached with the face (it does not depend on the
handles), then follows the iterates by Broyden's secant update and an adjoint update from one
restricted reverse pass (``restricted_vjp``) per accepted point; steps are kept only if the
exact loss falls, and the returned face is the exact restricted evaluation at the returned z.
Measured: docs/editing.md ("The optimizer", "Latency").
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch
from torch.nn import functional as F

from .chebconv import to_torch_csr


def _scipy(matrix: torch.Tensor) -> sp.csr_matrix:
    return sp.csr_matrix((matrix.values().double().numpy(), matrix.col_indices().numpy(),
                          matrix.crow_indices().numpy()), shape=tuple(matrix.shape))


def _grow(pattern: sp.csr_matrix, mask: np.ndarray, rings: int) -> np.ndarray:
    """mask (n,) bool grown by ``rings`` steps of the non-zero pattern (symmetric)."""
    m = mask.astype(np.float64)
    for _ in range(rings):
        m = np.minimum(m + pattern @ m, 1.0)
    return m > 0


@dataclass
class _LocalLayer:
    a: torch.Tensor  # (|A|,) input support, indices into the layer's input level, in order
    o: torch.Tensor  # (|O|,) output support: B first, then ring 1 around it, ring 2, ...
    rings: list[int]  # s_0 = |B| <= s_1 <= ... <= s_{K-1} = |O|: B and its rings, as prefixes of o
    up: torch.Tensor | None  # U[B][:, A] CSR, or None (first layer: B = A)
    laps: list[torch.Tensor]  # laps[j] = L[o[:s_{j+1}]][:, o[:s_j]] CSR, j = 0 .. K - 2
    laps_t: list[torch.Tensor]  # their transposes, L[o[:s_j]][:, o[:s_{j+1}]] (L is symmetric)
    up_t: torch.Tensor | None  # U[B][:, A] transposed


class LocalPlan:
    """Supports and restricted operators of one free mask (built once per mask and model).

    fc_rows (|A_0| * C_0,): the FC output rows that move; w (|A_0| * C_0, n): their free
    columns; tangents (|A_0|, n, C_0) the same for the batched pass. ``support`` gives the
    output support (vertex ids); ``sizes`` the support per step, for reports.

    Each output support is ordered by rings around B: Clenshaw's b_k, supported on B grown by
    K - 1 - k rings, is then a prefix of it, and each Laplacian product reads and writes only
    the rows it can reach.
    """

    def __init__(self, dec, free: np.ndarray):
        n_c, c0 = dec.coarse
        free_t = torch.as_tensor(free)
        wf = dec.fc_weight[:, free_t]
        coarse = (wf != 0).any(1).view(n_c, c0).any(1).numpy()
        a = np.nonzero(coarse)[0]
        self.n_free = int(free.sum())
        self.fc_rows = torch.as_tensor((a[:, None] * c0 + np.arange(c0)).reshape(-1))
        self.w = wf[self.fc_rows].contiguous()
        self.tangents = self.w.t().contiguous().view(self.n_free, len(a), c0).permute(1, 0, 2).contiguous()
        self.a0 = torch.as_tensor(a)
        self.layers: list[_LocalLayer] = []
        self.sizes = {"coarse_fc": int(len(a))}
        for i, layer in enumerate(dec.layers):
            up = None
            if layer.up is not None:
                u = _scipy(layer.up)[:, a].tocsr()
                b = np.nonzero(np.diff(u.indptr) > 0)[0]
                up = u[b]
                self.sizes[f"up{i}"] = int(len(b))
            else:
                b = a
            lap = _scipy(layer.lap)
            pattern = (abs(lap) > 0).astype(np.float64)
            seen = np.zeros(layer.n, bool)
            seen[b] = True
            order, rings = [np.asarray(b)], [len(b)]
            for _ in range(layer.K - 1):
                grown = _grow(pattern, seen, 1)
                order.append(np.nonzero(grown & ~seen)[0])
                rings.append(rings[-1] + len(order[-1]))
                seen = grown
            o = np.concatenate(order)
            self.sizes[f"conv{i}"] = int(len(o))
            sub = lap[o][:, o].tocsr()
            laps = [to_torch_csr(sub[:rings[j + 1], :rings[j]]) for j in range(layer.K - 1)]
            laps_t = [to_torch_csr(sub[:rings[j], :rings[j + 1]]) for j in range(layer.K - 1)]
            self.layers.append(_LocalLayer(a=torch.as_tensor(a), o=torch.as_tensor(o), rings=rings,
                                           up=to_torch_csr(up) if up is not None else None, laps=laps,
                                           laps_t=laps_t, up_t=to_torch_csr(up.T) if up is not None else None))
            a = o
        self.support = self.layers[-1].o
        self.full = all(len(lay.o) == d.n for lay, d in zip(self.layers, dec.layers))
        self._buffers: dict[int, list] = {}

    def buffers(self, dec, batch: int) -> list:
        """Per layer: x (|A|, B, C_in) its input, mixed (|A|, B, K, C_out), up-sampled
        (|B|, B, K, C_out) or None, and Clenshaw's b_1 .. b_{K-1} (s_{K-1-k}, B * C_out)."""
        if batch not in self._buffers:
            out = []
            for lay, layer in zip(self.layers, dec.layers):
                bc = batch * layer.c_out
                x = torch.empty(len(lay.a), batch, layer.c_in)
                mixed = torch.empty(len(lay.a), batch, layer.K, layer.c_out)
                upped = torch.empty(lay.rings[0], batch, layer.K, layer.c_out) if lay.up is not None else None
                bs = [None] + [torch.empty(lay.rings[layer.K - 1 - k], bc) for k in range(1, layer.K)]
                out.append((x, mixed, upped, bs))
            self._buffers[batch] = out
        return self._buffers[batch]


class Base:
    """A face's full activations at its latent z: the FC pre-activation a (n_c, C_0), per layer
    the convolution's output y (n, C_out) before ELU and e = ELU(y) (None for the last), and the
    face (V, 3) mm. Updated along a chain of edits with the restricted deltas."""

    def __init__(self, dec, z: torch.Tensor):
        self.z = z.clone()
        self.jacobians: dict[bytes, torch.Tensor] = {}  # per free mask, (n, rows) at z (solve_local)
        # per free mask, one at an earlier face of the chain: a first guess (solve_local's jac0_exact)
        self.carried: dict[bytes, torch.Tensor] = {}
        self._on_support: dict[LocalPlan, tuple] = {}
        self._pending: tuple | None = None  # (parent, plan, da, per-layer deltas): see ``moved``
        h = dec.fc(z)
        self._a = h.view(dec.coarse).clone()
        keep: list = []
        dec.forward(h, dec.fc_weight[:, :0].t(), z[:0], keep=keep)  # the frozen decoder's fast pass
        self._y: list[torch.Tensor] = keep[0::2]
        self._e: list[torch.Tensor | None] = keep[1::2]
        self.face = (self._y[-1] * dec.std).add_(dec.mean_face)  # rounded as model.denormalize

    def on_support(self, plan: LocalPlan) -> tuple:
        """The activations a restricted pass reads, gathered once per plan: (a on A_0, ELU of
        it, per layer but the last y and e on its output support)."""
        got = self._on_support.get(plan)
        if got is None:
            a0 = self.a[plan.a0]
            ys = [y[lay.o] for lay, y in zip(plan.layers[:-1], self.y)]
            es = [e[lay.o] for lay, e in zip(plan.layers[:-1], self.e) if e is not None]
            got = self._on_support[plan] = (a0, F.elu(a0), ys, es)
        return got

    def moved(self, plan: LocalPlan, da: torch.Tensor, dys: list[torch.Tensor], dz_free: torch.Tensor,
              free: torch.Tensor, face: torch.Tensor) -> Base:
        """The base at z + dz: the deltas of one restricted pass added on the supports. The
        copies are made when the new base is first read (``_materialize``): a drag that edits
        the same face again never reads it."""
        new = object.__new__(Base)
        new.z = self.z.clone()
        new.z[free] += dz_free
        new.jacobians = {}
        new.carried = {**self.carried, **self.jacobians}  # the nearest face's, where there are two
        new._on_support = {}
        new.face = face
        new._pending = (self, plan, da, dys)
        return new

    def _materialize(self) -> None:
        parent, plan, da, dys = self._pending
        a = parent.a.clone()
        a[plan.a0] += da.view(len(plan.a0), -1)
        ys: list[torch.Tensor] = []
        es: list[torch.Tensor | None] = []
        for lay, y, e, dy in zip(plan.layers, parent.y, parent.e, dys):
            y = y.clone()
            y[lay.o] += dy
            ys.append(y)
            if e is None:
                es.append(None)
            else:
                e = e.clone()
                e[lay.o] = F.elu(y[lay.o])
                es.append(e)
        self._a, self._y, self._e, self._pending = a, ys, es, None

    @property
    def a(self) -> torch.Tensor:
        if self._pending is not None:
            self._materialize()
        return self._a

    @property
    def y(self) -> list[torch.Tensor]:
        if self._pending is not None:
            self._materialize()
        return self._y

    @property
    def e(self) -> list[torch.Tensor | None]:
        if self._pending is not None:
            self._materialize()
        return self._e


def restricted_pass(dec, plan: LocalPlan, base: Base, da: torch.Tensor, tangents: torch.Tensor | None = None,
                    keep: list | None = None) -> torch.Tensor:
    """Deltas of the decoder output on the support for the FC pre-activation change ``da``
    (|A_0| * C_0,) at the base, with forward-mode tangents (|A_0|, n, C_0) of it if given.

    Returns (|support|, 1 + n, 3) normalized: slot 0 the output change, slots 1.. its
    directional derivatives (a new tensor). ``keep``: a list that receives each layer's
    output delta (copies), for ``Base.moved``.
    """
    batch = 1 + (tangents.shape[1] if tangents is not None else 0)
    bufs = plan.buffers(dec, batch)
    x = bufs[0][0]
    a0, e_a0, ys0, es0 = base.on_support(plan)
    a = a0.add(da.view(len(plan.a0), -1))
    e = F.elu(a)
    torch.sub(e, e_a0, out=x[:, 0])
    if tangents is not None:
        torch.mul(tangents, e.clamp(max=0.0).add_(1.0).unsqueeze(1), out=x[:, 1:])  # ELU'(a) = elu(a) + 1 below 0
    last = len(plan.layers) - 1
    for i, (lay, layer) in enumerate(zip(plan.layers, dec.layers)):
        _, mixed, upped, bs = bufs[i]
        K, c_out, s = layer.K, layer.c_out, lay.rings
        # channel mixing first, in one product, then up-sampling on K * C_out channels
        torch.mm(x.view(-1, layer.c_in), layer.wcat, out=mixed.view(-1, K * c_out))
        if lay.up is not None:
            upped.view(s[0], -1).addmm_(lay.up, mixed.view(len(lay.a), -1), beta=0.0)
            cm = upped
        else:
            cm = mixed
        # Clenshaw on ring prefixes: b_k = c_k + 2 L b_{k+1} - b_{k+2}; y = c_0 + L b_1 - b_2
        if i < last:
            y = bufs[i + 1][0].view(s[K - 1], batch * c_out)
        else:
            y = torch.empty(s[K - 1], batch * c_out)
        if K == 1:
            y.view(s[0], batch, c_out).copy_(cm[:, :, 0])
        else:
            bs[K - 1].view(s[0], batch, c_out).copy_(cm[:, :, K - 1])
            for k in range(K - 2, -1, -1):
                j = K - 2 - k  # L_j: rows s_{j+1}, columns s_j
                out = y if k == 0 else bs[k]
                out.addmm_(lay.laps[j], bs[k + 1], beta=0.0, alpha=1.0 if k == 0 else 2.0)
                out[:s[0]].view(s[0], batch, c_out).add_(cm[:, :, k])
                if k + 2 <= K - 1:
                    out[:s[j - 1]].sub_(bs[k + 2])
        dy = y.view(s[K - 1], batch, c_out)
        if keep is not None:
            keep.append(dy[:, 0].clone())
        if i < last:
            e = F.elu(ys0[i].add(dy[:, 0]))
            if tangents is not None:
                dy[:, 1:].mul_(e.clamp(max=0.0).add_(1.0).unsqueeze(1))
            torch.sub(e, es0[i], out=dy[:, 0])
            x = dy
        else:
            return dy
    raise AssertionError("unreachable")


def restricted_vjp(dec, plan: LocalPlan, base: Base, da: torch.Tensor, keep: list, grad: torch.Tensor) -> torch.Tensor:
    """The gradient w.r.t. the free dims (n,) of <grad, output delta>: grad (|support|, 3)
    normalized, at the point of a ``restricted_pass`` that gave ``da`` and ``keep``. The
    transpose of that pass's linearization: Chebyshev terms by the three-term recurrence on
    the transposed ring-prefix Laplacians (T_k(L) is symmetric), the up-sampling transposed,
    ELU's derivative from the pass's pre-activations."""
    g = grad
    a0, _, ys0, _ = base.on_support(plan)
    for i in range(len(plan.layers) - 1, -1, -1):
        lay, layer = plan.layers[i], dec.layers[i]
        K, s = layer.K, lay.rings
        # d/dc_k = T_k(L) g on B: t_k lives on the rows within K - 1 - k rings of B
        gc = torch.empty(K, s[0], layer.c_out)  # k-major: each T_k g is one contiguous copy
        t_prev, t_cur = None, g
        gc[0] = g[:s[0]]
        for k in range(1, K):
            j = K - 1 - k  # rows s_j, columns s_{j+1}
            nxt = torch.mm(lay.laps_t[j], t_cur[:s[j + 1]]) if t_prev is None else \
                torch.addmm(t_prev[:s[j]], lay.laps_t[j], t_cur[:s[j + 1]], beta=-1.0, alpha=2.0)
            gc[k] = nxt[:s[0]]
            t_prev, t_cur = t_cur, nxt
        gm = gc.permute(1, 0, 2).reshape(s[0], -1)  # (|B|, K * C_out), as wcat's columns
        if lay.up_t is not None:
            gm = torch.mm(lay.up_t, gm)
        gx = gm @ layer.wcat_t  # (|A|, C_in)
        # through the ELU before this layer: at its input's pre-activation
        pre = a0 + da.view(len(plan.a0), -1) if i == 0 else ys0[i - 1] + keep[i - 1]
        g = gx * F.elu(pre).clamp(max=0.0).add_(1.0)
    return torch.mv(plan.w.t(), g.reshape(-1))


class LocalProblem:
    """Eq. 2.7 on the output support: rows are the support's V_s * 3 coordinates, holding
    F - face0 (mm) off the handles and F_h - t_h on them, F = base face + std * dy.

    hw (H,): each handle's weight in the handle term (1 / H: eq. 2.7's mean; pins have their
    own mean, see ``facegen.shape.edit.edit``); reg_w (V, 3): the L1 weights. Rows outside the
    support do not move: their part of the loss is a constant (zero when face0 is the base's face).
    """

    def __init__(self, dec, plan: LocalPlan, base_face: torch.Tensor, face0: torch.Tensor, hv: torch.Tensor,
                 targets: torch.Tensor, hw: torch.Tensor, reg_w: torch.Tensor, regularize: bool):
        support = plan.support
        pos = torch.full((dec.n_verts,), -1, dtype=torch.int64)
        pos[support] = torch.arange(len(support))
        hpos = pos[hv]
        inside = hpos >= 0
        d0 = base_face[hv] - targets
        self.const = float((d0[~inside].norm(dim=1) * hw[~inside]).sum())
        if face0 is base_face:  # the usual case: the face does not move off the support
            self.shift = torch.zeros(3 * len(support))
        else:
            r0 = base_face - face0
            if regularize:
                off = torch.ones(dec.n_verts, dtype=torch.bool)
                off[support] = False
                self.const += float((r0[off].abs() * reg_w[off]).sum())
            self.shift = r0[support].reshape(-1).clone()
        self.hw = hw[inside]
        self.n_h = int(inside.sum())
        self.rows_h = (hpos[inside][:, None] * 3 + torch.arange(3)).reshape(-1)
        self.shift[self.rows_h] = d0[inside].reshape(-1)
        self.reg = reg_w[support].reshape(-1).contiguous()
        self.regularize = regularize
        self.std = dec.std

    def residual(self, dy: torch.Tensor) -> torch.Tensor:
        """(V_s, 3) normalized output delta -> the rows (V_s * 3,), mm."""
        return torch.mul(dy.reshape(-1), self.std).add_(self.shift)

    def exact(self, res: torch.Tensor) -> float:
        """The exact (unsmoothed) eq. 2.7 loss at the rows ``res``."""
        val = (res[self.rows_h].view(self.n_h, 3).norm(dim=1) * self.hw).sum() + self.const
        if self.regularize:
            val = val + torch.dot(res.abs(), self.reg)
        return float(val)


def irls_step(res, jac_t, mu, *, reg, rows_h, hw, regularize, eps, inner, wj, eye) -> torch.Tensor:
    """One Levenberg-Marquardt step on the linearized smoothed eq. 2.7, by iteratively reweighted
    least squares: majorize each sqrt(s^2 + eps^2) by a quadratic at the current step d, solve
    the n x n normal equations (damped by mu), repeat ``inner`` times. res (R,) residuals, jac_t
    (n, R) their Jacobian transposed, reg (R,) the regularizer's weights, rows_h the handles'
    rows, hw their weights; wj (n, R) scratch; eye (n, n) float64. Shared by both LM solvers."""
    n, n_h = len(jac_t), len(hw)
    d = torch.zeros(n)
    for _ in range(inner):
        rd = torch.addmv(res, jac_t.t(), d)
        c = reg / torch.sqrt(rd * rd + eps * eps) if regularize else torch.zeros_like(rd)
        if n_h:
            hn = torch.sqrt(rd[rows_h].view(n_h, 3).pow(2).sum(1) + eps * eps)
            c[rows_h] = (hw / hn).repeat_interleave(3)
        torch.mul(jac_t, c, out=wj)
        a = (wj @ jac_t.t()).numpy().astype(np.float64)
        b = (wj @ res).numpy().astype(np.float64)
        scale = float(np.diagonal(a).mean())
        if not scale > 0:
            return torch.zeros(n)
        # n x n in float64; numpy's solve: torch's costs more in overhead than in arithmetic here
        d = torch.from_numpy(-np.linalg.solve(a + (mu * scale) * eye, b)).float()
    return d


def solve_local(dec, plan: LocalPlan, base: Base, problem: LocalProblem, iterations: int = 10,
                eps: float = 0.05, inner: int = 3, tol: float = 1e-4, prune: float = 1e-2,
                predicted_tol: float = 1e-2,
                refresh: tuple[int, ...] = (), jacobian_every: bool = False, jac0: torch.Tensor | None = None,
                jac0_exact: bool = True, max_exact: int = 1, adjoint: int = 1_000_000):
    """Levenberg-Marquardt on the Charbonnier-smoothed eq. 2.7 over the free dims (module
    docstring).

    The Jacobian comes from one batched forward-mode pass at z0 (or ``jac0`` (n, rows), the
    same from a cache: it does not depend on the handles), then follows the iterates by
    Broyden's rank-1 secant update (every trial step's exact residuals give the change along
    it) and, with ``adjoint``, by the adjoint update: at every accepted point one reverse pass
    (``restricted_vjp``) gives the exact gradient of the smoothed loss, and J is corrected
    (rank 1) so that its gradient there is exact. Where the steps stall (a step gains less
    than ``tol`` of the loss, 10 ``tol`` on an updated Jacobian, or two are rejected) on an
    updated Jacobian, it is recomputed exactly at the current point (at most
    ``max_exact`` times in all; the default 1 is the one at z0: the adjoint update keeps the
    gradient exact instead) and the steps go on; they end when they stall on an exact one.
    ``refresh``: steps after which it is recomputed anyway; ``jacobian_every``: exactly at
    every step (plain LM, as ``lm``). The linearized sub-problems (``inner`` IRLS rounds)
    skip the rows whose Jacobian is below ``prune`` times the largest (they can hardly move);
    every trial point is evaluated exactly on all rows (a B = 1 pass) and kept only if the
    exact loss falls.

    ``jac0_exact`` False: ``jac0`` is only near the Jacobian at z0 (one at an earlier face of a
    chain of edits, ``Base.carried``): the steps run on it as on the exact one (the secant and
    adjoint updates correct it where the steps go), and it is not returned for the cache.
    ``adjoint``: at most this many adjoint updates.

    Returns (dp (n,), losses, timing, da, dy, per-layer deltas of the returned point, the
    Jacobian at z0 for a cache, or None where there is none).
    """
    n = plan.n_free
    eye = np.eye(n)
    clock = time.perf_counter
    t_fwd = t_jac = t_step = 0.0

    def jacobian(dp):
        out = restricted_pass(dec, plan, base, torch.mv(plan.w, dp), plan.tangents)
        return problem.residual(out[:, 0]), out[:, 1:].permute(1, 0, 2).reshape(n, -1).mul_(problem.std)

    counts = {"passes": 0, "reverse_passes": 0, "solves": 0}

    def evaluate(dp):
        counts["passes"] += 1
        keep: list = []
        da = torch.mv(plan.w, dp)
        out = restricted_pass(dec, plan, base, da, None, keep=keep)
        return problem.residual(out[:, 0]), (da, out[:, 0], keep)

    t0 = clock()
    exact_at_z0 = jac0 is None or jac0_exact
    if jac0 is None:
        res, jac0 = jacobian(torch.zeros(n))
        t_jac += clock() - t0
    else:
        res = problem.shift.clone()  # at z0 the output does not move: the residuals are the offsets
    # the rows the sub-problems see (the handles always)
    norms = (jac0 * jac0).sum(0)  # squared: a strided norm(dim=0) is several times slower
    sel = norms > (prune * prune) * float(norms.max()) if len(norms) else norms > 0
    sel[problem.rows_h] = True
    idx = torch.nonzero(sel).reshape(-1)
    inv = torch.full((len(sel),), -1, dtype=torch.int64)
    inv[idx] = torch.arange(len(idx))
    rows_h = inv[problem.rows_h]
    reg = problem.reg[idx]
    jac = jac0[:, idx].contiguous()  # a copy: the Broyden updates leave jac0 as it is
    wj = torch.empty(n, len(idx))

    def sub_problem(res_s, jac_t, mu):
        counts["solves"] += 1
        return irls_step(res_s, jac_t, mu, reg=reg, rows_h=rows_h, hw=problem.hw, regularize=problem.regularize,
                         eps=eps, inner=inner, wj=wj, eye=eye)

    dp = torch.zeros(n)
    state = None
    cur = problem.exact(res)
    losses = [cur]
    mu, rejected = 1e-3, 0
    exact_here, n_exact = True, 1  # is the Jacobian exact at dp (a carried one counts); exact ones computed

    def stalled() -> bool:
        """On a stall: recompute the Jacobian where it was only updated (True: go on)."""
        nonlocal res, jac, exact_here, n_exact, t_jac, mu
        if exact_here or jacobian_every or n_exact >= max_exact:
            return False
        t0 = clock()
        res, full = jacobian(dp)
        jac = full[:, idx].contiguous()
        t_jac += clock() - t0
        exact_here, n_exact, mu = True, n_exact + 1, 1e-3
        return True

    def smoothed(res_s) -> torch.Tensor:
        """The smoothed loss on the sub-problem's rows (up to the constant of the others)."""
        val = torch.dot(reg, torch.sqrt(res_s * res_s + eps * eps)) if problem.regularize else torch.zeros(())
        if problem.n_h:
            val = val + torch.dot(problem.hw, torch.sqrt(res_s[rows_h].view(problem.n_h, 3).pow(2).sum(1) + eps * eps))
        return val

    def smoothed_grad(res_s):
        """d (smoothed loss) / d rows, on the sub-problem's rows."""
        w = reg * res_s / torch.sqrt(res_s * res_s + eps * eps) if problem.regularize else torch.zeros_like(res_s)
        if problem.n_h:
            rh = res_s[rows_h].view(problem.n_h, 3)
            w[rows_h] = (rh * (problem.hw / torch.sqrt(rh.pow(2).sum(1) + eps * eps)).unsqueeze(1)).reshape(-1)
        return w

    grad_rows = torch.zeros(rows_total := len(sel))
    n_adjoint = 0
    t_vjp = 0.0

    def adjoint_update(res_new, st):
        """J += (g - J w) w^T / |w|^2 with g the exact gradient: J's gradient is then exact here."""
        nonlocal t_vjp
        counts["reverse_passes"] += 1
        t0 = clock()
        w = smoothed_grad(res_new[idx])
        grad_rows.zero_()
        grad_rows[idx] = w * problem.std
        g = restricted_vjp(dec, plan, base, st[0], st[2], grad_rows.view(rows_total // 3, 3))
        ww = float(torch.dot(w, w))
        if ww > 0:
            jac.addr_(g - torch.mv(jac, w), w, alpha=1.0 / ww)
        t_vjp += clock() - t0

    last_gain = 0.0
    for step in range(iterations):
        t0 = clock()
        res_s = res[idx]
        d = sub_problem(res_s, jac, mu)
        t1 = clock()
        t_step += t1 - t0
        if predicted_tol > 0 and float(smoothed(res_s) - smoothed(torch.addmv(res_s, jac.t(), d))) < predicted_tol * cur:
            break  # the linearized loss gains too little: converged (no pass spent to learn it)
        if jacobian_every:
            res_new, full = jacobian(dp + d)
            jac_new = full[:, idx].contiguous()
            t_jac += clock() - t1
            st = None
        else:
            res_new, st = evaluate(dp + d)
            t2 = clock()
            t_fwd += t2 - t1
            # Broyden: J += (dres - J d) d^T / |d|^2, the secant condition along d
            dd = float(torch.dot(d, d))
            if dd > 0:
                miss = (res_new[idx] - res_s).sub_(torch.mv(jac.t(), d))
                jac.addr_(d, miss, alpha=1.0 / dd)
            t_step += clock() - t2
            jac_new = jac
        new = problem.exact(res_new)
        if new < cur:
            gain = cur - new
            dp, res, jac, cur, state = dp + d, res_new, jac_new, new, st
            losses.append(cur)
            mu, rejected = max(mu / 3.0, 1e-7), 0
            exact_here = jacobian_every
            # converged when the gains fall geometrically and what is left of the series,
            # gain r / (1 - r) with r this gain over the last, is below predicted_tol: no pass
            # spent to learn it (a slow decay goes on: its series has much left)
            r = gain / last_gain if last_gain > 0 else 1.0
            last_gain = gain
            if (gain < tol * cur or (r < 1.0 and gain * r / (1.0 - r) < predicted_tol * cur)) and not stalled():
                break
            if n_adjoint < adjoint and not jacobian_every and not exact_here:
                adjoint_update(res, st)
                n_adjoint += 1
        else:
            exact_here = exact_here and jacobian_every  # the update moved J away from the exact one
            mu, rejected = mu * 10.0, rejected + 1
            if rejected >= 2:
                if not stalled():
                    break
                rejected = 0
        if step + 1 in refresh and not jacobian_every:
            t0 = clock()
            res, full = jacobian(dp)
            jac = full[:, idx].contiguous()
            t_jac += clock() - t0
            exact_here, n_exact = True, n_exact + 1
    t0 = clock()
    if state is None:  # the exact evaluation at the returned point, keeping each layer's delta
        _, state = evaluate(dp)
    t_fwd += clock() - t0
    da, dy, keep = state
    # forward: B = 1 passes; jacobian: batched passes; backward: reverse passes; step: solves
    timing = {"forward_s": t_fwd, "jacobian_s": t_jac, "backward_s": t_vjp, "step_s": t_step,
              "rows": int(len(idx)), "rows_support": int(len(sel)), **counts}
    return dp, losses, timing, da, dy.clone(), keep, jac0 if exact_at_z0 else None
