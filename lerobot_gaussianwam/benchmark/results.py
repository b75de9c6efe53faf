"""Evaluation results: one line per finished episode, and the paper's table from them.

The log is append-only JSON lines, flushed and fsynced after every episode, so a
crash loses nothing already run and a rerun skips what is done. The table has
the columns of the paper's Table 1: LIBERO (the clean suites), the seven
LIBERO-Plus perturbation dimensions, and Overall (over every perturbed episode).
A perturbed episode comes either from the procedural wrappers (``level`` 1-5) or
from one of LIBERO-Plus's official tasks (``level`` None, ``task_name`` set); the
table says which source each column used.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path

from ..files import atomic_write_bytes
from ..figures import save_figure

# (column, perturbation dimension); "clean" is plain LIBERO.
COLUMNS = (
    ("LIBERO", "clean"),
    ("Camera", "camera"),
    ("Robot", "robot"),
    ("Lang.", "language"),
    ("Light", "light"),
    ("BG", "background"),
    ("Noise", "noise"),
    ("Layout", "layout"),
)
DIMENSIONS = tuple(dimension for _, dimension in COLUMNS)
CLEAN = "LIBERO"  # the sources of an episode
OFFICIAL = "official LIBERO-Plus tasks"
PROCEDURAL = "procedural wrappers"


@dataclass(frozen=True)
class EpisodeResult:
    suite: str  # libero_spatial, libero_object, libero_goal, libero_10
    dimension: str  # one of DIMENSIONS
    level: int | None  # 0 = clean, 1-5 = a procedural level, None = an official LIBERO-Plus task
    task: int  # the task's index in the suite (official tasks: among that dimension's official tasks)
    episode: int
    success: bool
    task_name: str | None = None  # the task's name (LIBERO's, or LIBERO-Plus's for an official task)

    @property
    def source(self) -> str:
        if self.dimension == "clean" or self.level == 0:
            return CLEAN
        return OFFICIAL if self.level is None else PROCEDURAL

    @property
    def key(self) -> tuple:
        return (self.suite, self.dimension, self.level, self.task, self.episode)

    def __post_init__(self) -> None:
        if self.dimension not in DIMENSIONS:
            raise ValueError(f"unknown perturbation dimension {self.dimension!r}; expected one of {list(DIMENSIONS)}")


class ResultLog:
    """Append-only JSON-lines log of finished episodes."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def read(self) -> list[EpisodeResult]:
        if not self.path.exists():
            return []
        results = []
        lines = self.path.read_text().splitlines()
        for number, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                results.append(EpisodeResult(**json.loads(line)))
            except (json.JSONDecodeError, TypeError) as error:
                if number == len(lines):  # a line cut short by a crash mid-write: that episode reruns
                    break
                raise ValueError(f"{self.path}:{number} is not an episode result ({error})") from None
        return results

    def done(self) -> set[tuple]:
        return {r.key for r in self.read()}

    def append(self, result: EpisodeResult) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        text = self.path.read_text() if self.path.exists() else ""
        if text and not text.endswith("\n"):
            # Drop the line a crash left unfinished (its episode was not recorded, so it reruns).
            with open(self.path, "r+") as f:
                f.truncate(len(text[: text.rfind("\n") + 1].encode()))
        with open(self.path, "a") as f:
            f.write(json.dumps(asdict(result)) + "\n")
            f.flush()
            os.fsync(f.fileno())


def success_table(results: list[EpisodeResult]) -> dict[str, float | None]:
    """Success rate (%) per column; LIBERO is level 0 of the clean runs, the others
    every level >= 1 of their dimension, Overall every perturbed episode. None: no episode."""
    by_dimension: dict[str, list[bool]] = defaultdict(list)
    for r in results:
        by_dimension["clean" if r.source == CLEAN else r.dimension].append(r.success)
    table: dict[str, float | None] = {}
    for column, dimension in COLUMNS:
        runs = by_dimension.get(dimension, [])
        table[column] = 100.0 * sum(runs) / len(runs) if runs else None
    perturbed = [s for d, runs in by_dimension.items() if d != "clean" for s in runs]
    table["Overall"] = 100.0 * sum(perturbed) / len(perturbed) if perturbed else None
    return table


def dimension_sources(results: list[EpisodeResult]) -> dict[str, dict[str, int]]:
    """Episodes per column and source: ``{"Camera": {"official LIBERO-Plus tasks": 40}, ...}``."""
    columns = dict((dimension, column) for column, dimension in COLUMNS)
    sources: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for r in results:
        sources[columns["clean" if r.source == CLEAN else r.dimension]][r.source] += 1
    return {column: dict(sources[column]) for column, _ in COLUMNS if column in sources}


def sources_note(sources: dict[str, dict[str, int]]) -> str:
    """One markdown line per source naming its columns, e.g. "- official LIBERO-Plus tasks: Camera, Noise"."""
    by_source: dict[str, list[str]] = defaultdict(list)
    for column, counts in sources.items():
        for source in counts:
            by_source[source].append(column)
    return "".join(f"- {source}: {', '.join(columns)}\n" for source, columns in by_source.items())


def markdown_table(rows: dict[str, dict[str, float | None]]) -> str:
    """``{method: success_table(...)}`` as a markdown table."""
    header = ["Method", *(c for c, _ in COLUMNS), "Overall"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, table in rows.items():
        cells = ["--" if table[c] is None else f"{table[c]:.2f}" for c in header[1:]]
        lines.append("| " + " | ".join([method, *cells]) + " |")
    return "\n".join(lines) + "\n"


def save_bar_plot(path: str | Path, rows: dict[str, dict[str, float | None]]) -> Path:
    """Grouped bars: one group per column, one bar per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = [*(c for c, _ in COLUMNS), "Overall"]
    width = 0.8 / max(len(rows), 1)
    fig, ax = plt.subplots(figsize=(10, 3.6))
    for i, (method, table) in enumerate(rows.items()):
        values = [table[c] if table[c] is not None else 0.0 for c in columns]
        ax.bar([x + i * width for x in range(len(columns))], values, width, label=method)
    ax.set_xticks([x + width * (len(rows) - 1) / 2 for x in range(len(columns))], columns)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def checkpoints_note(checkpoints: dict[str, dict | None]) -> str:
    """One markdown line per row naming the checkpoint it came from (a ``run.json`` record)."""
    lines = []
    for method, record in checkpoints.items():
        if record is None:
            lines.append(f"- {method}: checkpoint not recorded\n")
        else:
            lines.append(
                f"- {method}: `{record['checkpoint']}` (files {record['checkpoint_digest'][:12]}, "
                f"seed {record['seed']})\n"
            )
    return "".join(lines)


def write_tables(
    output_dir: str | Path,
    rows: dict[str, dict[str, float | None]],
    sources: dict[str, dict[str, int]] | None = None,
    checkpoints: dict[str, dict | None] | None = None,
) -> None:
    """table.md (with the sources and the rows' checkpoints under it), table.json and
    bars.png of the given rows, and sources.json when ``sources`` is given, each written atomically."""
    output_dir = Path(output_dir)
    text = markdown_table(rows)
    if sources:
        text += "\nEpisodes by source:\n" + sources_note(sources)
        atomic_write_bytes(output_dir / "sources.json", json.dumps(sources, indent=2).encode())
    if checkpoints:
        text += "\nCheckpoints:\n" + checkpoints_note(checkpoints)
    atomic_write_bytes(output_dir / "table.md", text.encode())
    atomic_write_bytes(output_dir / "table.json", json.dumps(rows, indent=2).encode())
    save_bar_plot(output_dir / "bars.png", rows)
