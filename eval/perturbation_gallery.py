"""A picture of the LIBERO-Plus dimensions: the agentview image, clean and under each wrapper.

    python eval/perturbation_gallery.py --level=3 --output=docs/perturbations.png

Images are shown as a policy receives them (after lerobot's LiberoProcessorStep turn);
the language dimension prints its paraphrase instead.
"""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path

import numpy as np

import lerobot_gaussianwam  # noqa: F401  (LIBERO offline set-up)
from lerobot_gaussianwam.envs.perturbations import PERTURBATIONS, perturb
from lerobot_gaussianwam.figures import save_figure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--task_id", type=int, default=0)
    parser.add_argument("--level", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=192)
    parser.add_argument("--output", type=Path, default=Path("docs/perturbations.png"))
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from lerobot.envs.libero import LiberoEnv

    from lerobot_gaussianwam.lerobot_internals import libero_suite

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
        env.init_state_id = 0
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
