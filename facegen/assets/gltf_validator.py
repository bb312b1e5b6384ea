"""The Khronos glTF-Validator (npm ``gltf-validator``), run offline through node.

The package lives in a cache folder (``$FACEGEN_GLTF_VALIDATOR``, default
``$XDG_CACHE_HOME/facegen/gltf-validator`` or ``~/.cache/facegen/gltf-validator``);
:func:`ensure_validator` installs the pinned version there with npm (about a second),
:func:`validate_glbs` runs ``validate_gltf.mjs`` once for many files (node and the validator
load once, ~0.3 s, then ~0.1-0.4 s a file).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterable
from pathlib import Path

from ..core.errors import BadInputError, MissingInputError

VALIDATOR_PACKAGE = "gltf-validator"
VALIDATOR_VERSION = "2.0.0-dev.3.10"
ENV_VAR = "FACEGEN_GLTF_VALIDATOR"
SCRIPT = Path(__file__).with_name("validate_gltf.mjs")
# Warning codes a facegen asset may carry (docs/assets-format.md explains each); none today.
ALLOWED_WARNINGS: tuple[str, ...] = ()
SEVERITY = {0: "error", 1: "warning", 2: "info", 3: "hint"}


class ValidatorUnavailable(MissingInputError):
    """node / npm missing, or the validator package could not be installed."""


def validator_dir() -> Path:
    """The npm prefix folder that holds (or will hold) node_modules/gltf-validator."""
    if os.environ.get(ENV_VAR):
        return Path(os.environ[ENV_VAR])
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "facegen" / "gltf-validator"


def _installed_version(prefix: Path) -> str | None:
    try:
        return json.loads((prefix / "node_modules" / VALIDATOR_PACKAGE / "package.json").read_text())["version"]
    except (OSError, ValueError, KeyError):
        return None


def _tool(name: str) -> str:
    exe = shutil.which(name)
    if exe is None:
        raise ValidatorUnavailable(
            f"'{name}' not found on PATH: the glTF validator needs Node.js (node and npm, version 18 or newer)"
        )
    return exe


def ensure_validator(*, install: bool = True) -> Path:
    """The validator's prefix folder, installing gltf-validator@VALIDATOR_VERSION when missing.

    Installs into a staging folder beside the target and renames it into place, so a failed
    or concurrent install never leaves a half-installed package. Raises ValidatorUnavailable
    (exit code 3) when node or npm is missing or npm fails (say, offline with an empty npm cache).
    """
    _tool("node")
    prefix = validator_dir()
    if _installed_version(prefix) == VALIDATOR_VERSION:
        return prefix
    if not install:
        raise ValidatorUnavailable(f"{VALIDATOR_PACKAGE}@{VALIDATOR_VERSION} is not installed", path=prefix)
    npm = _tool("npm")
    prefix.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{prefix.name}.", suffix=".staging", dir=prefix.parent))
    try:
        done = subprocess.run(
            [npm, "install", "--prefix", str(stage), f"{VALIDATOR_PACKAGE}@{VALIDATOR_VERSION}",
             "--no-audit", "--no-fund", "--loglevel=error"],
            capture_output=True, text=True, timeout=300,
        )
        if done.returncode != 0 or _installed_version(stage) != VALIDATOR_VERSION:
            tail = (done.stderr or done.stdout).strip()[-800:]
            raise ValidatorUnavailable(
                f"npm install {VALIDATOR_PACKAGE}@{VALIDATOR_VERSION} failed (exit {done.returncode}): {tail}",
                path=prefix,
            )
        if prefix.exists():  # an older version (or a broken install): replace it
            shutil.rmtree(prefix, ignore_errors=True)
        try:
            os.replace(stage, prefix)
        except OSError:
            if _installed_version(prefix) != VALIDATOR_VERSION:  # not a concurrent install that won
                raise
    except subprocess.TimeoutExpired:
        raise ValidatorUnavailable("npm install took over 300 s", path=prefix) from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return prefix


def validate_glbs(paths: Iterable[str | os.PathLike], *, install: bool = True) -> list[dict]:
    """Validate files in one node process; one report per path, in order.

    Each report: numErrors, numWarnings, numInfos, numHints, truncated, messages
    [{code, message, severity (0 error .. 3 hint), pointer}], validatorVersion, path.
    BadInputError when the validator cannot read a file at all (not glTF / GLB).
    """
    files = [Path(p) for p in paths]
    for p in files:
        if not p.is_file():
            raise MissingInputError("file not found", path=p)
    if not files:
        return []
    prefix = ensure_validator(install=install)
    env = {**os.environ, ENV_VAR: str(prefix)}
    try:
        done = subprocess.run([_tool("node"), str(SCRIPT), *map(str, files)], capture_output=True, text=True,
                              env=env, timeout=60 + 10 * len(files))
    except subprocess.TimeoutExpired:
        raise ValidatorUnavailable("the glTF validator did not finish in time") from None
    reports = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or len(reports) != len(files):
        raise ValidatorUnavailable(f"the glTF validator failed (exit {done.returncode}): {done.stderr.strip()[-800:]}")
    for p, report in zip(files, reports):
        if "error" in report:
            raise BadInputError(f"the glTF validator cannot read it: {report['error']}", path=p)
    return reports


def validate_glb(path: str | os.PathLike, *, install: bool = True) -> dict:
    """The validator's report of one file (see :func:`validate_glbs`)."""
    return validate_glbs([path], install=install)[0]


def problems(report: dict, allowed_warnings: Iterable[str] = ALLOWED_WARNINGS) -> list[str]:
    """Every error, and every warning not in ``allowed_warnings``, as 'CODE at pointer: message'."""
    allowed = set(allowed_warnings)
    return [
        f"{m['code']} at {m.get('pointer') or '/'}: {m['message']}"
        for m in report["messages"]
        if m["severity"] == 0 or (m["severity"] == 1 and m["code"] not in allowed)
    ]
