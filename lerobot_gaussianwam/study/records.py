"""The stages' result files, and how long each stage ran."""

from __future__ import annotations

import json
from pathlib import Path

from ..files import atomic_write_bytes
from .settings import StudyPaths


def write_json(path: Path, value) -> None:
    atomic_write_bytes(path, (json.dumps(value, indent=1) + "\n").encode())


def read_json(path: Path):
    return json.loads(path.read_text())


def log_stage_time(paths: StudyPaths, stage: str, seconds: float) -> None:
    """Append one run of a stage to ``logs/stage_times.jsonl``: a stage resumed after an
    interruption, or rerun after widening the study, counts every run that did work."""
    log = paths.root / "logs" / "stage_times.jsonl"
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as file:  # one short line per write: a crash loses at most that line
        file.write(json.dumps({"stage": stage, "seconds": round(seconds, 1)}) + "\n")


def stage_times(paths: StudyPaths) -> dict[str, float]:
    """Seconds per stage, summed over the runs in ``logs/stage_times.jsonl``."""
    log = paths.root / "logs" / "stage_times.jsonl"
    totals: dict[str, float] = {}
    for line in log.read_text().splitlines() if log.is_file() else []:
        entry = json.loads(line)
        totals[entry["stage"]] = totals.get(entry["stage"], 0.0) + entry["seconds"]
    return totals
