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
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch
from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy

from synthetic_cache import join_targets, targets_step, write_synthetic_cache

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


def train_step(policy, optimizer, batch, step=None) -> float:
    """One step as lerobot-train takes it; with the targets step, its join is timed too."""
    start = time.perf_counter()
    if step is not None:
        batch = join_targets(step, batch)
    loss, _ = policy.forward(batch)
    loss.backward()
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return time.perf_counter() - start


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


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

    cache_dir = Path(tempfile.mkdtemp()) / "gaussian_cache"
    write_synthetic_cache(cache_dir, config.token_layout, CACHE_FRAMES, shard_size=256)
    step = targets_step(cache_dir, config.token_layout)
    train = {"ours": [], "base": []}
    train_step(ours, optimizers["ours"], batch, step)  # warm-up (the first join also opens the cache)
    train_step(base, optimizers["base"], batch)
    for _ in range(args.repeats):
        train["ours"].append(train_step(ours, optimizers["ours"], batch, step))
        train["base"].append(train_step(base, optimizers["base"], batch))
    shutil.rmtree(cache_dir.parent)

    with tempfile.TemporaryDirectory() as tmp:
        ours.save_pretrained(Path(tmp) / "trained")
        exported_dir = export_plain_policy(Path(tmp) / "trained", Path(tmp) / "exported")
        with tiny_wan_components():
            exported = FastWAMPolicy.from_pretrained(exported_dir)
    # `base` is a plain fastwam built directly, holding the same weights.
    obs = observation()
    infer = {"exported": [], "plain": [], "plugin": []}
    for policy in (exported, base, ours):
        policy.predict_action_chunk(obs)  # warm-up
    for _ in range(args.repeats):
        infer["exported"].append(timed(lambda: exported.predict_action_chunk(obs)))
        infer["plain"].append(timed(lambda: base.predict_action_chunk(obs)))
        infer["plugin"].append(timed(lambda: ours.predict_action_chunk(obs)))

    medians = {k: statistics.median(v) for k, v in {**train, **infer}.items()}
    print(f"median train step: gaussianwam_fastwam {medians['ours']:.3f} s, fastwam {medians['base']:.3f} s")
    print(
        f"median predict_action_chunk: exported {medians['exported']:.3f} s, plain fastwam {medians['plain']:.3f} s, "
        f"gaussianwam_fastwam before export {medians['plugin']:.3f} s"
    )
    print(f"train step ratio: {medians['ours'] / medians['base']:.2f}")
    print(f"inference ratio: {medians['exported'] / medians['plain']:.2f}")


if __name__ == "__main__":
    main()
