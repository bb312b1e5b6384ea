"""What every command shares: the one mapping from facegen's errors to a line on stderr and an
exit code, the kit option's help, and JSON output."""

from __future__ import annotations

import functools
import json
import sys

import click

from ..core.errors import FacegenError
from ..io.atomic import atomic_write_bytes

SRC_HELP = "ICT-FaceKit folder (default: $FACEGEN_ICT_DIR, then ../shared/ICT-FaceKit)."


def user_errors(fn):
    """Turn FacegenError into one clear line on stderr and its documented exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except FacegenError as e:
            click.echo(f"facegen: error: {e}", err=True)
            sys.exit(e.exit_code)

    return wrapper


def write_json(path, body) -> None:
    """Write ``body`` as indented JSON (atomically) and say where."""
    atomic_write_bytes(path, (json.dumps(body, indent=2) + "\n").encode())
    click.echo(f"wrote {path}")
