"""The study's settings (fixed in ``settings.json`` before a run), its arms, and where its files go."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..benchmark.results import COLUMNS
from ..config_errors import ConfigError, check_device, check_number, reported_config_errors
from ..policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import PRESETS, video_expert_layers
from ..envs.perturbations import MAX_LEVEL

STAGES = ("record", "precompute", "train", "probe", "open_loop", "closed_loop", "report")


PERTURBED = tuple(d for _, d in COLUMNS if d != "clean")


REPO_ID = "local/cpu_study"
# The open loop's results on the clean held-out episodes shown other images: images_other_episode, images_blank.
RELIANCE_PREFIX = "images_"
# The open loop's result on as many training episodes as there are held-out ones: how well a policy fits them.
TRAINING_FIT = "training_episodes"
# The held-out errors of the predictor that plays the actions after the training frame of the nearest state
# (of the same task): what the state and task tell, without the images.
BLIND_BASELINE = "state_nearest"
# The held-out errors of playing the actions recorded from the same step of each training episode of the
# task: how far apart one task's demonstrations lie at one step, which is what a policy blind to what differs
# between scenes errs by, and about the most that seeing the scene can take off.
SCENE_BLIND_BASELINE = "same_step"
BASELINES = (BLIND_BASELINE, SCENE_BLIND_BASELINE)
# What the learning curve measures at each checkpoint before the last: the clean held-out error
# with each image source (the reliance) and the fit of training episodes, not the perturbed recordings.
CURVE_CONDITIONS = ("clean_0", f"{RELIANCE_PREFIX}other_episode", f"{RELIANCE_PREFIX}blank", TRAINING_FIT)


POLICY_TYPE = "--policy.type=gaussianwam_fastwam"
# The arms that differ only in lambda_g (all three terms together, at the paper's term weights):
# the dose of distillation. 0 is plain FastWAM, 1 the paper's GaussianWAM.
DOSES = {"fastwam": 0.0, "gaussianwam": 1.0, "lambda_10": 10.0, "lambda_100": 100.0}
# The flags that make each arm, on top of POLICY; every other setting is shared.
ARMS = {
    "fastwam": ["--policy.lambda_g=0"],
    "gaussianwam": [],
    "direct_2d": ["--policy.distill_mode=direct_2d"],
    "no_semantic": ["--policy.use_semantic_loss=false"],
    "no_depth": ["--policy.use_depth_loss=false"],
    "no_alpha": ["--policy.use_alpha_loss=false"],
    **{arm: [f"--policy.lambda_g={dose:g}"] for arm, dose in DOSES.items() if arm.startswith("lambda_")},
}
ARM_NAMES = {
    "fastwam": "FastWAM",
    "gaussianwam": "FastWAM + GaussianWAM",
    "direct_2d": "Direct 2D (sim teacher maps)",
    "no_semantic": "GaussianWAM w/o semantic",
    "no_depth": "GaussianWAM w/o depth",
    "no_alpha": "GaussianWAM w/o alpha",
    "lambda_10": "GaussianWAM, lambda_g 10",
    "lambda_100": "GaussianWAM, lambda_g 100",
}


@dataclass
class StudyConfig:
    """The CPU study: FastWAM with and without Gaussian distillation, measured on LIBERO."""

    output_dir: Path = Path("outputs/cpu_study")
    report: Path = Path("docs/cpu_study.md")  # its figures go to a folder of the same name
    stages: list[str] = field(default_factory=lambda: list(STAGES))
    # The recordings and their caches: <output_dir>/data by default, or those of an earlier
    # study with the same data settings (DATA_SETTINGS, checked against its settings.json).
    data_dir: Path | None = None
    # data: libero_object with the scripted controller
    suite: str = "libero_object"
    task_ids: list[int] = field(default_factory=lambda: [0, 1, 2, 3])
    train_episodes: int = 16  # init states 0 .. train_episodes-1, tasks in turn
    heldout_episodes: int = 2  # init states heldout_first_init_state .., tasks in turn
    heldout_first_init_state: int = 40
    episode_length: int = 48
    image_size: int = 128
    # every recording's scene under the layout perturbation at this level (objects shifted by up to
    # 1 cm x level and turned, distractors added), drawn anew each episode: where things are then
    # differs between episodes and only the images show it. 0: LIBERO's init states as they are.
    scene_layout_level: int = 0
    dimensions: list[str] = field(default_factory=lambda: list(PERTURBED))
    levels: list[int] = field(default_factory=lambda: [1, 3, 5])
    fit_steps: int = 50  # of the Gaussian field in the preprocessing pass
    # training: a FastWAM preset (tiny, small or full), the paper's lambdas and FastWAM's optimiser
    preset: str = "tiny"
    device: str = "cpu"  # where the policies train and are measured
    optimizer_lr: float | None = None  # AdamW's learning rate; None: the preset's (FastWAM's 1e-4, constant)
    # False trains FastWAM without its proprio token (lerobot's --policy.proprio_dim=null): the
    # policy then sees its images and task alone, so where the arm is, the images must tell
    proprio: bool = True
    use_amp: bool = False  # lerobot-train's bf16 autocast (--policy.use_amp), as FastWAM trains on GPUs
    num_workers: int = 0  # lerobot-train's data loader processes; 0 suits 2 CPU cores
    arms: list[str] = field(default_factory=lambda: ["fastwam", "gaussianwam", "direct_2d"])
    seeds: list[int] = field(default_factory=lambda: [0, 1])
    steps: int = 250
    batch_size: int = 4
    # lerobot-train's --save_freq: None saves the last step only; a step count also keeps the checkpoints
    # in between, on which the open loop measures each policy's learning curve (its error and reliance)
    save_freq: int | None = None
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
    # per task and dimension; to tell two arms' success apart by 20 points (two standard errors at
    # 50%), a cell needs about 50 episodes
    closed_loop_episodes: int = 1
    # episode k starts from init state closed_loop_first_init_state + k; the training episodes use
    # 0 .. train_episodes-1, so a first one at or past train_episodes rolls out in unseen scenes
    closed_loop_first_init_state: int = 0
    closed_loop_seeds: list[int] = field(default_factory=lambda: [0])  # which training seeds' policies run

    def __post_init__(self) -> None:
        def refuse(unknown, what, choices):
            if unknown:
                raise ConfigError(f"unknown {what} {unknown}; choose from {list(choices)}")

        refuse([s for s in self.stages if s not in STAGES], "stages", STAGES)
        refuse([self.preset] if self.preset not in PRESETS else [], "preset", PRESETS)
        refuse([a for a in self.arms if a not in ARMS], "arms", ARMS)
        refuse([d for d in self.dimensions if d not in PERTURBED], "dimensions", PERTURBED)
        refuse(
            [d for d in self.closed_loop_dimensions if d not in ("clean", *PERTURBED)],
            "closed-loop dimensions",
            ("clean", *PERTURBED),
        )
        if any(not 1 <= level <= MAX_LEVEL for level in [*self.levels, self.closed_loop_level]):
            raise ConfigError(f"perturbation levels are 1..{MAX_LEVEL}, got {self.levels} and {self.closed_loop_level}")
        if not 0 <= self.scene_layout_level <= MAX_LEVEL:
            raise ConfigError(f"--scene_layout_level must be in 0..{MAX_LEVEL}, got {self.scene_layout_level}")
        if self.scene_layout_level and (self.dimensions or "closed_loop" in self.stages):
            raise ConfigError(
                f"--scene_layout_level={self.scene_layout_level} records every episode under the layout "
                "perturbation, which the perturbed recordings and the closed loop's envs would not have: pass "
                "--dimensions=[] and stages without closed_loop"
            )
        refuse(
            [s for s in self.closed_loop_seeds if s not in self.seeds], "closed-loop seeds (not trained)", self.seeds
        )
        layers = video_expert_layers(self.preset)
        probed = self.probe_layers
        if "probe" in self.stages and not (
            probed and probed[-1] == layers and 1 <= min(probed) <= max(probed) <= layers
        ):
            raise ConfigError(
                f"--probe_layers={probed}: the probe's layers are 1..{layers} in the {self.preset} preset, the "
                f"last one given the distilled one ({layers}), which the report compares"
            )
        if self.heldout_episodes < 2:
            raise ConfigError(
                f"--heldout_episodes={self.heldout_episodes}: the study needs at least 2, since it measures "
                "each policy's reliance on vision by showing each held-out episode another one's images"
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
                "closed_loop_episodes",
            ):
                check_number(f"--{name}", getattr(self, name), low=1, integer=True)
            check_number("--num_workers", self.num_workers, low=0, integer=True)
            check_number("--closed_loop_first_init_state", self.closed_loop_first_init_state, low=0, integer=True)
            if self.save_freq is not None:
                check_number("--save_freq", self.save_freq, low=1, integer=True)
            check_number("--fit_steps", self.fit_steps, low=0, integer=True)
            check_number("--probe_ridge", self.probe_ridge, low=0)
            check_device("--device", self.device)
            if self.optimizer_lr is not None:
                check_number("--optimizer_lr", self.optimizer_lr, low=0, low_open=True)

    def settings(self) -> dict:
        """What the results depend on (not where they go or which stages run now)."""
        values = asdict(self)
        for name in ("output_dir", "report", "stages", "data_dir"):
            values.pop(name)
        return values

    def data_settings(self) -> dict:
        """What the recordings and their caches depend on."""
        return {name: getattr(self, name) for name in DATA_SETTINGS}

    def policy_flags(self) -> list[str]:
        flags = [POLICY_TYPE, f"--policy.preset={self.preset}"]
        flags += [f"--policy.optimizer_lr={self.optimizer_lr}"] if self.optimizer_lr is not None else []
        flags += [] if self.proprio else ["--policy.proprio_dim=null"]
        return flags + (["--policy.use_amp=true"] if self.use_amp else [])


DATA_SETTINGS = (
    "suite",
    "task_ids",
    "train_episodes",
    "heldout_episodes",
    "heldout_first_init_state",
    "episode_length",
    "image_size",
    "scene_layout_level",
    "dimensions",
    "levels",
    "fit_steps",
)


class StudyPaths:
    """Where everything of a study goes."""

    def __init__(self, root: Path, data: Path | None = None) -> None:
        self.root = root
        self.data = data or root / "data"
        self.train_data = self.data / "train"
        self.heldout = self.data / "heldout"
        self.runs = root / "train"
        self.results = root / "results"

    def perturbed(self, dimension: str, level: int) -> Path:
        return self.data / f"heldout_{dimension}_{level}"

    def run(self, arm: str, seed: int) -> Path:
        return self.runs / f"{arm}_seed{seed}"

    def checkpoint(self, arm: str, seed: int, step: str = "last") -> Path:
        """The policy lerobot-train saved last, or at ``step`` (its checkpoint folder's name)."""
        return self.run(arm, seed) / "checkpoints" / step / "pretrained_model"

    def result(self, stage: str, name: str = "") -> Path:
        return self.results / (f"{stage}_{name}.json" if name else f"{stage}.json")
