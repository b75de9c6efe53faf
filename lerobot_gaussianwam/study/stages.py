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

import json
import logging
import re
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from ..commands import PolicyPath, installed_command, parse_command, reported_user_errors, run_offline
from ..config_errors import ConfigError, check_number, reported_config_errors
from ..envs.perturbations import MAX_LEVEL
from ..files import atomic_write_bytes
from ..benchmark.results import COLUMNS

STAGES = ("record", "precompute", "train", "probe", "open_loop", "closed_loop", "report")
PERTURBED = tuple(d for _, d in COLUMNS if d != "clean")
REPO_ID = "local/cpu_study"
POLICY = ["--policy.type=gaussianwam_fastwam", "--policy.preset=tiny"]
# The flags that make each arm, on top of POLICY; every other setting is shared.
ARMS = {
    "fastwam": ["--policy.lambda_g=0"],
    "gaussianwam": [],
    "direct_2d": ["--policy.distill_mode=direct_2d"],
    "no_semantic": ["--policy.use_semantic_loss=false"],
    "no_depth": ["--policy.use_depth_loss=false"],
    "no_alpha": ["--policy.use_alpha_loss=false"],
}
ARM_NAMES = {
    "fastwam": "FastWAM",
    "gaussianwam": "FastWAM + GaussianWAM",
    "direct_2d": "Direct 2D (sim teacher maps)",
    "no_semantic": "GaussianWAM w/o semantic",
    "no_depth": "GaussianWAM w/o depth",
    "no_alpha": "GaussianWAM w/o alpha",
}


@dataclass
class StudyConfig:
    """The CPU study: FastWAM with and without Gaussian distillation, measured on LIBERO."""

    output_dir: Path = Path("outputs/cpu_study")
    report: Path = Path("docs/cpu_study.md")  # its figures go to a folder of the same name
    stages: list[str] = field(default_factory=lambda: list(STAGES))
    # data: libero_object with the scripted controller
    suite: str = "libero_object"
    task_ids: list[int] = field(default_factory=lambda: [0, 1, 2, 3])
    train_episodes: int = 16  # init states 0 .. train_episodes-1, tasks in turn
    heldout_episodes: int = 2  # init states heldout_first_init_state .., tasks in turn
    heldout_first_init_state: int = 40
    episode_length: int = 48
    image_size: int = 128
    dimensions: list[str] = field(default_factory=lambda: list(PERTURBED))
    levels: list[int] = field(default_factory=lambda: [1, 3, 5])
    fit_steps: int = 50  # of the Gaussian field in the preprocessing pass
    # training: the tiny FastWAM preset, the paper's lambdas and FastWAM's optimiser
    arms: list[str] = field(default_factory=lambda: ["fastwam", "gaussianwam", "direct_2d"])
    seeds: list[int] = field(default_factory=lambda: [0, 1])
    steps: int = 250
    batch_size: int = 4
    # analyses
    probe_layers: list[int] = field(default_factory=lambda: [1, 2])  # 1-based; the tiny video expert has 2
    probe_train_stride: int = 4  # every k-th training frame feeds the probe
    probe_heldout_stride: int = 2  # every k-th held-out frame is scored
    probe_ridge: float = 1e-2
    tsne_tokens: int = 1500
    open_loop_stride: int = 4
    closed_loop_task_ids: list[int] = field(default_factory=lambda: [0, 1, 2])
    # clean and one perturbation by default, for the study's ~90-minute budget (a cell costs ~20-30 s);
    # the other dimensions are a flag away
    closed_loop_dimensions: list[str] = field(default_factory=lambda: ["clean", "camera"])
    closed_loop_level: int = 3
    closed_loop_episode_length: int = 96
    closed_loop_seeds: list[int] = field(default_factory=lambda: [0])  # which training seeds' policies run

    def __post_init__(self) -> None:
        def refuse(unknown, what, choices):
            if unknown:
                raise ConfigError(f"unknown {what} {unknown}; choose from {list(choices)}")

        refuse([s for s in self.stages if s not in STAGES], "stages", STAGES)
        refuse([a for a in self.arms if a not in ARMS], "arms", ARMS)
        refuse([d for d in self.dimensions if d not in PERTURBED], "dimensions", PERTURBED)
        refuse(
            [d for d in self.closed_loop_dimensions if d not in ("clean", *PERTURBED)],
            "closed-loop dimensions",
            ("clean", *PERTURBED),
        )
        if any(not 1 <= level <= MAX_LEVEL for level in [*self.levels, self.closed_loop_level]):
            raise ConfigError(f"perturbation levels are 1..{MAX_LEVEL}, got {self.levels} and {self.closed_loop_level}")
        refuse(
            [s for s in self.closed_loop_seeds if s not in self.seeds], "closed-loop seeds (not trained)", self.seeds
        )
        if self.heldout_first_init_state < self.train_episodes:
            raise ConfigError(
                f"held-out init states start at {self.heldout_first_init_state}, inside the "
                f"{self.train_episodes} training ones"
            )
        with reported_config_errors():
            for name in (
                "train_episodes",
                "heldout_episodes",
                "episode_length",
                "image_size",
                "steps",
                "batch_size",
                "probe_train_stride",
                "probe_heldout_stride",
                "tsne_tokens",
                "open_loop_stride",
                "closed_loop_episode_length",
            ):
                check_number(f"--{name}", getattr(self, name), low=1, integer=True)
            check_number("--fit_steps", self.fit_steps, low=0, integer=True)
            check_number("--probe_ridge", self.probe_ridge, low=0)

    def settings(self) -> dict:
        """What the results depend on (not where they go or which stages run now)."""
        values = asdict(self)
        for name in ("output_dir", "report", "stages"):
            values.pop(name)
        return values


