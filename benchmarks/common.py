"""Helpers shared by the benchmark scripts: the machine's name, timing summaries, result files."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def summary_ms(samples_ms) -> dict:
    """Median, minimum and interquartile range of timings in ms."""
    q = np.percentile(samples_ms, [25, 75])
    return {"median_ms": round(statistics.median(samples_ms), 2), "min_ms": round(min(samples_ms), 2),
            "iqr_ms": [round(float(q[0]), 2), round(float(q[1]), 2)], "n": len(samples_ms)}


def machine_info(threads: int, load_before, load_after, note: str) -> dict:
    """What a timing result needs to say about where and when it was measured."""
    import torch

    return {"torch": torch.__version__, "threads": threads, "cpu": cpu_name(), "cpu_count": os.cpu_count(),
            "loadavg_before_after": [list(load_before), list(load_after)], "note": note,
            "date": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def write_result(path: Path, result: dict, indent: int = 2) -> None:
    """Write a benchmark's result as JSON (creating its folder)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=indent) + "\n")
