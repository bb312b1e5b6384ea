"""Chebyshev graph convolution (Defferrard et al. 2016; thesis eqs. 2.1-2.2) and sparse pooling.

Layout: activations are (B, V, C) at the API. Inside, the sparse products run on (V, B * C)
matrices, so a layer transposes its input to (V, B, C) once and hands back a transposed view;
a chain of ``ChebConv`` / ``SparseOperator`` / pointwise layers therefore stays in the
(V, B, C) memory layout and only the very first and last transposes copy.

Speed (benchmarks/bench_chebconv.py): sparse matrices are CSR with int32 indices inside a custom
``autograd.Function`` whose backward multiplies by a transpose built once (the scaled
Laplacian is symmetric, so it is its own transpose); the filter runs the Clenshaw recurrence
after mixing channels, so its K - 1 sparse products run on C_out channels.

Sparse matrices are non-persistent buffers: ``.to(device)`` and ``.double()`` move them, but
``state_dict`` holds only the dense weights and biases (safetensors stores dense tensors only).
A model is rebuilt from its config and the cached mesh hierarchy, then loads its weights.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn


def to_torch_csr(matrix: sp.spmatrix | np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """A scipy sparse or dense (N, M) matrix -> torch sparse CSR (N, M), int32 indices."""
    csr = sp.csr_matrix(matrix)
    csr.sum_duplicates()
    csr.sort_indices()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*[Ss]parse CSR tensor support is in beta.*")
        return torch.sparse_csr_tensor(
            torch.from_numpy(csr.indptr.astype(np.int32)),
            torch.from_numpy(csr.indices.astype(np.int32)),
            torch.from_numpy(csr.data.astype(np.float64)).to(dtype),
            size=csr.shape,
            check_invariants=True,
        )


def csr_transpose(matrix: torch.Tensor) -> torch.Tensor:
    """The transpose of a torch CSR (N, M) as CSR (M, N), int32 indices, same dtype and device."""
    dense_free = sp.csr_matrix(
        (matrix.values().detach().cpu().double().numpy(), matrix.col_indices().cpu().numpy(),
         matrix.crow_indices().cpu().numpy()), shape=tuple(matrix.shape))
    return to_torch_csr(dense_free.T, matrix.dtype).to(matrix.device)


class _CSRMatmul(torch.autograd.Function):
    """(matrix (N, M) CSR, its transpose (M, N) CSR, x (M, F) dense) -> (N, F) = matrix @ x.

    Gradient flows to x only (d x = matrix^T @ d out); the matrices are constants.
    """

    @staticmethod
    def forward(ctx, matrix, matrix_t, x):
        ctx.matrix_t = matrix_t
        return matrix @ x

    @staticmethod
    def backward(ctx, grad_out):
        grad_x = ctx.matrix_t @ grad_out.contiguous() if ctx.needs_input_grad[2] else None
        return None, None, grad_x


def sparse_apply(matrix: torch.Tensor, x: torch.Tensor, matrix_t: torch.Tensor | None = None) -> torch.Tensor:
    """matrix (N, M) torch CSR, x (B, M, C) -> (B, N, C): ``matrix @ x[b]`` for every b.

    matrix_t: the (M, N) transpose for the backward pass. Pass it, built once (or ``matrix``
    itself when it is symmetric, like a scaled Laplacian); None builds it at every call,
    which is correct but slow. The result is a transposed view of an (N, B, C) tensor.
    """
    if x.dim() != 3 or x.shape[1] != matrix.shape[1]:
        raise ValueError(f"expected x of shape (B, {matrix.shape[1]}, C), got {tuple(x.shape)}")
    if x.dtype != matrix.dtype:
        raise TypeError(f"x is {x.dtype} but the sparse matrix is {matrix.dtype}; convert the module")
    if matrix_t is None:
        matrix_t = csr_transpose(matrix)
    batch, m, channels = x.shape
    flat = x.transpose(0, 1).reshape(m, batch * channels)
    out = _CSRMatmul.apply(matrix, matrix_t, flat)
    return out.view(matrix.shape[0], batch, channels).transpose(0, 1)


class SparseOperator(nn.Module):
    """A fixed sparse linear map between vertex sets, e.g. a pooling matrix D or U.

    matrix: (N, M) scipy sparse; forward: x (B, M, C) -> (B, N, C). Its transpose is built
    once here (or skipped with ``symmetric=True``). Both are non-persistent buffers.
    """

    def __init__(self, matrix: sp.spmatrix, *, symmetric: bool = False):
        super().__init__()
        self.symmetric = symmetric
        self.register_buffer("matrix", to_torch_csr(matrix), persistent=False)
        if not symmetric:
            self.register_buffer("matrix_t", to_torch_csr(sp.csr_matrix(matrix).T), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return sparse_apply(self.matrix, x, self.matrix if self.symmetric else self.matrix_t)

    def extra_repr(self) -> str:
        return f"shape={tuple(self.matrix.shape)}, nnz={self.matrix.values().numel()}, symmetric={self.symmetric}"


def cheb_conv(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, laplacian: torch.Tensor) -> torch.Tensor:
    """y = sum_k T_k(L~) x W_k + bias, the Chebyshev filter of thesis eq. 2.2.

    x (B, V, C_in); weight (K, C_in, C_out); bias (C_out,) or None; laplacian (V, V) torch CSR
    scaled Laplacian, symmetric (it serves as its own transpose in the backward pass).
    Returns (B, V, C_out), a transposed view of a (V, B, C_out) tensor.

    Channels are mixed first, c_k = x W_k, then Clenshaw's recurrence runs on C_out channels:
    b_k = c_k + 2 L~ b_{k+1} - b_{k+2} (b_K = b_{K+1} = 0), y = c_0 + L~ b_1 - b_2.
    """
    K, c_in, c_out = weight.shape
    if x.dim() != 3 or x.shape[1] != laplacian.shape[0] or x.shape[2] != c_in:
        raise ValueError(f"expected x of shape (B, {laplacian.shape[0]}, {c_in}), got {tuple(x.shape)}")
    if x.dtype != laplacian.dtype:
        raise TypeError(f"x is {x.dtype} but the Laplacian is {laplacian.dtype}; convert the module")
    batch, n = x.shape[0], x.shape[1]
    flat = x.transpose(0, 1).reshape(n * batch, c_in)
    mixed = (flat @ weight.permute(1, 0, 2).reshape(c_in, K * c_out)).view(n, batch, K, c_out)
    # split, not slicing: split's backward is one concatenation, slicing's zero-fills per slice.
    coeffs = [c.squeeze(2) for c in mixed.split(1, dim=2)]  # K views (V, B, C_out)

    def lap(b: torch.Tensor) -> torch.Tensor:
        return _CSRMatmul.apply(laplacian, laplacian, b.reshape(n, batch * c_out)).view(n, batch, c_out)

    b1 = b2 = None  # b_{k+1}, b_{k+2}
    for k in range(K - 1, 0, -1):
        b = coeffs[k] if b1 is None else torch.add(coeffs[k], lap(b1), alpha=2.0)
        if b2 is not None:
            b = b - b2
        b1, b2 = b, b1
    y = coeffs[0]
    if b1 is not None:
        y = y + lap(b1)
    if b2 is not None:
        y = y - b2
    if bias is not None:
        y = y + bias
    return y.transpose(0, 1)


class ChebConv(nn.Module):
    """Chebyshev convolution of order K on a fixed mesh graph.

    laplacian: (V, V) scaled Laplacian (scipy sparse, symmetric, spectrum in [-1, 1]), kept as
    a non-persistent float32 CSR buffer (``.to`` / ``.double()`` move it; ``state_dict``
    holds only ``weight`` (K, C_in, C_out) and ``bias`` (C_out,)). weight[k] multiplies T_k.

    forward: x (B, V, C_in) -> (B, V, C_out).

    Initialization: Glorot uniform with fan_in = K * C_in (the K terms add up, and each
    T_k(L~) has spectral norm <= 1), fan_out = C_out; bias zero.
    """

    def __init__(self, in_channels: int, out_channels: int, K: int, laplacian: sp.spmatrix, *, bias: bool = True):
        super().__init__()
        if K < 1:
            raise ValueError(f"K must be at least 1, got {K}")
        if laplacian.shape[0] != laplacian.shape[1]:
            raise ValueError(f"the Laplacian must be square, got {laplacian.shape}")
        self.in_channels, self.out_channels, self.K = in_channels, out_channels, K
        self.weight = nn.Parameter(torch.empty(K, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.register_buffer("laplacian", to_torch_csr(laplacian), persistent=False)
        self.reset_parameters()

    @property
    def n_verts(self) -> int:
        return self.laplacian.shape[0]

    def reset_parameters(self) -> None:
        bound = math.sqrt(6.0 / (self.K * self.in_channels + self.out_channels))
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return cheb_conv(x, self.weight, self.bias, self.laplacian)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, K={self.K}, n_verts={self.n_verts}, bias={self.bias is not None}"
