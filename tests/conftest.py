"""Shared fixtures. Tests that need the ICT-FaceKit read ../shared/ICT-FaceKit (or
$FACEGEN_ICT_DIR) and skip, saying why, only where it is absent."""

from __future__ import annotations

import numpy as np
import pytest
import torch

# The tests' networks are tiny: one thread is as fast, and it keeps OpenMP threads from
# stalling on each other when the machine is shared (a contended 2-thread op can be 100x slower).
torch.set_num_threads(1)

from facegen import kit
from facegen.errors import MissingInputError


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
