"""ChebConv and sparse pooling against naive dense references, on small synthetic meshes."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from safetensors.torch import load_file, save_file

from facegen.meshops import build_hierarchy
from facegen.meshops.shapes import icosphere
from facegen.shape.chebconv import ChebConv, SparseOperator, cheb_conv, csr_transpose, sparse_apply, to_torch_csr


@pytest.fixture(scope="module")
def sphere_h():
    return build_hierarchy(*icosphere(3))  # 642 -> 321 -> 161 vertices


@pytest.fixture(scope="module")
def tiny_h():
    return build_hierarchy(*icosphere(1), factors=(2,))  # 42 -> 21 vertices


def naive_cheb(x, weight, bias, lap_dense):
    """sum_k T_k(L) x W_k + bias with T_0 = I, T_1 = L, T_k = 2 L T_{k-1} - T_{k-2} (dense)."""
    n = lap_dense.shape[0]
    polys = [torch.eye(n, dtype=lap_dense.dtype), lap_dense]
    while len(polys) < weight.shape[0]:
        polys.append(2 * lap_dense @ polys[-1] - polys[-2])
    out = sum(polys[k] @ x @ weight[k] for k in range(weight.shape[0]))
    return out + bias if bias is not None else out


def assert_close(actual, expected, atol, what):
    diff = (actual - expected).abs()
    worst = diff.max().item()
    where = np.unravel_index(int(diff.argmax()), tuple(diff.shape))
    assert worst <= atol, f"{what}: largest difference {worst:.3e} at {where}"


@pytest.mark.parametrize("K", [1, 2, 3, 6])
def test_chebconv_matches_dense_sum_forward_and_gradients(sphere_h, K):
    torch.manual_seed(0)
    conv = ChebConv(5, 4, K, sphere_h.levels[0].laplacian).double()
    with torch.no_grad():
        conv.bias.normal_()
    lap = conv.laplacian.to_dense()
    x = torch.randn(3, 642, 5, dtype=torch.float64, requires_grad=True)
    x_ref = x.detach().clone().requires_grad_(True)
    w_ref = conv.weight.detach().clone().requires_grad_(True)
    b_ref = conv.bias.detach().clone().requires_grad_(True)

    y = conv(x)
    y_ref = naive_cheb(x_ref, w_ref, b_ref, lap)
    assert y.shape == (3, 642, 4)
    assert_close(y, y_ref, 1e-11, "forward")

    g = torch.randn_like(y_ref)
    (y * g).sum().backward()
    (y_ref * g).sum().backward()
    assert_close(x.grad, x_ref.grad, 1e-11, "d x")
    assert_close(conv.weight.grad, w_ref.grad, 1e-10, "d weight")
    assert_close(conv.bias.grad, b_ref.grad, 1e-10, "d bias")


def test_chebconv_gradcheck(tiny_h):
    lap = to_torch_csr(tiny_h.levels[0].laplacian, torch.float64)
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(2, 42, 2, dtype=torch.float64, generator=gen, requires_grad=True)
    w = torch.randn(6, 2, 3, dtype=torch.float64, generator=gen, requires_grad=True)
    b = torch.randn(3, dtype=torch.float64, generator=gen, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, w, b: cheb_conv(x, w, b, lap), (x, w, b))


def test_sparse_apply_with_a_nonsymmetric_matrix(tiny_h):
    up = tiny_h.up[0]  # (42, 21), not symmetric
    m, mt = to_torch_csr(up, torch.float64), to_torch_csr(up.T, torch.float64)
    dense = torch.from_numpy(up.toarray())
    x = torch.randn(3, 21, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: sparse_apply(m, x, mt), (x,))
    assert torch.autograd.gradcheck(lambda x: sparse_apply(m, x), (x,))  # transpose built per call

    y = sparse_apply(m, x, mt)
    assert y.shape == (3, 42, 4)
    x_ref = x.detach().clone().requires_grad_(True)
    y_ref = dense @ x_ref
    assert_close(y, y_ref, 1e-14, "forward")
    g = torch.randn_like(y_ref)
    (y * g).sum().backward()
    (y_ref * g).sum().backward()
    assert_close(x.grad, x_ref.grad, 1e-14, "d x")


def test_csr_transpose(tiny_h):
    m = to_torch_csr(tiny_h.down[0], torch.float64)
    assert m.crow_indices().dtype == torch.int32
    np.testing.assert_array_equal(csr_transpose(m).to_dense().numpy(), tiny_h.down[0].T.toarray())


def test_pooling_operators_match_dense(sphere_h):
    down, up = SparseOperator(sphere_h.down[0]), SparseOperator(sphere_h.up[0])
    lap = SparseOperator(sphere_h.levels[0].laplacian, symmetric=True)
    x = torch.randn(2, 642, 3)
    np.testing.assert_allclose(down(x).numpy(), np.stack([sphere_h.down[0] @ xb for xb in x.numpy()]), atol=1e-6)
    coarse = torch.randn(2, 321, 3, requires_grad=True)
    out = up(coarse)
    np.testing.assert_allclose(out.detach().numpy(), np.stack([sphere_h.up[0] @ c for c in coarse.detach().numpy()]),
                               atol=1e-6)
    out.sum().backward()
    np.testing.assert_allclose(coarse.grad.numpy()[0], np.asarray(sphere_h.up[0].sum(axis=0)).T.repeat(3, 1), atol=1e-5)
    np.testing.assert_allclose(lap(x).numpy()[1], sphere_h.levels[0].laplacian @ x.numpy()[1], atol=1e-5)


def test_batch_consistency(sphere_h):
    torch.manual_seed(2)
    conv = ChebConv(3, 8, 6, sphere_h.levels[0].laplacian)
    x = torch.randn(5, 642, 3)
    y = conv(x)
    for b in range(5):
        assert_close(y[b], conv(x[b:b + 1])[0], 1e-5, f"item {b}")


def test_a_chain_of_layers_keeps_working_on_transposed_views(sphere_h):
    """Layer outputs are transposed views; feeding them on must equal feeding contiguous copies."""
    torch.manual_seed(3)
    up = SparseOperator(sphere_h.up[0])
    conv_coarse = ChebConv(4, 6, 6, sphere_h.levels[1].laplacian)
    conv_fine = ChebConv(6, 3, 6, sphere_h.levels[0].laplacian)
    x = torch.randn(4, 321, 4)
    chained = conv_fine(torch.nn.functional.elu(up(torch.nn.functional.elu(conv_coarse(x)))))
    step = torch.nn.functional.elu(conv_coarse(x)).contiguous()
    step = torch.nn.functional.elu(up(step).contiguous()).contiguous()
    assert_close(chained, conv_fine(step), 1e-5, "chain")


def test_state_dict_is_dense_and_saves_with_safetensors(sphere_h, tmp_path):
    torch.manual_seed(4)
    model = torch.nn.Sequential(ChebConv(3, 4, 6, sphere_h.levels[1].laplacian), SparseOperator(sphere_h.up[0]),
                                ChebConv(4, 3, 6, sphere_h.levels[0].laplacian))
    state = model.state_dict()
    assert set(state) == {"0.weight", "0.bias", "2.weight", "2.bias"}
    assert all(t.layout == torch.strided for t in state.values())
    save_file(state, tmp_path / "weights.safetensors")

    torch.manual_seed(5)
    rebuilt = torch.nn.Sequential(ChebConv(3, 4, 6, sphere_h.levels[1].laplacian), SparseOperator(sphere_h.up[0]),
                                  ChebConv(4, 3, 6, sphere_h.levels[0].laplacian))
    rebuilt.load_state_dict(load_file(tmp_path / "weights.safetensors"))
    x = torch.randn(2, 321, 3)
    assert torch.equal(model(x), rebuilt(x))


def test_buffers_follow_dtype_and_device(sphere_h):
    conv = ChebConv(3, 2, 6, sphere_h.levels[0].laplacian)
    assert conv.laplacian.dtype == torch.float32 and conv.laplacian.layout == torch.sparse_csr
    assert conv.laplacian.crow_indices().dtype == torch.int32
    conv = conv.double().to("cpu")
    assert conv.laplacian.dtype == torch.float64 and conv.weight.dtype == torch.float64
    with pytest.raises(TypeError, match="float32"):
        conv(torch.randn(1, 642, 3))
    with pytest.raises(ValueError, match="expected x of shape"):
        conv(torch.randn(1, 641, 3, dtype=torch.float64))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_runs_on_cuda(sphere_h):
    conv = ChebConv(3, 4, 6, sphere_h.levels[0].laplacian)
    up = SparseOperator(sphere_h.up[0])
    x = torch.randn(2, 321, 3)
    cpu = conv(up(x))
    conv, up = conv.cuda(), up.cuda()
    xc = x.cuda().requires_grad_(True)
    gpu = conv(up(xc))
    gpu.sum().backward()
    assert_close(gpu.cpu(), cpu, 1e-4, "cuda vs cpu")
    assert xc.grad is not None and xc.grad.is_cuda


def test_glorot_init(sphere_h):
    torch.manual_seed(6)
    conv = ChebConv(32, 16, 6, sphere_h.levels[0].laplacian)
    bound = np.sqrt(6.0 / (6 * 32 + 16))
    assert conv.weight.abs().max().item() <= bound
    assert conv.weight.std().item() == pytest.approx(bound / np.sqrt(3), rel=0.05)
    assert torch.count_nonzero(conv.bias) == 0
    assert conv.weight.shape == (6, 32, 16)


def test_laplacian_must_be_square():
    with pytest.raises(ValueError, match="square"):
        ChebConv(1, 1, 2, sp.random(4, 5, density=0.5, format="csr"))
