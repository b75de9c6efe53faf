"""The CPU study: what Gaussian distillation changes in a small FastWAM, measured.

    python eval/cpu_study.py --output_dir=outputs/cpu_study --report=docs/cpu_study.md

Every arm gets the same data, steps, seeds and model size; the settings are written
(``settings.json``) before anything runs and quoted by the report. Stages, each
resumable (a rerun skips what is finished, so the study can run in pieces):

1. record: a libero_object training set and held-out episodes with the scripted
   controller (simulator channels kept), and the held-out episodes again under each
   perturbation dimension and level, from the same init states and controller seeds;
2. precompute: the preprocessing pass with the simulator teacher on the training
   and held-out sets, with the direct 2D maps (the direct_2d arm's targets, and the
   depth probe's: the simulator's depth on the token grid);
3. train: ``lerobot-train`` of every arm and seed;
4. probe: a linear depth probe on frozen current-observation tokens (fitted on
   training episodes, scored on held-out ones) at every probed layer, a k-NN test of
   how the tokens separate the simulator's object classes, and t-SNE pictures;
5. open_loop: each policy's action-chunk error on the held-out episodes, clean and
   perturbed, against the recorded scripted actions;
6. closed_loop: ``eval/run_benchmark.py``'s runner on a few tasks, clean and perturbed;
7. report: the markdown report with its tables and figures.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from ..commands import parse_command, reported_user_errors
from ..config_errors import ConfigError
from .records import log_stage_time, read_json, write_json
from .report import write_report
from .settings import BASELINES, STAGES, StudyConfig, StudyPaths
from .stages.data import precompute, record
from .stages.evaluate import closed_loop, open_loop
from .stages.probe import probe
from .stages.train import train


def run_study(config: StudyConfig) -> Path:
    data = Path(config.data_dir).resolve() if config.data_dir else None
    paths = StudyPaths(Path(config.output_dir).resolve(), data)
    settings_path = paths.root / "settings.json"
    if settings_path.is_file() and (differ := differing(read_json(settings_path), config.settings())):
        raise ConfigError(
            f"{paths.root} holds a study with other settings ({', '.join(differ)}; see {settings_path}): "
            f"use another --output_dir or the same settings ({', '.join(WIDENING)} may only grow)"
        )
    data_settings = paths.data / "settings.json"
    if data_settings.is_file() and (differ := differing(read_json(data_settings), config.data_settings())):
        raise ConfigError(
            f"the recordings in {paths.data} were made with other data settings ({', '.join(differ)}; see "
            f"{data_settings}): pass those, or another --data_dir"
        )
    paths.results.mkdir(parents=True, exist_ok=True)
    write_json(settings_path, config.settings())
    write_json(data_settings, config.data_settings())
    stages = {
        "record": record,
        "precompute": precompute,
        "train": train,
        "probe": probe,
        "open_loop": open_loop,
        "closed_loop": closed_loop,
    }
    for number, stage in enumerate(STAGES, start=1):
        if stage not in config.stages:
            continue
        path = paths.result(stage)
        print(f"\n=== [{number}/{len(STAGES)}] {stage} ===", flush=True)
        if stage == "report":
            report = write_report(config, paths)
            print(f"wrote {report}")
            continue
        if stage_done(config, stage, path):
            print(f"done in an earlier run ({path})")
            continue
        start = time.perf_counter()
        result = stages[stage](config, paths)
        seconds = time.perf_counter() - start
        log_stage_time(paths, stage, seconds)
        write_json(path, {"seconds": seconds, **result})
    return Path(config.report)


# The stages whose results hold one entry per model ("<arm>_seed<seed>") under this key. Each
# model's own files are kept beside them, so a widened study runs them again on what is missing.
PER_MODEL_RESULTS = {"train": "losses", "probe": "models", "open_loop": "models", "closed_loop": "tables"}
# The settings that may grow between runs of one study: each adds models, changing none of those made.
WIDENING = ("arms", "seeds", "closed_loop_seeds")


# What a stage's result holds that its first versions did not: a result without it is made again on a
# rerun, which finds the recordings and every model's errors kept and computes only what is missing.
ADDED_SINCE = {
    "record": lambda result: "demonstrations" in result,
    "open_loop": lambda result: set(BASELINES) <= set(result.get("baselines", {})),
}


def stage_done(config: StudyConfig, stage: str, path: Path) -> bool:
    """Whether an earlier run left the stage's result at ``path`` for every model this run asks for."""
    if not path.is_file():
        return False
    result = read_json(path)
    if not ADDED_SINCE.get(stage, lambda _: True)(result):
        return False
    if stage not in PER_MODEL_RESULTS:
        return True
    seeds = config.closed_loop_seeds if stage == "closed_loop" else config.seeds
    wanted = {f"{arm}_seed{seed}" for arm in config.arms for seed in seeds}
    return wanted <= set(result[PER_MODEL_RESULTS[stage]])


def differing(recorded: dict, settings: dict) -> list[str]:
    """The settings whose values differ from those an earlier run recorded; one it did not
    record (a setting added since) counts as the default, which is what that run did. A widening
    setting that holds every value recorded (more arms or seeds) does not differ."""
    defaults = StudyConfig().settings()

    def differs(name: str, value) -> bool:
        before = recorded.get(name, defaults.get(name))
        return not set(before) <= set(value) if name in WIDENING else before != value

    return sorted(name for name, value in settings.items() if differs(name, value))


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.WARNING)
    with reported_user_errors("cpu_study"):
        config = parse_command("cpu_study", StudyConfig, argv)
        run_study(config)
