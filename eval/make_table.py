"""The paper's results table from evaluation logs.

    python eval/make_table.py --log "FastWAM=outputs/eval/fastwam/episodes.jsonl" \
        --log "FastWAM + GaussianWAM=outputs/eval/gaussianwam/episodes.jsonl" --output_dir=outputs/eval/table

writes table.md, table.json and bars.png (LIBERO, Camera, Robot, Lang., Light,
BG, Noise, Layout, Overall), from the per-episode logs an evaluation run appends to,
and sources.json: how many episodes of each column came from LIBERO-Plus's official
tasks and how many from the procedural wrappers, over all the logs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lerobot_gaussianwam.evaluation.results import (
    ResultLog,
    dimension_sources,
    markdown_table,
    success_table,
    write_tables,
)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", action="append", required=True, help="METHOD=path/to/episodes.jsonl (repeatable)")
    parser.add_argument("--output_dir", type=Path, required=True)
    args = parser.parse_args(argv)
    rows, everything = {}, []
    for item in args.log:
        method, sep, path = item.partition("=")
        if not sep:
            parser.error(f"--log takes METHOD=PATH, got {item!r}")
        results = ResultLog(path).read()
        rows[method] = success_table(results)
        everything += results
    write_tables(args.output_dir, rows, sources=dimension_sources(everything))
    print(markdown_table(rows), end="")
    print(f"wrote {args.output_dir}/table.md, table.json, sources.json, bars.png")


if __name__ == "__main__":
    main()
