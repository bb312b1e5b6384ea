"""Reading YAML files the user wrote, with errors that name the file and line."""

from __future__ import annotations

import os
from pathlib import Path
from typing import cast

import yaml

from ..core.errors import BadInputError, MissingInputError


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


# --- Located documents: values that know their line, for errors like "recipe.yaml:12: key 'a.b[0]'".

class _Missing:
    pass


MISSING = _Missing()


class Located:
    """A value from a YAML file with the line it came from and its key path.

    ``child`` walks into mappings and lists; ``fail`` raises BadInputError naming ``file:line``
    and the key path. Conversions (``integer``, ``vec3`` ...) check the type and fail the same way.
    """

    def __init__(self, file: Path, value, line: int, key: str = "", lines: dict | list | None = None):
        self.file, self.value, self.line, self.key, self._lines = Path(file), value, line, key, lines

    def fail(self, message: str, key: str | None = None):
        raise BadInputError(message, path=f"{self.file}:{self.line}", key=key if key is not None else (self.key or None))

    def _child_key(self, k) -> str:
        return f"{self.key}[{k}]" if isinstance(k, int) else (f"{self.key}.{k}" if self.key else str(k))

    def child(self, k) -> Located:
        node = self._lines[k] if self._lines is not None else None
        line, sub = node if node is not None else (self.line, None)
        return Located(self.file, self.value[k], line, self._child_key(k), sub)

    def mapping(self, required: tuple[str, ...] = (), optional: tuple[str, ...] = ()) -> Located:
        """Require a mapping with exactly these keys (unknown keys are errors, with a hint)."""
        if not isinstance(self.value, dict):
            self.fail(f"expected a mapping, got {_kind(self.value)}")
        allowed = set(required) | set(optional)
        for k in self.value:
            if k not in allowed:
                hint = f"; expected one of: {', '.join(sorted(allowed))}" if allowed else ""
                Located(self.file, None, cast(dict, self._lines)[k][0], self._child_key(k)).fail(f"unknown key{hint}")
        for k in required:
            if k not in self.value:
                self.fail(f"missing required key '{k}'", key=self._child_key(k))
        return self

    def get(self, k, default=MISSING):
        """The child ``k`` as Located, or ``default`` (returned as is) when absent."""
        if isinstance(self.value, dict) and k in self.value:
            return self.child(k)
        if default is MISSING:
            self.fail(f"missing required key '{k}'", key=self._child_key(k))
        return default

    def items(self) -> list[Located]:
        if not isinstance(self.value, list):
            self.fail(f"expected a list, got {_kind(self.value)}")
        return [self.child(i) for i in range(len(self.value))]

    def string(self) -> str:
        if not isinstance(self.value, str) or not self.value:
            self.fail(f"expected a non-empty string, got {_kind(self.value)}")
        return self.value

    def boolean(self) -> bool:
        if not isinstance(self.value, bool):
            self.fail(f"expected true or false, got {_kind(self.value)}")
        return self.value

    def integer(self, minimum: int | None = None) -> int:
        if isinstance(self.value, bool) or not isinstance(self.value, int):
            self.fail(f"expected an integer, got {_kind(self.value)}")
        if minimum is not None and self.value < minimum:
            self.fail(f"must be >= {minimum}, got {self.value}")
        return self.value

    def number(self, minimum: float | None = None, positive: bool = False) -> float:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(f"expected a number, got {_kind(v)}")
        v = float(v)
        if v != v or v in (float("inf"), float("-inf")):
            self.fail("expected a finite number, got NaN or infinity")
        if positive and not v > 0:
            self.fail(f"must be > 0, got {v}")
        if minimum is not None and v < minimum:
            self.fail(f"must be >= {minimum}, got {v}")
        return v

    def vec3(self) -> tuple[float, float, float]:
        if not isinstance(self.value, list) or len(self.value) != 3:
            self.fail(f"expected three numbers [x, y, z], got {_kind(self.value)}")
        x, y, z = (c.number() for c in self.items())
        return x, y, z

    def choice(self, options: tuple[str, ...]) -> str:
        if self.value not in options:
            self.fail(f"'{self.value}', expected one of: {', '.join(options)}")
        return self.value

    def path(self) -> Path:
        """A path string, relative paths taken from the YAML file's folder."""
        p = Path(self.string()).expanduser()
        return p if p.is_absolute() else Path(os.path.normpath(self.file.parent / p))


def _kind(value) -> str:
    if value is None:
        return "nothing"
    if isinstance(value, bool):
        return f"'{str(value).lower()}'"
    if isinstance(value, (int, float)):
        return f"the number {value}"
    if isinstance(value, str):
        return f"the string '{value}'"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


def read_yaml_located(path: str | os.PathLike, what: str) -> Located:
    """Parse ``path`` keeping every key's and item's line; duplicate keys are errors."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise MissingInputError(f"{what} not found", path=path) from None
    except IsADirectoryError:
        raise BadInputError(f"is a folder, expected a {what}", path=path) from None
    except UnicodeDecodeError:
        raise BadInputError(f"not a text file, expected a {what}", path=path) from None
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            raise BadInputError(f"is empty, expected a {what}", path=path)
        value, lines = _construct(loader, node, path)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise BadInputError(f"not valid YAML ({getattr(e, 'problem', None) or e})", path=where) from None
    finally:
        loader.dispose()
    doc = Located(path, value, node.start_mark.line + 1, "", lines)
    if not isinstance(value, dict):
        doc.fail(f"a {what} must be a mapping of keys to values")
    return doc


def _construct(loader, node, path):
    """(value, lines): lines maps each key / index to (line, lines of the child)."""
    if isinstance(node, yaml.MappingNode):
        loader.flatten_mapping(node)
        value, lines = {}, {}
        for knode, vnode in node.value:
            key = loader.construct_object(knode, deep=True)
            if not isinstance(key, (str, int)):
                raise BadInputError("keys must be plain names", path=f"{path}:{knode.start_mark.line + 1}")
            if key in value:
                raise BadInputError(f"key '{key}' appears twice", path=f"{path}:{knode.start_mark.line + 1}")
            value[key], sub = _construct(loader, vnode, path)
            lines[key] = (knode.start_mark.line + 1, sub)
        return value, lines
    if isinstance(node, yaml.SequenceNode):
        items, item_lines = [], []
        for item in node.value:
            v, sub = _construct(loader, item, path)
            items.append(v)
            item_lines.append((item.start_mark.line + 1, sub))
        return items, item_lines
    return loader.construct_object(node, deep=True), None
