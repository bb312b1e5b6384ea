"""The names a run folder uses for its own bookkeeping (docs/batch.md). An asset folder is named
after its face or item, so a recipe's names are checked against these, case-insensitively (a
folder made on macOS or Windows, or copied there, folds case)."""

from __future__ import annotations

RUN_JSON = "run.json"  # the recipe's models and template, written first
RECIPE_YAML = "recipe.yaml"  # the recipe as run
MANIFEST_DIR = "manifest"  # one JSON-lines file per shard
MANIFEST_JSONL = "manifest.jsonl"  # every shard's lines merged, by item
LOGS_DIR = "logs"  # per item: status, timings, the error of a failed one
REPORT_JSON = "report.json"
REPORT_HTML = "report.html"
STAGING_DIR = ".staging"  # items being computed, renamed into place when whole
LOCKS_DIR = "locks"  # run.lock (held around the shared files) and one lock per running shard

RESERVED = (RUN_JSON, RECIPE_YAML, MANIFEST_DIR, MANIFEST_JSONL, LOGS_DIR, REPORT_JSON, REPORT_HTML, STAGING_DIR,
            LOCKS_DIR)


def reserved(name: str) -> bool:
    """Whether an asset folder called ``name`` would collide with the run's own files."""
    return name.casefold() in {r.casefold() for r in RESERVED}
