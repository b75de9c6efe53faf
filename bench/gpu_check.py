"""The users' path on one device in a few minutes, each figure printed with the device's name:
the pass (gsplat's rasterizer on CUDA) on a recorded LIBERO dataset for each G policy's
token layout, bf16 training of each G policy at the tiny size through lerobot-train, and
the export, checked to act bitwise like the trained checkpoint.

    lerobot-gaussianwam-record --env.task=libero_object --env.task_ids=[0] --num_episodes=2 \\
        --episode_length=20 --image_size=64 --dataset.root=outputs/bench/libero    # where MuJoCo is
    python bench/gpu_check.py --dataset_root=outputs/bench/libero --device=cuda --steps=300

The dataset needs the recorder's simulator channels (the pass's geometry and semantics
teachers are the simulator's: no teacher weights are downloaded). Output goes to
``--output_dir`` (a new directory).
"""

from __future__ import annotations

import argparse
import math
import platform
import re
import subprocess
import time
from pathlib import Path

import torch

from lerobot_gaussianwam.commands import installed_command, offline_environment

POLICIES = {  # lerobot-train's precision flags: bf16 autocast
    "gaussianwam_fastwam": ["--policy.use_amp=true"],
    "gaussianwam_cosmos": ["--policy.dtype=bfloat16"],
}
REPO_ID = "local/libero"


def device_name(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(torch.device(device))
    return f"{platform.processor() or platform.machine()} CPU ({torch.get_num_threads()} threads)"


def run(command: list[str], cwd: Path) -> tuple[str, float]:
    """The command's output (stdout and stderr) and its seconds; its end on failure."""
    start = time.perf_counter()
    result = subprocess.run(command, cwd=cwd, env=offline_environment(), capture_output=True, text=True)
    seconds = time.perf_counter() - start
    output = result.stdout + result.stderr
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(command[:2])} failed:\n{output[-3000:]}")
    return output, seconds


def precompute(policy: str, dataset: Path, cache: Path, device: str, backend: str, fit_steps: int, work: Path) -> str:
    _, seconds = run(
        [
            installed_command("lerobot-gaussianwam-precompute"),
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={dataset}",
            f"--policy.type={policy}",
            "--policy.preset=tiny",
            f"--device={device}",
            f"--fit.render.backend={backend}",
            f"--fit.optim.steps={fit_steps}",
            "--batch_size=8",
            f"--output_dir={cache}",
        ],
        work,
    )
    from lerobot_gaussianwam.cache import GaussianCache

    frames = GaussianCache(cache).manifest.num_frames
    return f"{frames} frames in {seconds:.1f} s ({frames / seconds:.2f} frames/s, {fit_steps} fit steps, render backend {backend})"


def train(
    policy: str, dataset: Path, cache: Path, device: str, steps: int, batch_size: int, output: Path, work: Path
) -> str:
    log, seconds = run(
        [
            installed_command("lerobot-train"),
            f"--policy.type={policy}",
            "--policy.preset=tiny",
            *POLICIES[policy],
            f"--policy.device={device}",
            f"--policy.gaussian_cache={cache}",
            "--policy.push_to_hub=false",
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={dataset}",
            f"--steps={steps}",
            f"--batch_size={batch_size}",
            f"--log_freq={steps}",
            f"--save_freq={steps}",
            "--num_workers=2",
            "--wandb.enable=false",
            f"--output_dir={output}",
        ],
        work,
    )
    line = next(line for line in reversed(log.splitlines()) if f"step:{steps} " in line and " loss:" in line)
    values = dict(re.findall(r"(\w+):(-?[\d.]+(?:e-?\d+)?)", line))
    loss = float(values["loss"])
    if not math.isfinite(loss):
        raise SystemExit(f"{policy}: the loss at step {steps} is {loss}")
    return (
        f"{steps} steps at batch {batch_size} in {seconds:.0f} s, {float(values['updt_s']):.3f} s an update "
        f"(lerobot's mean over the run), loss {loss:.3f}, L_G {float(values['loss_gaussian']):.4f}"
    )


def export_acts_bitwise(checkpoint: Path, output: Path, dataset: Path, device: str) -> bool:
    """The export's action chunk on the dataset's first frame, against the checkpoint's, both
    under the bf16 autocast they were trained in."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from lerobot_gaussianwam.distillation.export import export_plain_policy
    from lerobot_gaussianwam.policies.tiny_wan import tiny_wan_components

    exported = export_plain_policy(checkpoint, output)
    frame = LeRobotDataset(REPO_ID, root=dataset)[0]
    observation = {k: v[None] for k, v in frame.items() if k.startswith("observation.") and torch.is_tensor(v)}
    chunks = []
    for path in (checkpoint, exported):
        config = PreTrainedConfig.from_pretrained(path)
        config.device = device
        with tiny_wan_components():  # a tiny FastWAM's frozen parts; unused by Cosmos Policy
            policy = get_policy_class(config.type).from_pretrained(path, config=config).eval()
        preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(path))
        batch = preprocessor({**observation, "task": [frame["task"]]})
        with torch.inference_mode(), torch.autocast(torch.device(device).type, dtype=torch.bfloat16):
            torch.manual_seed(0)
            chunks.append(policy.predict_action_chunk(batch).float().cpu())
    return torch.equal(*chunks)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset_root", type=Path, required=True, help="a LIBERO recording with simulator channels")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--fit_steps", type=int, default=50, help="the field's fitting steps (the paper's 50)")
    parser.add_argument("--backend", default=None, help="the pass's renderer (default: gsplat on CUDA, else auto)")
    parser.add_argument("--output_dir", type=Path, default=Path("outputs/gpu_check"))
    args = parser.parse_args(argv)
    if args.output_dir.exists():
        parser.error(f"--output_dir={args.output_dir} exists: give a new directory")
    backend = args.backend or ("gsplat" if args.device.startswith("cuda") else "auto")
    dataset, work = args.dataset_root.resolve(), args.output_dir.resolve()
    work.mkdir(parents=True)
    print(f"device: {device_name(args.device)}; torch {torch.__version__}", flush=True)
    for policy in POLICIES:
        cache = work / f"{policy}_cache"
        print(
            f"pass ({policy} layout): {precompute(policy, dataset, cache, args.device, backend, args.fit_steps, work)}",
            flush=True,
        )
        run_dir = work / f"{policy}_train"
        print(
            f"train {policy} (bf16): {train(policy, dataset, cache, args.device, args.steps, args.batch_size, run_dir, work)}",
            flush=True,
        )
        checkpoint = run_dir / "checkpoints" / "last" / "pretrained_model"
        bitwise = export_acts_bitwise(checkpoint, work / f"{policy}_export", dataset, args.device)
        print(f"export {policy}: the plain policy's actions equal the checkpoint's bitwise: {bitwise}", flush=True)
        if not bitwise:
            raise SystemExit(f"{policy}: the export does not act like the checkpoint")


if __name__ == "__main__":
    main()