class Layout:
    """Where everything of a study goes."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.data = root / "data"
        self.train_data = self.data / "train"
        self.heldout = self.data / "heldout"
        self.runs = root / "train"
        self.results = root / "results"

    def perturbed(self, dimension: str, level: int) -> Path:
        return self.data / f"heldout_{dimension}_{level}"

    def run(self, arm: str, seed: int) -> Path:
        return self.runs / f"{arm}_seed{seed}"

    def checkpoint(self, arm: str, seed: int) -> Path:
        return self.run(arm, seed) / "checkpoints" / "last" / "pretrained_model"

    def result(self, stage: str, name: str = "") -> Path:
        return self.results / (f"{stage}_{name}.json" if name else f"{stage}.json")


def write_json(path: Path, value) -> None:
    atomic_write_bytes(path, (json.dumps(value, indent=1) + "\n").encode())


def read_json(path: Path):
    return json.loads(path.read_text())


# ----------------------------------------------------------------------------- 1. record


def record(config: StudyConfig, paths: Layout) -> dict:
    from ..sim.libero_recorder import LiberoDatasetArgs, LiberoRecordConfig, RecordEnvArgs, record_libero_dataset

    def one(target: Path, episodes: int, first_init_state: int, **kwargs) -> None:
        if target.is_dir():
            return  # recorded by an earlier run: the recorder renames a dataset into place when complete
        print(f"recording {target.name}", flush=True)
        record_libero_dataset(
            LiberoRecordConfig(
                env=RecordEnvArgs(task=config.suite, task_ids=list(config.task_ids)),
                num_episodes=episodes,
                episode_length=config.episode_length,
                dataset=LiberoDatasetArgs(repo_id=REPO_ID, root=target),
                image_size=config.image_size,
                first_init_state=first_init_state,
                **kwargs,
            )
        )

    one(paths.train_data, config.train_episodes, 0)
    one(paths.heldout, config.heldout_episodes, config.heldout_first_init_state)
    for dimension in config.dimensions:
        for level in config.levels:
            one(
                paths.perturbed(dimension, level),
                config.heldout_episodes,
                config.heldout_first_init_state,
                perturbation=dimension,
                level=level,
                sim_channels=False,
            )
    return {"datasets": 2 + len(config.dimensions) * len(config.levels)}


# ----------------------------------------------------------------------------- 2. precompute


def precompute(config: StudyConfig, paths: Layout) -> dict:
    for name, root in (("train", paths.train_data), ("heldout", paths.heldout)):
        if (root / "gaussian_cache" / "manifest.json").is_file():
            continue
        run_offline(
            [
                installed_command("lerobot-gaussianwam-precompute"),
                f"--dataset.repo_id={REPO_ID}",
                f"--dataset.root={root}",
                *POLICY,
                "--direct_2d=true",
                f"--fit.optim.steps={config.fit_steps}",
                "--batch_size=16",
                "--report_frames=2",
            ],
            log=paths.root / "logs" / f"precompute_{name}.log",
        )
    return {}


# ----------------------------------------------------------------------------- 3. train


def train(config: StudyConfig, paths: Layout) -> dict:
    losses = {}
    for arm in config.arms:
        for seed in config.seeds:
            name = f"{arm}_seed{seed}"
            log = paths.root / "logs" / f"train_{name}.log"
            if not (paths.checkpoint(arm, seed) / "model.safetensors").is_file():
                shutil.rmtree(paths.run(arm, seed), ignore_errors=True)  # an interrupted run starts again
                run_offline(
                    [
                        installed_command("lerobot-train"),
                        *POLICY,
                        *ARMS[arm],
                        f"--dataset.repo_id={REPO_ID}",
                        f"--dataset.root={paths.train_data}",
                        f"--steps={config.steps}",
                        f"--batch_size={config.batch_size}",
                        "--policy.device=cpu",
                        "--policy.push_to_hub=false",
                        f"--output_dir={paths.run(arm, seed)}",
                        f"--log_freq={max(1, config.steps // 20)}",
                        f"--save_freq={config.steps}",
                        "--num_workers=0",
                        "--wandb.enable=false",
                        f"--seed={seed}",
                    ],
                    log=log,
                )
            losses[name] = logged_losses(log.read_text())
    return {"losses": losses}


def logged_losses(text: str) -> list[float]:
    """The training losses lerobot-train logged (``loss:0.123``), in order."""
    return [float(v) for v in re.findall(r"\bloss:([0-9.eE+-]+)", text)]


# ----------------------------------------------------------------------------- loading


def load_policy(checkpoint: Path):
    """A trained policy and its processors, as lerobot-eval loads them, without the training
    targets step (the analyses read other datasets than the one the cache is of)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies import make_pre_post_processors
    from lerobot.policies.factory import get_policy_class

    from ..distillation.processor import without_targets_step

    policy_cfg = PreTrainedConfig.from_pretrained(checkpoint)
    policy_cfg.pretrained_path = checkpoint
    policy = get_policy_class(policy_cfg.type).from_pretrained(checkpoint).eval()
    preprocessor, postprocessor = make_pre_post_processors(policy_cfg=policy_cfg, pretrained_path=str(checkpoint))
    return policy, without_targets_step(preprocessor), postprocessor


