"""The fast eq. 2.7 editor against the reference (facegen.shape.edit) on the tiny grid model."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from synthetic import tiny_trained_model

from facegen.core.errors import BadInputError
from facegen.shape.edit import EditOptions, Handle, edit
from facegen.shape.fastedit import INSIDE_WEIGHT, OUTSIDE_WEIGHT, FastEditor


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
    options = EditOptions(iterations=50, scope=scope, regularize=regularize, solver="adam")
    ref = edit(model, template, z, handles, replace(options, solver="reference"))
    fast = editor.edit(template, z, handles, options)
    library = edit(model, template, z, handles, options)  # edit() runs "adam" on the fast decoder
    np.testing.assert_array_equal(library.z, fast.z)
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


def test_solve_with_the_local_solver(tiny):
    model, template, editor = tiny
    z0 = _latent(model, 5)
    free = _free(model, template, "bottom")
    hv = np.nonzero(template.part_ids == template.parts.index("bottom"))[0][:1]
    face0 = editor.decoder.decode(torch.as_tensor(z0)).numpy()
    z, losses, timing = editor.solve(z0, free, hv, face0[hv] + [0.0, 0.0, 2.0], solver="local")
    assert losses[-1] < losses[0] and losses == sorted(losses, reverse=True)
    assert np.array_equal(z[~free], z0[~free]) and np.any(z[free] != z0[free])
    assert {"forward_s", "jacobian_s", "backward_s", "step_s"} <= set(timing)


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


# ---- the `local` solver: the decoder restricted to the free sub-latent's support -------------

@pytest.fixture(scope="module")
def block_grid():
    """A random-weight block-FC part VAE on a 20 x 20 grid with three stacked parts and K = 3,
    so every support (coarse block, each convolution's rings, each up-sampling) is partial."""
    from synthetic import grid_mesh

    from facegen.shape.partvae import ShapeModelConfig, build_model
    from facegen.template import _assemble
    from facegen.template.parts import Parts

    verts, polys, uvs = grid_mesh(20)
    verts = verts.copy()
    verts[:, 1] *= 1.5
    ids = np.digitize(verts[:, 1], np.quantile(verts[:, 1], [1 / 3, 2 / 3]))
    template = _assemble("grid", verts, polys, uvs, polys.copy(),
                         Parts(("bottom", "middle", "top"), (False,) * 3, ids), {})
    config = ShapeModelConfig(part_names=template.parts.names, part_dims=(3, 2, 4), decoder_fc="block", K=3,
                              fc_band_mm=5.0)
    torch.manual_seed(0)
    model = build_model(config, template, template.verts, 5.0).eval()
    return model, template, FastEditor(model)


def _loss(result, face0, w_reg=3.0, template=None, inside=1.0, outside=1.0):
    """Eq. 2.7 exactly (the handles' mean distance + w_reg * mean |change| elsewhere), mm; with
    ``template``, its L1 term weighted ``inside`` / ``outside`` the edited parts (what the
    ``local`` solver minimizes by default)."""
    others = np.ones(len(face0), bool)
    others[result.vertices] = False
    weight = np.ones(len(face0))
    if template is not None:
        in_part = np.isin(template.part_ids, [template.parts.index(p) for p in result.parts])
        weight = np.where(in_part, inside, outside)
    change = np.abs(result.verts - face0).sum(1) * weight
    return (np.linalg.norm(result.verts[result.vertices] - result.targets, axis=1).mean()
            + w_reg * change[others].sum() / (3 * others.sum()))


def test_supports_are_partial_and_the_restricted_decoder_is_exact(block_grid):
    from facegen.shape.localedit import restricted_pass, restricted_vjp

    model, template, editor = block_grid
    free = _free(model, template, "bottom")
    plan = editor.plan(free)
    assert not plan.full and len(plan.support) < model.n_verts
    assert plan.sizes["coarse_fc"] < editor.decoder.coarse[0]
    z0 = torch.as_tensor(_latent(model, 7))
    base = editor.base(z0.numpy())
    with torch.no_grad():
        torch.testing.assert_close(base.face, model.decode(z0[None])[0], atol=1e-5, rtol=1e-5)
        dz = torch.linspace(-1.0, 1.5, int(free.sum()))
        z = z0.clone()
        z[torch.as_tensor(free)] += dz
        ref = model.decode(z[None])[0]
        out = restricted_pass(editor.decoder, plan, base, torch.mv(plan.w, dz), plan.tangents)
    face = base.face.clone()
    face[plan.support] += out[:, 0] * editor.decoder.std
    torch.testing.assert_close(face, ref, atol=1e-5, rtol=1e-5)  # float round-off
    outside = np.setdiff1d(np.arange(model.n_verts), plan.support.numpy())
    assert len(outside) and float((ref - base.face)[outside].abs().max()) < 1e-4  # the support is right (float32 ulp at ~200 mm: 1.5e-5)
    assert float((ref - base.face)[plan.support].abs().max()) > 1e-2

    def f(p):
        full = z.clone()
        full[torch.as_tensor(free)] = p
        return model.decoder(full[None])[0][plan.support]

    jac = torch.autograd.functional.jacobian(f, z[torch.as_tensor(free)])  # (S, 3, n)
    torch.testing.assert_close(out[:, 1:], jac.permute(0, 2, 1), atol=1e-5, rtol=1e-4)
    # the reverse pass (the adjoint update's exact gradient) is the transpose of the Jacobian
    keep: list = []
    with torch.no_grad():
        restricted_pass(editor.decoder, plan, base, torch.mv(plan.w, dz), None, keep=keep)
        g = torch.randn(len(plan.support), 3, generator=torch.Generator().manual_seed(0))
        vjp = restricted_vjp(editor.decoder, plan, base, torch.mv(plan.w, dz), keep, g)
    torch.testing.assert_close(vjp, torch.einsum("scn,sc->n", jac, g), atol=1e-4, rtol=1e-4)


def test_a_dense_fc_falls_back_to_the_whole_mesh(tiny):
    model, template, editor = tiny
    plan = editor.plan(_free(model, template))
    assert plan.full and len(plan.support) == model.n_verts


@pytest.mark.parametrize("which", ["tiny", "block_grid"])
def test_local_solver_reaches_adams_loss_and_moves_only_its_sub_latent(which, request):
    model, template, editor = request.getfixturevalue(which)
    part = "top"
    for seed, d in [(8, (0.0, 1.0, 2.0)), (9, (1.5, -1.0, 3.0))]:
        z = _latent(model, seed) * 0.5
        v = _top_vertex(template)
        handles = [Handle(v, displacement=d, symmetric=True)]
        # w_reg 1: with 3 the random grid model's z0 is already a minimum for these handles
        options = EditOptions(w_reg=1.0)
        adam = editor.edit(template, z, handles, replace(options, solver="adam"))
        face0 = editor.decoder.decode(torch.as_tensor(z)).numpy()
        # eq. 2.7 itself (part weights 1): at most 2 % above Adam's loss
        editor.clear_bases()
        plain = editor.edit(template, z, handles, replace(options, solver="local"), inside_weight=1.0,
                            outside_weight=1.0)
        assert _loss(plain, face0, 1.0) <= _loss(adam, face0, 1.0) * 1.02
        # the tiny model cannot reach these targets (residual ~0.8 of ~2.2 mm): the loss trades
        # a little of the residual for the regularizer
        assert plain.residual <= adam.residual * 1.2 + 1e-3
        assert plain.losses[-1] == pytest.approx(_loss(plain, face0, 1.0), rel=1e-4, abs=1e-5)
        # the default, part-weighted: its own loss falls step by step (how it compares with
        # Adam on the real model's edits: benchmarks/edit_quality.py, docs/editing.md)
        editor.clear_bases()
        local = editor.edit(template, z, handles, replace(options, solver="local"))
        weighted = _loss(local, face0, 1.0, template, INSIDE_WEIGHT, OUTSIDE_WEIGHT)
        assert local.losses == sorted(local.losses, reverse=True)
        assert local.losses[-1] == pytest.approx(weighted, rel=1e-4, abs=1e-5)
        sl = model.config.part_slices()[template.parts.index(part)]
        for result in (plain, local):
            changed = np.nonzero(result.z != z)[0]
            assert changed.size and changed.min() >= sl.start and changed.max() < sl.stop
            # the returned face is the decoder's at the returned z
            with torch.no_grad():
                decoded = model.decode(torch.as_tensor(result.z)[None])[0].numpy()
            np.testing.assert_allclose(result.verts, decoded, atol=1e-4)


def test_local_solver_is_the_same_from_a_cached_base_and_jacobian(block_grid):
    model, template, editor = block_grid
    z = _latent(model, 10) * 0.5
    handles = [Handle(_top_vertex(template), displacement=(0.5, 1.0, 2.0), symmetric=True)]
    editor.clear_bases()
    cold = editor.edit(template, z, handles, EditOptions(solver="local"))
    warm = editor.edit(template, z, handles, EditOptions(solver="local"))  # base and Jacobian cached
    np.testing.assert_array_equal(cold.z, warm.z)
    np.testing.assert_array_equal(cold.verts, warm.verts)


def test_pins_hold_vertices_in_every_solver(block_grid):
    model, template, editor = block_grid
    z = _latent(model, 11) * 0.5
    top = np.nonzero(template.part_ids == template.parts.index("top"))[0]
    v = _top_vertex(template)
    pin = int(top[np.argmin(np.abs(template.verts[top] - template.verts[v] + [0, 25.0, 0]).sum(1))])
    handles = [Handle(v, displacement=(0.0, 2.0, 3.0))]
    free_run = editor.edit(template, z, handles, EditOptions(solver="local"))
    pinned = editor.edit(template, z, handles, EditOptions(solver="local"), pins=[pin])
    assert pinned.pinned.tolist() == [pin] and free_run.pinned.size == 0
    drift_free = np.linalg.norm(free_run.verts[pin] - editor.base(z).face.numpy()[pin])
    assert pinned.pin_drift < 0.5 * drift_free
    adam = edit(model, template, z, handles, EditOptions(solver="adam"), pins=[pin])
    ref = edit(model, template, z, handles, EditOptions(solver="reference"), pins=[pin])
    # the same weighted loss in both (over the first steps: the L1 signs then amplify round-off)
    np.testing.assert_allclose(adam.losses[:10], ref.losses[:10], rtol=1e-4, atol=1e-5)
    assert pinned.losses[-1] <= adam.losses[-1] * 1.02
    with pytest.raises(BadInputError, match="pins"):
        edit(model, template, z, handles, EditOptions(solver="local"), pins=[10 ** 6])
