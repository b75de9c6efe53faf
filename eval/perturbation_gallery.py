"""A picture of the LIBERO-Plus dimensions: the agentview image, clean and under each wrapper.

    python eval/perturbation_gallery.py --level=3 --output=docs/perturbations.png

Images are shown as a policy receives them (after lerobot's LiberoProcessorStep turn);
the language dimension prints its paraphrase instead.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import lerobot_gaussianwam  # noqa: F401  (LIBERO offline set-up)
from lerobot_gaussianwam.commands import parse_command, reported_user_errors
from lerobot_gaussianwam.config_errors import ConfigError, check_number, reported_config_errors
from lerobot_gaussianwam.envs.libero_setup import SUITES
from lerobot_gaussianwam.envs.perturbations import MAX_LEVEL, PERTURBATIONS, perturb
from lerobot_gaussianwam.figures import save_figure

COMMAND = "perturbation_gallery"


@dataclass
class GalleryConfig:
    """A picture of the LIBERO-Plus dimensions: the agentview image, clean and under each wrapper."""

    suite: str = "libero_object"
    task_id: int = 0
    level: int = 3  # of every dimension, 1..5
    seed: int = 0
    size: int = 192  # the camera's pixels, square
    output: Path = Path("docs/perturbations.png")

    def __post_init__(self) -> None:
        if self.suite not in SUITES:
            raise ConfigError(f"--suite={self.suite!r} is not one of {list(SUITES)}")
        with reported_config_errors():
            check_number("--level", self.level, low=1, high=MAX_LEVEL, integer=True)
            check_number("--task_id", self.task_id, low=0, integer=True)
            check_number("--size", self.size, low=1, integer=True)


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors(COMMAND):
        write_gallery(parse_command(COMMAND, GalleryConfig, argv))


def write_gallery(args: GalleryConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from lerobot.envs.libero import LiberoEnv

    from lerobot_gaussianwam.lerobot_internals import libero_suite, set_libero_init_state_id

    env = LiberoEnv(
        libero_suite(args.suite),
        args.task_id,
        args.suite,
        obs_type="pixels_agent_pos",
        observation_width=args.size,
        observation_height=args.size,
        hard_reset=False,
    )
    env.reset(seed=args.seed)  # the first soft reset settles differently from later ones
    panels = []
    for name in ("clean", *PERTURBATIONS):
        wrapped = env if name == "clean" else perturb(env, name, args.level, seed=args.seed)
        set_libero_init_state_id(env, 0)
        obs, _ = wrapped.reset(seed=args.seed)
        text = wrapped.get_wrapper_attr("task_description") if name in ("clean", "language") else None
        panels.append((name, np.ascontiguousarray(obs["pixels"]["image"][::-1, ::-1]), text))
    env.close()

    figure, axes = plt.subplots(2, 4, figsize=(12, 6.4))
    for ax, (name, image, text) in zip(axes.flat, panels):
        ax.imshow(image)
        ax.set_title(name if name == "clean" else f"{name}, level {args.level}", fontsize=10)
        if text:
            ax.text(
                0.5,
                -0.04,
                "\n".join(textwrap.wrap(f'"{text}"', 38)),
                transform=ax.transAxes,
                ha="center",
                va="top",
                fontsize=7,
            )
        ax.axis("off")
    figure.tight_layout()
    save_figure(figure, args.output)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