def load_dataset(root: Path, policy_cfg=None):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    delta = None
    if policy_cfg is not None:
        delta = resolve_delta_timestamps(policy_cfg, LeRobotDatasetMetadata(REPO_ID, root=root))
    return LeRobotDataset(REPO_ID, root=root, delta_timestamps=delta)


# ----------------------------------------------------------------------------- 4. probe


def body_class(body: str) -> str:
    """The object class of a MuJoCo body of a LIBERO scene: the robot, the table, the
    room, or the object's name without its instance number."""
    if body.startswith(("robot0", "gripper0", "mount0")):
        return "robot"
    if "table" in body:
        return "table"
    if body in ("", "world") or any(word in body for word in ("floor", "wall")):
        return "room"
    return re.sub(r"(_\d+)?(_main)?$", "", body)


def class_maps(root: Path, indices: list[int], cameras: list[str], vocabulary: list[str]) -> torch.Tensor:
    """Per-pixel class ids [B, V, H, W] of frames ``indices`` from the simulator channels,
    in the stored images' frame, -1 where nothing is."""
    from ..image_frame import CAMERA, convert
    from ..sim_channels import SimChannels, episode_geom_bodies

    channels = SimChannels(root)
    segmentation = channels.batch(indices, cameras)["segmentation"].long()  # [B, V, H, W] geom ids
    episodes = load_dataset(root).hf_dataset["episode_index"]
    out = torch.full_like(segmentation, -1)
    lookup: dict[int, torch.Tensor] = {}
    for row, index in enumerate(indices):
        episode = int(episodes[index])
        if episode not in lookup:
            lookup[episode] = torch.tensor(
                [vocabulary.index(body_class(b)) for b in episode_geom_bodies(root, episode)]
            )
        geoms = segmentation[row]
        out[row] = torch.where(geoms >= 0, lookup[episode][geoms.clamp_min(0)], -1)
    return convert(out, CAMERA, channels.image_frame)  # the channels are of their cameras


def class_vocabulary(roots: list[Path]) -> list[str]:
    from ..sim_channels import SIM_CHANNELS_DIR, episode_geom_bodies

    names = set()
    for root in roots:
        for path in sorted((root / SIM_CHANNELS_DIR).glob("episode_*.safetensors")):
            names |= {body_class(b) for b in episode_geom_bodies(root, int(path.stem.split("_")[1]))}
    return sorted(names)


