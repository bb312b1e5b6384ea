"""Reading YAML files the user wrote, with errors that name the file and line."""

from __future__ import annotations

import os
from pathlib import Path
from typing import NoReturn, cast

import yaml

from ..core.errors import BadInputError, FacegenError, MissingInputError

NAME_MAX = 255  # bytes in one file or folder name (Linux, macOS, Windows)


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

    def fail(self, message: str, key: str | None = None, error: type[FacegenError] = BadInputError) -> NoReturn:
        """Raise ``error`` (bad input by default; MissingInputError for a file that is not there)."""
        raise error(message, path=f"{self.file}:{self.line}", key=key if key is not None else (self.key or None))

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
                shown = _short(k) if isinstance(k, str) else k  # a user's key: short, control characters escaped
                Located(self.file, None, cast(dict, self._lines)[k][0], self._child_key(shown)).fail(f"unknown key{hint}")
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
        if "\0" in self.value:  # no file system takes it, and os calls raise ValueError on it
            self.fail("a NUL character ('\\0') cannot be part of a name or path")
        return self.value

    def boolean(self) -> bool:
        if not isinstance(self.value, bool):
            self.fail(f"expected true or false, got {_kind(self.value)}")
        return self.value

    def integer(self, minimum: int | None = None, maximum: int | None = None) -> int:
        if isinstance(self.value, bool) or not isinstance(self.value, int):
            self.fail(f"expected an integer, got {_kind(self.value)}")
        if minimum is not None and self.value < minimum:
            self.fail(f"must be >= {minimum}, got {_number(self.value)}")
        if maximum is not None and self.value > maximum:
            self.fail(f"must be at most {maximum:,}, got {_number(self.value)}")
        return self.value

    def number(self, minimum: float | None = None, positive: bool = False) -> float:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(f"expected a number, got {_kind(v)}")
        try:
            v = float(v)
        except OverflowError:  # an integer past the float range
            v = float("inf")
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
            if isinstance(self.value, str):
                self.fail(f"'{_short(self.value)}', expected one of: {', '.join(options)}")
            self.fail(f"expected one of: {', '.join(options)}, got {_kind(self.value)}")
        return self.value

    def name_or_path(self) -> str:
        """A string that names a file or folder (a model name, a path): each part short enough for
        a file system, so looking it up cannot fail with 'file name too long'."""
        s = self.string()
        if any(len(part.encode("utf-8", "surrogateescape")) > NAME_MAX for part in s.split("/")):
            self.fail(f"a file or folder name is at most {NAME_MAX} bytes")
        return s

    def path(self) -> Path:
        """A path string, relative paths taken from the YAML file's folder."""
        try:
            p = Path(self.name_or_path()).expanduser()
        except RuntimeError as e:  # '~user' of a user that does not exist
            self.fail(f"cannot expand '~' ({e})")
        return p if p.is_absolute() else Path(os.path.normpath(self.file.parent / p))


def _kind(value) -> str:
    if value is None:
        return "nothing"
    if isinstance(value, bool):
        return f"'{str(value).lower()}'"
    if isinstance(value, int):
        shown = _number(value)
        return f"the number {shown}" if shown[0] in "-0123456789" else shown
    if isinstance(value, float):
        return f"the number {value}"
    if isinstance(value, str):
        return f"the string '{_short(value)}'"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


def _short(text: str, limit: int = 60) -> str:
    """A user's string for a message: at most ``limit`` characters, control characters escaped."""
    text = text if len(text) <= limit else text[: limit - 3] + "..."
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _number(value: int) -> str:
    digits = str(abs(value))
    return str(value) if len(digits) <= 24 else f"a number of {len(digits)} digits"


