"""Reading YAML files the user wrote, with errors that name the file and line."""

from __future__ import annotations

import os
from pathlib import Path

import yaml

from ..errors import BadInputError, MissingInputError


def read_yaml_mapping(path: str | os.PathLike, what: str) -> dict:
    """Parse ``path`` (``what`` says which kind of file, for messages) and require a mapping."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise MissingInputError(f"{what} not found", path=path) from None
    except IsADirectoryError:
        raise BadInputError(f"is a folder, expected a {what}", path=path) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise BadInputError(f"not valid YAML ({getattr(e, 'problem', None) or e})", path=where) from None
    if not isinstance(doc, dict):
        raise BadInputError(f"a {what} must be a mapping of keys to values", path=path)
    return doc