def token_features(
    policy, preprocessor, dataset, indices: list[int], layers: list[int], batch_size: int = 8
) -> dict[int, torch.Tensor]:
    """Current-observation tokens [N, frames, h, w, D] of the frames ``indices`` per layer (0-based)."""
    from torch.utils.data import default_collate

    from .probes import capture_observation_tokens

    parts: dict[int, list[torch.Tensor]] = {layer: [] for layer in layers}
    torch.manual_seed(0)
    for first in range(0, len(indices), batch_size):
        batch = preprocessor(default_collate([dataset[i] for i in indices[first : first + batch_size]]))
        for layer, tokens in capture_observation_tokens(policy, batch, layers).items():
            parts[layer].append(tokens)
    return {layer: torch.cat(chunks) for layer, chunks in parts.items()}


def probe_sets(config: StudyConfig, paths: Layout) -> dict[str, tuple[Path, int]]:
    """The probe's two sets: (dataset root, frame stride) of the training and held-out frames."""
    return {
        "train": (paths.train_data, config.probe_train_stride),
        "heldout": (paths.heldout, config.probe_heldout_stride),
    }


def probe_targets(config: StudyConfig, paths: Layout, layout, vocabulary: list[str]) -> dict[str, tuple]:
    """What the probe scores tokens against, per set: the frame indices, the simulator's depth on
    the token grid and where it is valid (the direct 2D maps of the set's cache), and each token's
    object class. The same for every model, so computed once."""
    from ..cache import GaussianCache
    from .probes import token_classes

    targets = {}
    for name, (root, stride) in probe_sets(config, paths).items():
        indices = list(range(0, load_dataset(root).num_frames, stride))
        direct = GaussianCache(root / "gaussian_cache").lookup(torch.tensor(indices), direct=True)
        classes = token_classes(class_maps(root, indices, list(layout.cameras), vocabulary), layout, len(vocabulary))
        targets[name] = (indices, direct["depth"], direct["valid"] & (direct["depth"] > 0), classes)
    return targets


def probe_one(config: StudyConfig, paths: Layout, arm: str, seed: int, vocabulary: list[str], shared: dict) -> dict:
    """One model's probe scores. ``shared`` keeps what every model's probe reads the same
    (the targets, the datasets with the policy's frame offsets) across calls."""
    from .probes import balanced_subsample, depth_probe, knn_accuracy

    policy, preprocessor, _ = load_policy(paths.checkpoint(arm, seed))
    if "targets" not in shared:
        shared["targets"] = probe_targets(config, paths, policy.config.token_layout, vocabulary)
        shared["datasets"] = {
            name: load_dataset(root, policy.config) for name, (root, _) in probe_sets(config, paths).items()
        }
    layers = [layer - 1 for layer in config.probe_layers]
    sets = {}
    for name, (indices, depth, valid, classes) in shared["targets"].items():
        tokens = token_features(policy, preprocessor, shared["datasets"][name], indices, layers)
        sets[name] = (tokens, depth, valid, classes)
    result = {"layers": {}}
    for layer in layers:
        (train_tokens, train_depth, train_valid, train_classes) = sets["train"]
        (test_tokens, test_depth, test_valid, test_classes) = sets["heldout"]
        d = train_tokens[layer].shape[-1]
        scores = depth_probe(
            train_tokens[layer][train_valid].reshape(-1, d),
            train_depth[train_valid],
            test_tokens[layer][test_valid].reshape(-1, d),
            test_depth[test_valid],
            config.probe_ridge,
        )
        has_train, has_test = train_classes >= 0, test_classes >= 0
        scores["knn_class_accuracy"] = knn_accuracy(
            train_tokens[layer][has_train],
            train_classes[has_train],
            test_tokens[layer][has_test],
            test_classes[has_test],
        )
        scores["tokens"] = {"train": int(train_valid.sum()), "heldout": int(test_valid.sum())}
        result["layers"][str(layer + 1)] = scores
    # The held-out tokens of the last probed layer for the t-SNE picture: a fixed subsample.
    last = layers[-1]
    test_tokens, test_classes = sets["heldout"][0][last], sets["heldout"][3]
    keep = test_classes >= 0
    flat_tokens, flat_classes = test_tokens[keep], test_classes[keep]
    chosen = balanced_subsample(flat_classes, config.tsne_tokens)
    torch.save(
        {"tokens": flat_tokens[chosen], "classes": flat_classes[chosen], "layer": last + 1},
        paths.results / f"tokens_{arm}_seed{seed}.pt",
    )
    return result


def probe(config: StudyConfig, paths: Layout) -> dict:
    vocabulary = class_vocabulary([paths.train_data, paths.heldout])
    results, shared = {}, {}
    for arm in config.arms:
        for seed in config.seeds:
            path = paths.result("probe", f"{arm}_seed{seed}")
            if not path.is_file():
                print(f"probing {arm} seed {seed}", flush=True)
                write_json(path, probe_one(config, paths, arm, seed, vocabulary, shared))
            results[f"{arm}_seed{seed}"] = read_json(path)
    return {"vocabulary": vocabulary, "models": results}


