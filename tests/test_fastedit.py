"""The fast eq. 2.7 editor against the reference (facegen.shape.edit) on the tiny grid model."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from synthetic import tiny_trained_model

from facegen.core.errors import BadInputError
from facegen.shape.edit import EditOptions, Handle, edit
from facegen.shape.fastedit import FastEditor


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    model, template, _ = tiny_trained_model(tmp_path_factory.mktemp("fastedit"))
    return model, template, FastEditor(model)


def _latent(model, seed=0):
    return np.random.default_rng(seed).normal(size=model.config.latent_size).astype(np.float32)


def _top_vertex(template):
    top = np.nonzero(template.part_ids == template.parts.index("top"))[0]
    v = int(top[np.argmax(template.verts[top, 1] - 0.01 * np.abs(template.verts[top, 0]))])
    return v if template.mirror[v] != v else v - 1  # off the mid-plane, so the mirror is a second handle


def _free(model, template, part="top"):
    free = np.zeros(model.config.latent_size, bool)
    free[model.config.part_slices()[template.parts.index(part)]] = True
    return free


def test_forward_equals_model_decode(tiny):
    model, _, editor = tiny
    for seed in range(3):
        z = torch.as_tensor(_latent(model, seed))
        with torch.no_grad():
            ref = model.decode(z[None])[0]
        fast = editor.decoder.decode(z)
        torch.testing.assert_close(fast, ref, atol=1e-4, rtol=1e-5)


def test_forward_at_free_dims_and_jacobian_equal_autograd(tiny):
    model, template, editor = tiny
    z0 = torch.as_tensor(_latent(model, 1))
    free = _free(model, template)
    w, w_t, tangents = editor._free_maps(free)
    h0 = editor.decoder.fc(z0)
    dz = torch.linspace(-0.5, 0.7, int(free.sum()))
    z = z0.clone()
    z[torch.as_tensor(free)] += dz
    with torch.no_grad():
        ref = model.decoder(z[None])[0]
        fast = editor.decoder.forward(h0, w_t, dz).clone()
        batched = editor.decoder.jacobian(torch.addmv(h0, w, dz), tangents).clone()
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(batched[:, 0], ref, atol=1e-5, rtol=1e-5)

    def f(p):
        full = z.clone()
        full[torch.as_tensor(free)] = p
        return model.decoder(full[None])[0]

    jac = torch.autograd.functional.jacobian(f, z[torch.as_tensor(free)])  # (V, 3, n)
    torch.testing.assert_close(batched[:, 1:], jac.permute(0, 2, 1), atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("regularize", [True, False])
def test_gradient_equals_autograd_on_the_reference_loss(tiny, regularize):
    model, template, editor = tiny
    z0 = _latent(model, 2)
    free = _free(model, template)
    v = _top_vertex(template)
    hv = np.array([v, template.mirror[v]])
    with torch.no_grad():
        face0 = model.decode(torch.as_tensor(_latent(model, 3))[None])[0]  # residuals far from 0
    targets = face0[hv].numpy() + np.array([[1.0, 2.0, 3.0], [-1.0, 2.0, 3.0]], np.float32)

    # the reference's loss, by autograd
    p = torch.as_tensor(z0)[torch.as_tensor(free)].clone().requires_grad_(True)
    full = torch.as_tensor(z0).clone()[None]
    full[:, torch.as_tensor(free)] = p
    face = model.decode(full)[0]
    others = torch.ones(model.n_verts, dtype=torch.bool)
    others[torch.as_tensor(hv)] = False
    loss = (face[torch.as_tensor(hv)] - torch.as_tensor(targets)).norm(dim=1).mean()
    if regularize:
        loss = loss + 3.0 * (face[others] - face0[others]).abs().mean()
    loss.backward()

    # the fast path: one forward, the hand-written backward
    from facegen.shape.fastedit import _Problem

    dec = editor.decoder
    problem = _Problem(dec, hv, targets, face0, 3.0, regularize)
    ws = dec.primal_buffers()
    _, w_t, _ = editor._free_maps(free)
    with torch.no_grad():
        y = dec.forward(dec.fc(torch.as_tensor(z0)), w_t, torch.zeros(int(free.sum())))
        fast_loss = problem.loss_and_grad(y, ws.r, ws.g, dec.grad_output_buffer())
        grad = w_t @ dec.backward()
    assert float(fast_loss) == pytest.approx(float(loss.detach()), rel=1e-5)
    torch.testing.assert_close(grad, p.grad, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("scope,regularize", [("part", True), ("global", True), ("part", False)])
def test_adam_reproduces_the_reference_edit(tiny, scope, regularize):
    model, template, editor = tiny
    z = _latent(model, 4) * 0.5
    handles = [Handle(_top_vertex(template), displacement=(1.0, 2.0, 3.0), symmetric=True)]
    options = EditOptions(iterations=50, scope=scope, regularize=regularize)
    ref = edit(model, template, z, handles, replace(options, solver="reference"))
    fast = editor.edit(template, z, handles, options)
    default = edit(model, template, z, handles, options)  # the library's default is the fast Adam
    np.testing.assert_array_equal(default.z, fast.z)
    assert fast.parts == ref.parts and fast.vertices.tolist() == ref.vertices.tolist()
    np.testing.assert_allclose(fast.z, ref.z, atol=2e-4)
    np.testing.assert_allclose(fast.losses, ref.losses, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(fast.verts, ref.verts, atol=1e-3)
    assert fast.residual == pytest.approx(ref.residual, abs=1e-3)
    changed = np.nonzero(fast.z != z)[0]
    if scope == "part":
        top = model.config.part_slices()[template.parts.index("top")]
        assert changed.size and changed.min() >= top.start and changed.max() < top.stop
    else:
        assert np.all(fast.z != z)


def test_solve_defaults_and_only_free_dims_change(tiny):
    model, template, editor = tiny
    z0 = _latent(model, 5)
    free = _free(model, template, "bottom")
    bottom = np.nonzero(template.part_ids == template.parts.index("bottom"))[0]
    hv = bottom[:1]
    face0 = editor.decoder.decode(torch.as_tensor(z0)).numpy()
    z, losses, timing = editor.solve(z0, free, hv, face0[hv] + [0.0, 0.0, 2.0], iterations=20)
    assert len(losses) == 20 and losses[-1] < losses[0]
    assert np.array_equal(z[~free], z0[~free]) and np.any(z[free] != z0[free])
    assert set(timing) == {"forward_s", "backward_s", "step_s"}


def test_lm_solver_reaches_at_least_adams_loss(tiny):
    model, template, editor = tiny
    z = _latent(model, 6) * 0.5
    handles = [Handle(_top_vertex(template), displacement=(0.0, 1.0, 2.0), symmetric=True)]
    options = EditOptions(iterations=50)
    adam = editor.edit(template, z, handles, options)
    lm = editor.edit(template, z, handles, replace(options, solver="lm"), lm_iterations=8)
    free = _free(model, template)
    assert np.array_equal(lm.z[~free], z[~free])
    assert lm.losses == sorted(lm.losses, reverse=True)  # steps are kept only if the loss falls
    # the final loss of each, on eq. 2.7 exactly
    face0 = editor.decoder.decode(torch.as_tensor(z)).numpy()
    others = np.ones(model.n_verts, bool)
    others[lm.vertices] = False

    def loss(r):
        return (np.linalg.norm(r.verts[r.vertices] - r.targets, axis=1).mean()
                + 3.0 * np.abs(r.verts[others] - face0[others]).mean())

    assert loss(lm) <= loss(adam) * 1.02
    assert lm.losses[-1] == pytest.approx(loss(lm), rel=1e-4)


def test_bad_inputs(tiny):
    model, template, editor = tiny
    z0 = _latent(model)
    free = _free(model, template)
    with pytest.raises(BadInputError, match="solver"):
        editor.solve(z0, free, np.array([0]), np.zeros((1, 3)), solver="sgd")
    with pytest.raises(BadInputError):
        editor.solve(z0, free[:-1], np.array([0]), np.zeros((1, 3)))
    with pytest.raises(BadInputError):
        editor.solve(z0, np.zeros_like(free), np.array([0]), np.zeros((1, 3)))
    with pytest.raises(BadInputError):
        editor.solve(z0, free, np.array([0, 1]), np.zeros((1, 3)))
