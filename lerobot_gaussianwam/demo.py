"""``lerobot-gaussianwam-demo`` (``make demo``): the main job end to end, offline.

    lerobot-gaussianwam-demo --output_dir=outputs/demo

Stages, each the package's or lerobot's own command line, run one after the other
with their output shown:

1. teacher: the Gaussian teacher fitted to a MuJoCo tabletop rendered here
   (``teacher.png``: images, depth, rendered depth, coverage, T_valid, features);
2. record: a small libero_object dataset with the scripted controller
   (``lerobot-gaussianwam-record``);
3. precompute: the preprocessing pass with the simulator teacher, for the tiny
   gaussianwam_fastwam's token layout, with its quality pictures;
4. train: ``lerobot-train --policy.type=gaussianwam_fastwam --policy.preset=tiny``;
5. export: the plain FastWAM (``lerobot-gaussianwam-export``);
6. evaluate: ``lerobot-eval`` on one clean and one perturbed LIBERO episode. It runs the
   trained checkpoint, which acts bitwise like its export: the tiny export is a plain
   ``fastwam`` whose small Wan components only this package builds
   (``tiny_wan_components``), and lerobot-eval would fetch the paper-size ones.

At the end it prints where everything went and the results table. ``--stages``
runs a subset (e.g. ``--stages=[teacher]`` for the teacher figure alone).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .commands import installed_command, parse_command, reported_user_errors, run_offline
from .config_errors import ConfigError, check_number, reported_config_errors
from .benchmark.results import EpisodeResult, markdown_table, success_table
from .files import atomic_write_bytes
from .policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import fastwam_layout
from .figures import save_teacher_figure
from .sim.mujoco_cameras import CameraRenderer
from .sim.tabletop import CAMERAS, make_tabletop
from .gaussian_field.config import FitConfig
from .gaussian_field.pipeline import GaussianTeacher, TeacherResult
from .gaussian_field.quality import QualityStats
from .teachers.sim import sim_teacher_inputs

RENAMED_FLAGS = {"teacher.": "fit."}  # former names, still taken
STAGES = ("teacher", "record", "precompute", "train", "export", "evaluate")
SUITE = "libero_object"
REPO_ID = "local/libero_demo"


@dataclass
class DemoConfig:
    """The method end to end on one LIBERO task, on a CPU: record, pass, figure, train, export, evaluate."""

    output_dir: Path = Path("outputs/demo")
    seed: int = 0  # places the tabletop's objects; seeds the recorder and training
    image_size: int = 224  # of the tabletop teacher figure
    fit: FitConfig = field(default_factory=FitConfig)  # the Gaussian field's fit (the figure's; the pass's too)
    stages: list[str] = field(default_factory=lambda: list(STAGES))
    episodes: int = 4  # recorded with the scripted controller
    episode_length: int = 40
    camera_size: int = 128  # the recorded and evaluated LIBERO cameras
    fit_steps: int = 50  # of the preprocessing pass (the figure's: --fit.optim.steps)
    train_steps: int = 40
    batch_size: int = 4
    eval_episode_length: int = 64
    perturbation: str = "camera"  # the perturbed episode's LIBERO-Plus dimension, at ``level``
    level: int = 3

    def __post_init__(self) -> None:
        unknown = [s for s in self.stages if s not in STAGES]
        if unknown:
            raise ConfigError(f"unknown demo stages {unknown}; choose from {list(STAGES)}")
        with reported_config_errors():
            for name in (
                "image_size",
                "episodes",
                "episode_length",
                "camera_size",
                "train_steps",
                "batch_size",
                "eval_episode_length",
            ):
                check_number(f"--{name}", getattr(self, name), low=1, integer=True)
            check_number("--fit_steps", self.fit_steps, low=0, integer=True)
            check_number("--seed", self.seed, low=0, integer=True)


# What the figure's run prints of its QualityStats summary, and how it labels it.
FIT_STATISTICS = {
    "fit_loss_initial": "L_fit initial",
    "fit_loss_final": "L_fit final",
    "geometry_fraction": "M_geo fraction",
    "valid_fraction": "T_valid fraction",
    "coverage_on_geometry": "coverage on M_geo",
    "coverage_off_geometry": "coverage off M_geo",
    "depth_rel_error_median": "depth rel. error (median)",
    "semantic_cosine_mean": "semantic cosine (mean)",
}


def fit_statistics(result: TeacherResult) -> dict[str, float]:
    stats = QualityStats()
    stats.add(result)
    summary = stats.summary()
    return {label: float("nan") if summary[key] is None else summary[key] for key, label in FIT_STATISTICS.items()}


def run_teacher_figure(config: DemoConfig) -> Path:
    """Fit the teacher to one tabletop scene and write ``teacher.png``."""
    model, data = make_tabletop(config.seed)
    with CameraRenderer(model, config.image_size, config.image_size) as renderer:
        views = renderer.render(data, CAMERAS)
    inputs = sim_teacher_inputs(views, config.fit.feature_dim, seed=config.seed)
    start = time.perf_counter()
    result = GaussianTeacher(config.fit)(**inputs)
    seconds = time.perf_counter() - start
    tokens = fastwam_layout([f"observation.images.{name}" for name in CAMERAS]).compose(result.targets)

    obs = result.observation
    path = save_teacher_figure(
        config.output_dir / "teacher.png",
        views.rgb,
        torch.where(obs.geo_valid, obs.depth, torch.nan)[0],
        result.rendered.depth[0],
        result.rendered.alpha[0],
        result.targets.valid[0],
        result.rendered.features[0],
        view_names=CAMERAS,
        title=f"Gaussian teacher, tabletop seed {config.seed}: "
        f"{int(result.field.num_valid[0])} Gaussians, {config.fit.optim.steps} fitting steps",
    )
    print(f"fitted {int(result.field.num_valid[0])} Gaussians to {len(CAMERAS)} views in {seconds:.2f} s")
    for name, value in fit_statistics(result).items():
        print(f"  {name:<28} {value:.4f}")
    grid = "x".join(map(str, tokens.valid.shape[1:]))
    print(f"  FastWAM token targets        {grid} (frames x h x w), {tokens.valid.float().mean().item():.2f} valid")
    print(f"wrote {path}")
    return path


class Paths:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.dataset = root / "libero_object_sim"
        self.cache = self.dataset / "gaussian_cache"
        self.train = root / "train"
        self.checkpoint = self.train / "checkpoints" / "last" / "pretrained_model"
        self.export = root / "fastwam"
        self.eval = root / "eval"
        self.table = root / "table.md"


def changed_flags(settings, defaults, prefix: str) -> list[str]:
    """``--prefix.field=value`` of each field of the dataclass ``settings`` (nested ones
    included) that differs from ``defaults``, as draccus parses them back."""
    flags = []
    for item in dataclasses.fields(settings):
        value, default = getattr(settings, item.name), getattr(defaults, item.name)
        if dataclasses.is_dataclass(value):
            flags += changed_flags(value, default, f"{prefix}.{item.name}")
        elif value != default:
            text = str(value).lower() if isinstance(value, bool) else str(value)
            flags.append(f"--{prefix}.{item.name}={text}")
    return flags


def pass_fit_flags(config: DemoConfig) -> list[str]:
    """The demo's fit settings as the pass's flags, with the pass's own fitting steps."""
    fit = dataclasses.replace(config.fit, optim=dataclasses.replace(config.fit.optim, steps=config.fit_steps))
    return changed_flags(fit, FitConfig(), "fit")


