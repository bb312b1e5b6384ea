"""User-facing errors and the exit codes the CLI maps them to.

Exit codes (documented in docs/cli.md):
  0  success
  1  some items of a batch failed (the rest were written)
  2  bad input: a file, key or value the user supplied is wrong
  3  an input file or folder is missing (the ICT-FaceKit, a model, a mesh)
  4  the output could not be written (disk full, permission denied)
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_ITEMS_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_MISSING = 3
EXIT_WRITE = 4


class FacegenError(Exception):
    """An error the user can fix; its message names the file and the key."""

    exit_code = EXIT_BAD_INPUT

    def __init__(self, message: str, *, path: object = None, key: str | None = None):
        where = []
        if path is not None:
            where.append(str(path))
        if key:
            where.append(f"key '{key}'")
        self.path = path
        self.key = key
        self.detail = message
        super().__init__(f"{': '.join(where)}: {message}" if where else message)


class BadInputError(FacegenError):
    exit_code = EXIT_BAD_INPUT


class MissingInputError(FacegenError):
    exit_code = EXIT_MISSING


class WriteError(FacegenError):
    exit_code = EXIT_WRITE
