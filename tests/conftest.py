"""Shared fixtures. Tests that need the ICT-FaceKit read ../shared/ICT-FaceKit (or
$FACEGEN_ICT_DIR) and skip, saying why, only where it is absent."""

from __future__ import annotations

import os

import pytest
import torch

from facegen.core.errors import MissingInputError
from facegen.io import kit

# The tests' networks are tiny: one thread is as fast, and it keeps OpenMP threads from
# stalling on each other when the machine is shared (a contended 2-thread op can be 100x slower).
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def kit_dir():
    try:
        return kit.find_kit()
    except MissingInputError as e:
        pytest.skip(f"ICT-FaceKit not available: {e}")


@pytest.fixture(scope="session")
def template(kit_dir):
    from facegen.template import load_template

    return load_template(kit_dir)


def pytest_sessionfinish(session, exitstatus):
    """Every .glb any test wrote must pass the Khronos glTF validator (issue: Assets): checked
    once at the end, all files in one node process; a problem fails the run."""
    import os
    from pathlib import Path

    factory = getattr(session.config, "_tmp_path_factory", None)
    if factory is None or exitstatus not in (0,):
        return
    try:
        base = Path(factory.getbasetemp())
    except Exception:  # no test asked for a temporary folder
        return
    glbs = sorted(base.rglob("*.glb"))
    if not glbs:
        return
    from facegen.assets.gltf_validator import ValidatorUnavailable, problems, validate_glbs

    try:
        reports = validate_glbs(glbs)
    except ValidatorUnavailable as e:
        if os.environ.get("CI"):
            print(f"\nthe glTF validator is required in CI: {e}")
            session.exitstatus = 1
        return
    bad = [(p, problems(r)) for p, r in zip(glbs, reports) if problems(r)]
    print(f"\nKhronos glTF validator: {len(glbs)} .glb files written by the tests, {len(bad)} with problems")
    for p, msgs in bad[:10]:
        print(f"  {p}: {msgs[:3]}")
    if bad:
        session.exitstatus = 1


@pytest.fixture(scope="session")
def validator():
    """The Khronos glTF validator (facegen.assets.gltf_validator): required in CI, else skipped."""
    from facegen.assets import gltf_validator

    try:
        return gltf_validator.ensure_validator()
    except gltf_validator.ValidatorUnavailable as e:
        if os.environ.get("CI"):
            pytest.fail(f"the glTF validator is required in CI: {e}")
        pytest.skip(f"glTF validator unavailable: {e}")
