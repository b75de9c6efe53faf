"""What GaussianWAM costs on top of Cosmos Policy, measured in one run on this machine.

Training: the median step time (for gaussianwam_cosmos the targets step's join
from a cache on disk, then for both forward, backward, AdamW step) of
gaussianwam_cosmos over cosmos_policy at the same tiny config and batch (both
without image augmentation, as gaussianwam_cosmos trains). Inference: the median
``predict_action_chunk`` time of the exported policy over a plain cosmos_policy
built directly with the same weights, whether their actions are bitwise equal,
and the CPU seconds per 16-action chunk (5 DiT evaluations, the VAE encoding the
current views, cached T5 text). Steps of the two are interleaved so that machine
noise hits both alike.

    python bench/cosmos_overhead.py --batch_size=2 --repeats=10
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature

from overhead import interleaved_medians, train_step
from synthetic_cache import synthetic_targets_step

from lerobot_gaussianwam.distillation.export import export_plain_policy
from lerobot_gaussianwam.policies.cosmos_policy.latent_layout import VALUE_KEY
from lerobot_gaussianwam.policies.cosmos_policy.modeling_cosmos_policy import CosmosPolicy
from lerobot_gaussianwam.policies.gaussianwam_cosmos.configuration_gaussianwam_cosmos import GaussianWamCosmosConfig
from lerobot_gaussianwam.policies.gaussianwam_cosmos.modeling_gaussianwam_cosmos import GaussianWamCosmosPolicy

IMAGE = 224  # LIBERO's 256 would be resized to the model's 224 first
TASK = "pick up the alphabet soup and place it in the basket"
CACHE_FRAMES = 4096  # the batch's frames are looked up in a cache of random targets, as training does


def training_batch(batch_size: int) -> dict:
    g = torch.Generator().manual_seed(0)
    return {
        "observation.images.image": torch.rand(batch_size, 2, 3, IMAGE, IMAGE, generator=g),
        "observation.images.image2": torch.rand(batch_size, 2, 3, IMAGE, IMAGE, generator=g),
        "observation.state": torch.rand(batch_size, 2, 8, generator=g) * 2 - 1,
        "action": torch.rand(batch_size, 16, 7, generator=g) * 2 - 1,
        "task": [TASK] * batch_size,
        VALUE_KEY: torch.rand(batch_size, generator=g) * 2 - 1,
        "index": torch.randint(0, CACHE_FRAMES, (batch_size,), generator=g),  # its targets are joined by the step
    }


def observation() -> dict:
    g = torch.Generator().manual_seed(1)
    return {
        "observation.images.image": torch.rand(1, 3, IMAGE, IMAGE, generator=g),
        "observation.images.image2": torch.rand(1, 3, IMAGE, IMAGE, generator=g),
        "observation.state": torch.rand(1, 8, generator=g) * 2 - 1,
        "task": [TASK],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch_size", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()

    features = {
        "input_features": {
            "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)),
            "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)),
            "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
        },
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (7,))},
    }
    config = GaussianWamCosmosConfig(preset="tiny", device="cpu", **features)
    torch.manual_seed(0)
    ours = GaussianWamCosmosPolicy(config)
    base = CosmosPolicy(config.plain_config())
    base.load_state_dict({k: v for k, v in ours.state_dict().items() if not k.startswith("distill_heads.")})
    ours.train(), base.train()
    optimizers = {
        name: torch.optim.AdamW(p.get_optim_params(), lr=1e-4) for name, p in (("ours", ours), ("base", base))
    }
    batch = training_batch(args.batch_size)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; tiny Cosmos Policy, batch {args.batch_size}")

    # The first steps build the frozen VAE and T5 and open the cache, as a run's first step does.
    with synthetic_targets_step(config.token_layout, CACHE_FRAMES) as targets:
        train = interleaved_medians(
            {
                "ours": lambda: train_step(ours, optimizers["ours"], batch, targets),
                "base": lambda: train_step(base, optimizers["base"], batch),
            },
            args.repeats,
        )

    with tempfile.TemporaryDirectory() as tmp:
        ours.save_pretrained(Path(tmp) / "trained")
        exported = CosmosPolicy.from_pretrained(export_plain_policy(Path(tmp) / "trained", Path(tmp) / "exported"))
    base.load_state_dict({k: v for k, v in ours.state_dict().items() if not k.startswith("distill_heads.")})
    obs = observation()
    equal = torch.equal(exported.predict_action_chunk(obs), base.predict_action_chunk(obs))
    infer = interleaved_medians(
        {
            "exported": lambda: exported.predict_action_chunk(obs),
            "plain": lambda: base.predict_action_chunk(obs),
        },
        args.repeats,
        warm_up=False,
    )  # the equality check above was both policies' first chunk
    medians = {**train, **infer}
    print(f"median train step: gaussianwam_cosmos {medians['ours']:.3f} s, cosmos_policy {medians['base']:.3f} s")
    print(
        f"median predict_action_chunk: exported {medians['exported']:.3f} s, plain cosmos_policy {medians['plain']:.3f} s"
    )
    print(f"actions of the export and the plain policy bitwise equal: {equal}")
    print(f"CPU seconds per 16-action chunk (tiny, exported): {medians['exported']:.3f}")
    print(f"train step ratio: {medians['ours'] / medians['base']:.2f}")
    print(f"inference ratio: {medians['exported'] / medians['plain']:.2f}")


if __name__ == "__main__":
    main()
