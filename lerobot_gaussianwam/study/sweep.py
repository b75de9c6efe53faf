"""Plain FastWAM's reliance on vision in each setting tried for a study whose base policy
uses its images.

    python eval/reliance_sweep.py --output_dir=outputs/reliance_sweep --report=docs/reliance_sweep.md

Each setting is one CPU-study run (``runner.run_study``) of the FastWAM arm alone: no
distillation, so no preprocessing pass, and one noise level recorded beside the clean
held-out episodes. Settings that record the same data share the first one's recordings
(``--data_dir``). Every run resumes where it stopped; the summary is written from the
runs' result files, with the settings that have none listed as not run.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from pathlib import Path

from ..commands import parse_command, reported_user_errors
from ..config_errors import ConfigError
from ..files import atomic_write_bytes
from .records import read_json
from .report import RELIES_AT, learning_curve_figure, learning_curve_section, logged, reliance, table
from .runner import run_study
from .settings import BLIND_BASELINE, SCENE_BLIND_BASELINE, TRAINING_FIT, StudyConfig


@dataclass(frozen=True)
class Setting:
    changes: dict  # StudyConfig fields that differ from the study's defaults
    data_from: str | None = None  # the setting whose recordings it shares (same data settings)
    note: str = ""  # what differs beyond the study's settings, for the summary


def layout5_small(steps: int, **changes) -> dict:
    """The small preset at 64 px and lr 5e-4 for ``steps``, every scene under the layout
    perturbation at level 5 (so no perturbed recordings), with ``changes``."""
    small = {"image_size": 64, "preset": "small", "optimizer_lr": 5e-4, "steps": steps}
    return {**small, **changes, "scene_layout_level": 5, "dimensions": []}


STANDARDIZED = "the VAE's latents standardized"


# In the order they were tried; each asks whether the base uses its images once it has
# trained longer (or faster: FastWAM's constant 1e-4 is a rate for 6 B parameters), sees
# smaller images, or is larger (and then fits its training episodes better).
SETTINGS = {
    "default_250": Setting({}),
    "default_1000": Setting({"steps": 1000}, data_from="default_250"),
    "lr_1e-3_1000": Setting({"optimizer_lr": 1e-3, "steps": 1000}, data_from="default_250"),
    "64px_1000": Setting({"image_size": 64, "steps": 1000}),
    # the small preset at 64 px costs what the tiny one does at 128 px (1.7 s a step on 2 cores)
    "64px_small_1000": Setting(
        {"image_size": 64, "preset": "small", "optimizer_lr": 5e-4, "steps": 1000}, data_from="64px_1000"
    ),
    # the same where every episode's layout is drawn anew (objects shifted by up to 5 cm and turned by
    # up to 30 degrees, 3 distractors): the scene, which only the images show, then varies
    "layout5_64px_small_1000": Setting(layout5_small(1000)),
    # the same trained 2.5 times as long, every 500 steps measured: does its error fall below the
    # image-blind predictor's, and does it then begin to use its images?
    "layout5_64px_small_2500": Setting(layout5_small(2500, save_freq=500), data_from="layout5_64px_small_1000"),
    # the 1000-step layout-randomised setting without the proprio token: what the state told the
    # policy (and the image-blind predictor), the images alone must now tell
    "layout5_64px_small_noproprio_1000": Setting(
        layout5_small(1000, save_freq=500, proprio=False), data_from="layout5_64px_small_1000"
    ),
    # From here on the tiny Wan VAE's latents are standardized (TINY_LATENTS_MEAN / _STD, as Wan2.2's
    # constants do for its VAE); every setting above saw them raw, within +-0.22 of 0 and spread by
    # 0.04-0.1 against the diffusion's unit noise. The last two settings again:
    "layout5_64px_small_noproprio_1000_std": Setting(
        layout5_small(1000, save_freq=500, proprio=False), data_from="layout5_64px_small_1000", note=STANDARDIZED
    ),
    "layout5_64px_small_1000_std": Setting(
        layout5_small(1000, save_freq=500), data_from="layout5_64px_small_1000", note=STANDARDIZED
    ),
    # the no-proprio setting trained twice as long: its error still fell at step 1000, 3 times the
    # same-step replay's; does it come near that, and does it then use what differs between scenes?
    "layout5_64px_small_noproprio_2000_std": Setting(
        layout5_small(2000, save_freq=500, proprio=False), data_from="layout5_64px_small_1000", note=STANDARDIZED
    ),
}
# The settings measured while the tiny VAE's latents were raw: run now, they would train another model
# under their names, so their rows are kept as measured and they are not run again.
MEASURED_RAW = tuple(list(SETTINGS)[: list(SETTINGS).index("layout5_64px_small_noproprio_1000_std")])
RUNNABLE = tuple(name for name in SETTINGS if name not in MEASURED_RAW)
NOT_RUN = "not run"  # a summary cell of a setting without results
CURVE_TITLE = "## Learning curve: "
HEADER = [
    "setting",
    "changes",
    "error, own images",
    "another episode's",
    "black",
    "reliance (another's)",
    "reliance (black)",
    "error, training episodes",
    "image-blind predictor",
    "final loss_action",
    "same-step replay",
]
# What every setting shares: the base arm, one seed, and one perturbed recording.
COMMON = {
    "arms": ["fastwam"],
    "seeds": [0],
    "stages": ["record", "train", "open_loop", "report"],
    "dimensions": ["noise"],
    "levels": [5],
}


@dataclass
class SweepConfig:
    output_dir: Path = Path("outputs/reliance_sweep")
    report: Path = Path("docs/reliance_sweep.md")
    settings: list[str] = field(default_factory=lambda: list(RUNNABLE))  # which to run now

    def __post_init__(self) -> None:
        unknown = [name for name in self.settings if name not in SETTINGS]
        if unknown:
            raise ConfigError(f"unknown settings {unknown}; choose from {list(SETTINGS)}")
        if raw := [name for name in self.settings if name in MEASURED_RAW]:
            raise ConfigError(
                f"settings {raw} were measured with the tiny VAE's raw latents, which it no longer has: their "
                f"rows stay as measured; choose from {list(RUNNABLE)}"
            )


def study_config(sweep: SweepConfig, name: str) -> StudyConfig:
    setting = SETTINGS[name]
    root = Path(sweep.output_dir) / name
    data = Path(sweep.output_dir) / setting.data_from / "data" if setting.data_from else None
    return StudyConfig(output_dir=root, report=root / "report.md", data_dir=data, **{**COMMON, **setting.changes})


def summary_row(sweep: SweepConfig, name: str) -> list[str]:
    config = study_config(sweep, name)
    setting = SETTINGS[name]
    changes = ", ".join(f"{k}={v}" for k, v in setting.changes.items()) or "the study's defaults"
    changes += f"; {setting.note}" if setting.note else ""
    path = Path(config.output_dir) / "results" / "open_loop.json"
    if not path.is_file():
        return [name, changes, *[NOT_RUN] * (len(HEADER) - 2)]
    open_loop = read_json(path)
    result = open_loop["models"]["fastwam_seed0"]
    errors = [statistics.fmean(result[key]) for key in ("clean_0", "images_other_episode", "images_blank")]
    fit = f"{statistics.fmean(result[TRAINING_FIT]):.3f}" if TRAINING_FIT in result else "--"
    baselines = open_loop.get("baselines", {})
    actions = logged(Path(config.output_dir) / "logs" / "train_fastwam_seed0.log", "loss_action")
    other, black = reliance(result, "other_episode"), reliance(result, "blank")
    return [
        name,
        changes,
        *(f"{e:.3f}" for e in errors),
        f"{other:.2f}",
        f"{black:.2f}",
        fit,
        mean_cell(baselines.get(BLIND_BASELINE)),
        mean_cell(actions[-3:]),
        mean_cell(baselines.get(SCENE_BLIND_BASELINE)),
    ]


def mean_cell(values: list[float] | None) -> str:
    """A summary cell: the mean of ``values``, or "--" where the run has none."""
    return f"{statistics.fmean(values):.3f}" if values else "--"


def earlier_results(report: Path) -> tuple[dict[str, list[str]], dict[str, str]]:
    """The measured summary rows (as cells) and learning-curve sections, by setting, that an
    earlier summary wrote in ``report``: a setting run elsewhere, or whose runs have since been
    cleaned, keeps what its runs measured."""
    if not report.is_file():
        return {}, {}
    text = report.read_text()
    rows = {}
    for line in text.split(CURVE_TITLE)[0].splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if line.startswith("| ") and cells[0] in SETTINGS and NOT_RUN not in cells:
            rows[cells[0]] = cells + ["--"] * (len(HEADER) - len(cells))  # a column added since it was written
    curves = {
        section.split("\n")[0]: CURVE_TITLE + section.rstrip("\n") + "\n" for section in text.split(CURVE_TITLE)[1:]
    }
    return rows, {name: section for name, section in curves.items() if name in SETTINGS}


def curve_section(sweep: SweepConfig, name: str) -> str:
    """The learning curve of a setting that kept checkpoints on the way, with its figure beside
    the summary; empty for one that did not, or has not been measured."""
    config = study_config(sweep, name)
    path = Path(config.output_dir) / "results" / "open_loop.json"
    open_loop = read_json(path) if path.is_file() else {}
    if "curves" not in open_loop:
        return ""
    figures = Path(sweep.report).with_suffix("")
    figure = learning_curve_figure(config, open_loop, figures / f"{name}_curve.png")
    return learning_curve_section(config, open_loop, Path(figures.name) / figure.name, f"Learning curve: {name}")


def write_summary(sweep: SweepConfig) -> Path:
    report = Path(sweep.report)
    kept_rows, kept_curves = earlier_results(report)
    rows = [row if (row := summary_row(sweep, name))[2] != NOT_RUN else kept_rows.get(name, row) for name in SETTINGS]
    curves = [curve_section(sweep, name) or kept_curves.get(name, "") for name in SETTINGS]
    common = ", ".join(f"{k}={v}" for k, v in COMMON.items() if k != "stages")
    text = (
        "# Does plain FastWAM use its images? Settings tried\n\n"
        "Generated by `python eval/reliance_sweep.py` from its runs; every number as measured on the 2-core CPU. "
        f"Each setting is one CPU study ({common}; the other settings are the study's defaults unless changed), "
        "its report in the setting's output folder. Reliance is the open-loop action error on the clean held-out "
        "episodes with another held-out episode's images (or black ones) over that with their own; a policy that "
        f"uses its images has a reliance of {RELIES_AT:.2f} or more. The error on training episodes is the same "
        "measure on as many training episodes as there are held-out ones, with their own images; the image-blind "
        "predictor plays the actions recorded after the training frame of the same task with the nearest state, "
        "on the held-out frames; the same-step replay plays the actions recorded from the same step of each "
        "training episode of the task (mean error over them), which is what a policy blind to what differs "
        "between scenes errs by, and about the most that seeing the scene can take off its error. "
        "loss_action is lerobot-train's logged action loss, mean of the last three logs. A setting whose runs are "
        "not in the output folder keeps the row (and learning curve) an earlier summary wrote from its runs.\n\n"
        + table(HEADER, rows)
        + "".join(f"\n{curve}" for curve in curves if curve)
    )
    atomic_write_bytes(report, text.encode())
    return report


def run_sweep(sweep: SweepConfig) -> Path:
    for name in sweep.settings:
        print(f"\n##### setting {name} #####", flush=True)
        run_study(study_config(sweep, name))
    return write_summary(sweep)


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors("reliance_sweep"):
        print(f"wrote {run_sweep(parse_command('reliance_sweep', SweepConfig, argv))}")
