"""The paper's results table from evaluation logs.

    python eval/make_table.py --output_dir=outputs/eval/table \
        --logs='{"FastWAM": outputs/eval/fastwam/episodes.jsonl, "FastWAM + GaussianWAM": outputs/eval/gaussianwam/episodes.jsonl}'

writes table.md, table.json and bars.png (LIBERO, Camera, Robot, Lang., Light,
BG, Noise, Layout, Overall), one row per method in the order given, from the
per-episode logs an evaluation run appends to, and sources.json: how many episodes
of each column came from LIBERO-Plus's official tasks and how many from the
procedural wrappers, over all the logs. table.md names the checkpoint of each row
(from the ``run.json`` the benchmark runner writes beside its log).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path


from lerobot_gaussianwam.commands import parse_command, reported_user_errors
from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.benchmark.results import (
    ResultLog,
    dimension_sources,
    markdown_table,
    success_table,
    write_tables,
)
from lerobot_gaussianwam.benchmark.runner import RUN_RECORD


@dataclass
class MakeTableConfig:
    logs: dict[str, str] = field(default_factory=dict)  # method (the row name) -> its episodes.jsonl
    output_dir: Path = Path("outputs/eval/table")

    def __post_init__(self) -> None:
        if not self.logs:
            raise ConfigError("--logs names no log: pass --logs='{METHOD: path/to/episodes.jsonl, ...}'")
        missing = [path for path in self.logs.values() if not Path(path).is_file()]
        if missing:
            raise ConfigError(f"no episode log at {missing}")


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors("make_table"):
        config = parse_command("make_table", MakeTableConfig, argv)
    rows, everything, checkpoints = {}, [], {}
    for method, path in config.logs.items():
        results = ResultLog(path).read()
        rows[method] = success_table(results)
        everything += results
        record = Path(path).parent / RUN_RECORD  # written beside its log by the benchmark runner
        checkpoints[method] = json.loads(record.read_text()) if record.is_file() else None
    write_tables(config.output_dir, rows, sources=dimension_sources(everything), checkpoints=checkpoints)
    print(markdown_table(rows), end="")
    print(f"wrote {config.output_dir}/table.md, table.json, sources.json, bars.png")


if __name__ == "__main__":
    main()
