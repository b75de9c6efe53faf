"""What GaussianWAM costs on top of FastWAM, measured in one run on this machine.

Training: the median step time (the targets step's join from a cache on disk,
forward, backward, AdamW step) of gaussianwam_fastwam over fastwam (forward,
backward, AdamW step) at the same tiny config and batch. Inference:
the median ``predict_action_chunk`` time of the exported policy over a plain
fastwam built directly with the same weights (the unexported plugin policy is
printed too). Steps of the two are interleaved so that
machine noise hits both alike. The last two lines are the two ratios.

    python bench/train_overhead.py --batch_size=2 --repeats=10
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy

from overhead import interleaved_medians, train_step
from synthetic_cache import synthetic_targets_step

from lerobot_gaussianwam.distillation.export import export_plain_policy
from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import GaussianWamFastWamConfig
from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy
from lerobot_gaussianwam.policies.tiny_wan import tiny_wan_components

CACHE_FRAMES = 4096  # the batch's frames are looked up in a cache of random targets, as training does


def training_batch(batch_size: int) -> dict:  # as the dataset gives it: the targets are joined by the step
    g = torch.Generator().manual_seed(0)
    return {
        "observation.images.front": torch.rand(batch_size, 9, 3, 224, 224, generator=g),
        "observation.images.side": torch.rand(batch_size, 9, 3, 224, 224, generator=g),
        "observation.state": torch.randn(batch_size, 8, generator=g),
        "action": torch.randn(batch_size, 32, 7, generator=g),
        "task": ["push the red box"] * batch_size,
        "index": torch.randint(0, CACHE_FRAMES, (batch_size,), generator=g),
    }


def observation() -> dict:
    g = torch.Generator().manual_seed(1)
    return {
        "observation.images.front": torch.rand(1, 3, 224, 224, generator=g),
        "observation.images.side": torch.rand(1, 3, 224, 224, generator=g),
        "observation.state": torch.randn(1, 8, generator=g),
        "task": ["push the red box"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch_size", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()

    features = {
        f"observation.images.{name}": {"dtype": "image", "shape": (224, 224, 3)} for name in ("front", "side")
    } | {"observation.state": {"dtype": "float32", "shape": (8,)}}
    config = GaussianWamFastWamConfig(preset="tiny", device="cpu")
    config.set_dataset_feature_metadata(features)
    torch.manual_seed(0)
    ours = GaussianWamFastWamPolicy(config)
    with tiny_wan_components():
        base = FastWAMPolicy(config.plain_config())
    base.load_state_dict({k: v for k, v in ours.state_dict().items() if not k.startswith("distill_heads.")})
    optimizers = {
        name: torch.optim.AdamW(policy.get_optim_params(), lr=1e-4) for name, policy in (("ours", ours), ("base", base))
    }
    batch = training_batch(args.batch_size)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; tiny FastWAM, batch {args.batch_size}")

    with synthetic_targets_step(config.token_layout, CACHE_FRAMES) as targets:  # the first join also opens the cache
        train = interleaved_medians(
            {
                "ours": lambda: train_step(ours, optimizers["ours"], batch, targets),
                "base": lambda: train_step(base, optimizers["base"], batch),
            },
            args.repeats,
        )

    with tempfile.TemporaryDirectory() as tmp:
        ours.save_pretrained(Path(tmp) / "trained")
        exported_dir = export_plain_policy(Path(tmp) / "trained", Path(tmp) / "exported")
        with tiny_wan_components():
            exported = FastWAMPolicy.from_pretrained(exported_dir)
    # `base` is a plain fastwam built directly, holding the same weights.
    obs = observation()
    infer = interleaved_medians(
        {
            "exported": lambda: exported.predict_action_chunk(obs),
            "plain": lambda: base.predict_action_chunk(obs),
            "plugin": lambda: ours.predict_action_chunk(obs),
        },
        args.repeats,
    )
    medians = {**train, **infer}
    print(f"median train step: gaussianwam_fastwam {medians['ours']:.3f} s, fastwam {medians['base']:.3f} s")
    print(
        f"median predict_action_chunk: exported {medians['exported']:.3f} s, plain fastwam {medians['plain']:.3f} s, "
        f"gaussianwam_fastwam before export {medians['plugin']:.3f} s"
    )
    print(f"train step ratio: {medians['ours'] / medians['base']:.2f}")
    print(f"inference ratio: {medians['exported'] / medians['plain']:.2f}")


if __name__ == "__main__":
    main()