def stage_commands(config: DemoConfig, paths: Paths) -> dict[str, list[list[str]]]:
    """Each stage's command lines, as a user would type them."""
    policy = ["--policy.type=gaussianwam_fastwam", "--policy.preset=tiny"]
    env = [
        f"--env.task={SUITE}",
        "--env.task_ids=[0]",
        f"--env.episode_length={config.eval_episode_length}",
        f"--env.observation_height={config.camera_size}",
        f"--env.observation_width={config.camera_size}",
    ]
    evaluate = [
        installed_command("lerobot-eval"),
        f"--policy.path={paths.checkpoint}",
        "--policy.device=cpu",
        *env,
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--seed={config.seed}",
    ]
    return {
        "record": [
            [
                installed_command("lerobot-gaussianwam-record"),
                f"--env.task={SUITE}",
                "--env.task_ids=[0]",
                f"--num_episodes={config.episodes}",
                f"--episode_length={config.episode_length}",
                f"--image_size={config.camera_size}",
                f"--dataset.repo_id={REPO_ID}",
                f"--dataset.root={paths.dataset}",
                f"--seed={config.seed}",
            ]
        ],
        "precompute": [
            [
                installed_command("lerobot-gaussianwam-precompute"),
                f"--dataset.repo_id={REPO_ID}",
                f"--dataset.root={paths.dataset}",
                *policy,
                *pass_fit_flags(config),
                "--batch_size=8",
            ]
        ],
        "train": [
            [
                installed_command("lerobot-train"),
                *policy,
                f"--dataset.repo_id={REPO_ID}",
                f"--dataset.root={paths.dataset}",
                f"--steps={config.train_steps}",
                f"--batch_size={config.batch_size}",
                "--policy.device=cpu",
                "--policy.push_to_hub=false",
                f"--output_dir={paths.train}",
                f"--log_freq={max(1, config.train_steps // 10)}",
                f"--save_freq={config.train_steps}",
                "--num_workers=0",
                "--wandb.enable=false",
                f"--seed={config.seed}",
            ]
        ],
        "export": [
            [
                installed_command("lerobot-gaussianwam-export"),
                f"--policy.path={paths.checkpoint}",
                f"--output_dir={paths.export}",
            ]
        ],
        "evaluate": [
            [*evaluate, "--env.type=libero", f"--output_dir={paths.eval / 'clean'}"],
            [
                *evaluate,
                "--env.type=libero_perturbed",
                f"--env.perturbation={config.perturbation}",
                f"--env.level={config.level}",
                f"--output_dir={paths.eval / config.perturbation}",
            ],
        ],
    }