# ----------------------------------------------------------------------------- 5. open loop


def conditions(config: StudyConfig) -> list[tuple[str, int]]:
    return [("clean", 0), *((d, level) for d in config.dimensions for level in config.levels)]


def open_loop(config: StudyConfig, paths: Layout) -> dict:
    from .open_loop import open_loop_errors

    results, datasets = {}, {}  # each recording loaded once for every model
    for arm in config.arms:
        for seed in config.seeds:
            path = paths.result("open_loop", f"{arm}_seed{seed}")
            done = read_json(path) if path.is_file() else {}
            todo = [(d, level) for d, level in conditions(config) if f"{d}_{level}" not in done]
            if todo:
                print(f"open loop: {arm} seed {seed}, {len(todo)} recordings", flush=True)
                policy, preprocessor, postprocessor = load_policy(paths.checkpoint(arm, seed))
                for dimension, level in todo:
                    root = paths.heldout if dimension == "clean" else paths.perturbed(dimension, level)
                    if root not in datasets:
                        datasets[root] = load_dataset(root)
                    errors = open_loop_errors(
                        policy, preprocessor, postprocessor, datasets[root], config.open_loop_stride, seed=seed
                    )
                    done[f"{dimension}_{level}"] = [e.error for e in errors]
                    write_json(path, done)  # after every recording: an interrupted run keeps them
            results[f"{arm}_seed{seed}"] = done
    return {"models": results}


# ----------------------------------------------------------------------------- 6. closed loop


def closed_loop(config: StudyConfig, paths: Layout) -> dict:
    from ..benchmark.runner import BenchmarkConfig, run_benchmark

    tables = {}
    for arm in config.arms:
        for seed in config.closed_loop_seeds:
            name = f"{arm}_seed{seed}"
            summary = run_benchmark(
                BenchmarkConfig(
                    policy=PolicyPath(paths.checkpoint(arm, seed)),
                    suites=[config.suite],
                    dimensions=config.closed_loop_dimensions,
                    levels=[config.closed_loop_level],
                    task_ids=config.closed_loop_task_ids,
                    n_episodes=1,
                    episode_length=config.closed_loop_episode_length,
                    observation_size=config.image_size,
                    output_dir=paths.root / "closed_loop" / name,
                    method=ARM_NAMES[arm],
                )
            )
            tables[name] = summary["table"]
    return {"tables": tables}


# ----------------------------------------------------------------------------- 7. report


def log_stage_time(paths: Layout, stage: str, seconds: float) -> None:
    """Append one run of a stage to ``logs/stage_times.jsonl``: a stage resumed after an
    interruption, or rerun after widening the study, counts every run that did work."""
    log = paths.root / "logs" / "stage_times.jsonl"
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as file:  # one short line per write: a crash loses at most that line
        file.write(json.dumps({"stage": stage, "seconds": round(seconds, 1)}) + "\n")


def stage_times(paths: Layout) -> dict[str, float]:
    """Seconds per stage, summed over the runs in ``logs/stage_times.jsonl``."""
    log = paths.root / "logs" / "stage_times.jsonl"
    totals: dict[str, float] = {}
    for line in log.read_text().splitlines() if log.is_file() else []:
        entry = json.loads(line)
        totals[entry["stage"]] = totals.get(entry["stage"], 0.0) + entry["seconds"]
    return totals


def run_study(config: StudyConfig) -> Path:
    from .report import write_report

    paths = Layout(Path(config.output_dir).resolve())
    paths.results.mkdir(parents=True, exist_ok=True)
    settings_path = paths.root / "settings.json"
    if settings_path.is_file() and read_json(settings_path) != config.settings():
        raise ConfigError(
            f"{paths.root} holds a study with other settings ({settings_path}); "
            "use another --output_dir or the same settings"
        )
    write_json(settings_path, config.settings())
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
        if path.is_file():
            print(f"done in an earlier run ({path})")
            continue
        start = time.perf_counter()
        result = stages[stage](config, paths)
        seconds = time.perf_counter() - start
        log_stage_time(paths, stage, seconds)
        write_json(path, {"seconds": seconds, **result})
    return Path(config.report)


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.WARNING)
    with reported_user_errors("cpu_study"):
        config = parse_command("cpu_study", StudyConfig, argv)
        run_study(config)
