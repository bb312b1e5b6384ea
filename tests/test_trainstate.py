"""The one training-state saver (facegen.io.trainstate): round trip, and shape runs written before it."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from facegen.core.errors import BadInputError
from facegen.io import trainstate


def _trained_adam(seed: int = 0) -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2, betas=(0.5, 0.9))
    for _ in range(3):
        opt.zero_grad()
        net(torch.randn(5, 3)).pow(2).mean().backward()
        opt.step()
    return net, opt


def _same_state(a: torch.optim.Optimizer, b: torch.optim.Optimizer) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    # Groups pass through JSON (betas come back as lists, as they always have).
    if json.loads(json.dumps(sa["param_groups"])) != sb["param_groups"] or sa["state"].keys() != sb["state"].keys():
        return False
    return all(torch.equal(torch.as_tensor(sa["state"][i][k]), torch.as_tensor(sb["state"][i][k]))
               and torch.as_tensor(sa["state"][i][k]).shape == torch.as_tensor(sb["state"][i][k]).shape
               for i in sa["state"] for k in sa["state"][i])


def test_round_trip_of_two_optimizers_and_a_module(tmp_path):
    net, opt = _trained_adam(0)
    _, other = _trained_adam(1)
    tensors = trainstate.module_tensors("net", net)
    t1, d1 = trainstate.optimizer_tensors("opt", opt)
    t2, d2 = trainstate.optimizer_tensors("opt_d", other)
    trainstate.save_train_state(tmp_path, {**tensors, **t1, **t2}, {"opt": d1, "opt_d": d2, "step": 3})
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([trainstate.STATE_TENSORS, trainstate.STATE_JSON])

    read, doc = trainstate.read_train_state(tmp_path)
    assert doc["step"] == 3
    net2, opt2 = _trained_adam(5)
    trainstate.load_module("net", net2, read, tmp_path)
    trainstate.load_optimizer("opt", opt2, read, doc["opt"])
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), net2.state_dict().values()))
    assert _same_state(opt, opt2)
    _, other2 = _trained_adam(6)
    trainstate.load_optimizer("opt_d", other2, read, doc["opt_d"])
    assert _same_state(other, other2)


def test_shape_runs_from_before_the_saver_still_load(tmp_path):
    """Old shape states: '<parameter name>::<key>' tensors, the groups at the top of the JSON."""
    net, opt = _trained_adam(0)
    names = [n for n, _ in net.named_parameters()]
    state = opt.state_dict()
    old = {f"{names[i]}::{k}": (v.reshape(-1) if v.dim() == 0 else v)
           for i, entry in state["state"].items() for k, v in entry.items()}
    save_file(old, str(tmp_path / trainstate.STATE_TENSORS))
    groups = [{k: v for k, v in g.items() if k != "params"} for g in state["param_groups"]]
    (tmp_path / trainstate.STATE_JSON).write_text(json.dumps({"run": {}, "recipe": {}, "param_groups": groups}))

    tensors, doc = trainstate.read_train_state(tmp_path)
    _, opt2 = _trained_adam(7)
    renamed = trainstate.tensors_by_parameter_index("opt", tensors, names)
    trainstate.load_optimizer("opt", opt2, renamed, {"param_groups": doc["param_groups"]})
    assert _same_state(opt, opt2)


def test_damaged_state_is_named(tmp_path):
    _, opt = _trained_adam(0)
    tensors, desc = trainstate.optimizer_tensors("opt", opt)
    trainstate.save_train_state(tmp_path, tensors, {"opt": desc})
    data = (tmp_path / trainstate.STATE_TENSORS).read_bytes()
    (tmp_path / trainstate.STATE_TENSORS).write_bytes(data[: len(data) // 2])
    with pytest.raises(BadInputError, match=trainstate.STATE_TENSORS):
        trainstate.read_train_state(tmp_path)
    (tmp_path / trainstate.STATE_JSON).write_text("{")
    with pytest.raises(BadInputError, match=trainstate.STATE_JSON):
        trainstate.read_train_state(tmp_path)