def results_table(config: DemoConfig, paths: Paths) -> str:
    """The table of the evaluated episodes, written to ``table.md``."""
    results = []
    for dimension, level in (("clean", 0), (config.perturbation, config.level)):
        overall = json.loads((paths.eval / dimension / "eval_info.json").read_text())["overall"]
        successes = round(overall["pc_success"] / 100 * overall["n_episodes"])
        results += [EpisodeResult(SUITE, dimension, level, 0, k, k < successes) for k in range(overall["n_episodes"])]
    table = markdown_table({"FastWAM + GaussianWAM (tiny, demo)": success_table(results)})
    atomic_write_bytes(paths.table, table.encode())
    return table


def run_pipeline(config: DemoConfig) -> dict[str, Path]:
    paths = Paths(Path(config.output_dir).resolve())
    paths.root.mkdir(parents=True, exist_ok=True)
    commands = stage_commands(config, paths)
    stages = [s for s in STAGES if s in config.stages]
    seconds = {}
    for number, stage in enumerate(stages, start=1):
        print(f"\n=== [{number}/{len(stages)}] {stage} ===", flush=True)
        start = time.perf_counter()
        if stage == "teacher":
            run_teacher_figure(config)
        else:
            for command in commands[stage]:
                run_offline(command, cwd=paths.root)
        seconds[stage] = time.perf_counter() - start
    outputs = {
        "teacher figure": paths.root / "teacher.png",
        "dataset": paths.dataset,
        "Gaussian cache and its quality pictures": paths.cache / "report",
        "trained checkpoint": paths.checkpoint,
        "exported plain FastWAM": paths.export,
        "evaluation": paths.eval,
    }
    print("\n=== done ===")
    for stage, value in seconds.items():
        print(f"  {stage:<12} {value:7.1f} s")
    if "evaluate" in stages:
        print(results_table(config, paths), end="")
        outputs["results table"] = paths.table
    for name, path in outputs.items():
        if path.exists():
            print(f"  {name:<40} {path}")
    return outputs


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors("lerobot-gaussianwam-demo"):
        config = parse_command("lerobot-gaussianwam-demo", DemoConfig, argv, renamed=RENAMED_FLAGS)
        run_pipeline(config)


if __name__ == "__main__":
    main()