def read_yaml_located(path: str | os.PathLike, what: str, *, max_bytes: int, max_nodes: int,
                      max_depth: int) -> Located:
    """Parse ``path`` keeping every key's and item's line; duplicate keys are errors.

    A file over ``max_bytes``, or one whose values (aliases expanded) are more than ``max_nodes``
    or nest deeper than ``max_depth``, is refused before it is built: an alias bomb of a few
    lines costs what its distinct nodes cost, not what it expands to.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)  # bounded: the path may be /dev/zero or a huge file
    except FileNotFoundError:
        raise MissingInputError(f"{what} not found", path=path) from None
    except IsADirectoryError:
        raise BadInputError(f"is a folder, expected a {what}", path=path) from None
    except OSError as e:
        raise BadInputError(f"cannot read ({e.strerror})", path=path) from None
    if len(data) > max_bytes:
        raise BadInputError(f"is larger than {max_bytes:,} bytes, the most a {what} may be", path=path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise BadInputError(f"not a text file, expected a {what}", path=path) from None
    text = text.replace("\r\n", "\n").replace("\r", "\n")  # universal newlines, as Path.read_text reads
    deep = f"nested more than {max_depth} levels deep"
    many = f"more than {max_nodes:,} keys, values and list items once its aliases are expanded, the most a {what} may hold"
    try:
        loader = _Loader(text, max_depth, max_nodes)
    except yaml.reader.ReaderError as e:  # a character YAML does not allow (NUL, most control characters)
        line = text[: e.position].count("\n") + 1
        raise BadInputError(f"not valid YAML (character #x{e.character:04x} is not allowed)",
                            path=f"{path}:{line}") from None
    try:
        try:
            node = loader.get_single_node()
        except RecursionError:  # the composer recurses once per level
            raise BadInputError(deep, path=path) from None
        except _Stop as e:
            raise BadInputError(deep if e.what == "deep" else many, path=f"{path}:{e.mark.line + 1}") from None
        if node is None:
            raise BadInputError(f"is empty, expected a {what}", path=path)
        _check_size(node, path, deep, many, max_nodes, max_depth)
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


class _Stop(Exception):
    """The scanner or composer stopped at a limit (``what``: "deep" or "many"), at ``mark``."""

    def __init__(self, what: str, mark):
        super().__init__(what)
        self.what, self.mark = what, mark


class _Loader(yaml.SafeLoader):
    """The safe loader, stopped once collections nest deeper than ``max_depth`` (the scanner's
    work per token grows with the nesting: 500,000 '[' would take hours) or once it has composed
    ``max_nodes`` nodes (an alias counted once here; _check_size counts what it stands for)."""

    def __init__(self, text: str, max_depth: int, max_nodes: int):
        super().__init__(text)
        self.max_depth, self.max_nodes, self.nodes = max_depth, max_nodes, 0

    def fetch_more_tokens(self):
        super().fetch_more_tokens()
        if self.flow_level + len(self.indents) > self.max_depth:
            raise _Stop("deep", self.get_mark())

    def compose_node(self, parent, index):
        self.nodes += 1
        if self.nodes > self.max_nodes:
            raise _Stop("many", self.peek_event().start_mark)
        return super().compose_node(parent, index)


def _children(node) -> list:
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []


def _check_size(root, path: Path, deep: str, many: str, max_nodes: int, max_depth: int) -> None:
    """Refuse a document whose nodes, aliases expanded, are more than ``max_nodes`` or nest
    deeper than ``max_depth``, or that holds an alias to a node that contains it.

    Each distinct node is visited once (sizes and heights memoized by node), without recursion.
    Merge keys (``<<: *a``) are counted like any alias, so flattening them stays within the bound.
    """
    size: dict[int, int] = {}
    height: dict[int, int] = {}
    open_: set[int] = set()  # nodes on the path from the root to the one being visited
    stack: list[tuple[object, bool]] = [(root, False)]
    while stack:
        node, finished = stack.pop()
        key = id(node)
        line = f"{path}:{node.start_mark.line + 1}"  # type: ignore[attr-defined]
        if finished:
            open_.discard(key)
            children = _children(node)
            size[key] = 1 + sum(size[id(c)] for c in children)
            height[key] = 1 + max((height[id(c)] for c in children), default=0)
            if size[key] > max_nodes:
                raise BadInputError(many, path=line)
            if height[key] > max_depth:
                raise BadInputError(deep, path=line)
            continue
        if key in size:
            continue
        if key in open_:
            raise BadInputError("an alias refers to a value that contains it", path=line)
        open_.add(key)
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node))


def _text(s, path: Path, node) -> None:
    """Refuse a string that is not text: a lone surrogate from an escape like "\\ud800" cannot be
    written to a terminal or a file name."""
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        raise BadInputError("a string holds a lone surrogate escape (like \\ud800), not text",
                            path=f"{path}:{node.start_mark.line + 1}") from None


def _scalar(loader, node, path: Path):
    try:
        value = loader.construct_object(node, deep=True)
    except (ValueError, OverflowError) as e:  # an integer of more than 4300 digits, a date like 2001-13-45
        raise BadInputError(f"cannot read the value ({e})", path=f"{path}:{node.start_mark.line + 1}") from None
    if isinstance(value, str):
        _text(value, path, node)
    return value


def _construct(loader, node, path):
    """(value, lines): lines maps each key / index to (line, lines of the child)."""
    if isinstance(node, yaml.MappingNode):
        loader.flatten_mapping(node)
        value, lines = {}, {}
        for knode, vnode in node.value:
            key = _scalar(loader, knode, path) if isinstance(knode, yaml.ScalarNode) else None
            if not isinstance(key, (str, int)):
                raise BadInputError("keys must be plain names", path=f"{path}:{knode.start_mark.line + 1}")
            if key in value:
                raise BadInputError(f"key '{_short(str(key))}' appears twice", path=f"{path}:{knode.start_mark.line + 1}")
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
    return _scalar(loader, node, path), None
