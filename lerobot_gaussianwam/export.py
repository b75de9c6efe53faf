"""Export a trained gaussianwam_fastwam checkpoint as a plain ``fastwam`` one.

    lerobot-gaussianwam-export --policy.path=outputs/train/checkpoints/last/pretrained_model --output_dir=outputs/fastwam

The result has a config.json of type ``fastwam`` (a plain ``FastWAMConfig``),
model.safetensors without the distillation heads, and the processors: it is
the deployed policy, which ``FastWAMPolicy.from_pretrained`` loads with no
plugin. A tiny-preset export needs the tiny Wan components at load time:

    with tiny_wan_components():
        FastWAMPolicy.from_pretrained(output_dir)
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import draccus
from safetensors.torch import load_file, save_file

HEAD_PREFIX = "distill_heads."
POLICY_TYPE = "gaussianwam_fastwam"


@dataclass
class PolicyPath:
    path: Path


@dataclass
class ExportConfig:
    policy: PolicyPath
    output_dir: Path


def _checkpoint_type(checkpoint: Path) -> str:
    config_file = checkpoint / "config.json"
    if not config_file.is_file():
        raise ValueError(f"{checkpoint} is not a policy checkpoint: it has no config.json")
    policy_type = json.loads(config_file.read_text()).get("type")
    if policy_type != POLICY_TYPE:
        raise ValueError(f"{checkpoint} is a {policy_type!r} checkpoint, not a {POLICY_TYPE} one: nothing to export")
    return policy_type


def plain_fastwam_config(config):
    """The FastWAMConfig that a GaussianWamFastWamConfig extends (its own fields only)."""
    from lerobot.policies.fastwam.configuration_fastwam import FastWAMConfig

    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(FastWAMConfig) if f.init}
    values["pretrained_path"] = None  # FastWAM sets its own from base_model_id
    return FastWAMConfig(**values)


def export_fastwam(checkpoint: str | Path, output_dir: str | Path) -> Path:
    """Write the plain FastWAM checkpoint; ``output_dir`` appears whole or not at all."""
    import lerobot_gaussianwam  # noqa: F401  (registers the gaussianwam config type)
    from lerobot.configs import PreTrainedConfig

    checkpoint, output_dir = Path(checkpoint), Path(output_dir)
    _checkpoint_type(checkpoint)
    config = PreTrainedConfig.from_pretrained(checkpoint)
    weights = checkpoint / "model.safetensors"
    if not weights.is_file():
        raise ValueError(f"{checkpoint} has no model.safetensors")
    state = {k: v for k, v in load_file(weights).items() if not k.startswith(HEAD_PREFIX)}

    output_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{output_dir.name}.", dir=output_dir.parent))
    try:
        plain_fastwam_config(config)._save_pretrained(staging)
        save_file(state, staging / "model.safetensors", metadata={"format": "pt"})
        for processor_file in checkpoint.glob("policy_*processor*"):
            shutil.copy2(processor_file, staging / processor_file.name)
        (staging / "README.md").write_text(_exported_card(checkpoint, config))
        if output_dir.exists():
            old = output_dir.with_name(f".{output_dir.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            output_dir.rename(old)
            staging.rename(output_dir)
            shutil.rmtree(old)
        else:
            staging.rename(output_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return output_dir


def _exported_card(checkpoint: Path, config) -> str:
    return (
        "# FastWAM (trained with GaussianWAM)\n\n"
        f"Inference-only export of the `{POLICY_TYPE}` checkpoint `{checkpoint}`: a plain `fastwam` policy "
        "(no distillation heads). Load it with `FastWAMPolicy.from_pretrained(path)`"
        + (
            " inside `lerobot_gaussianwam.policies.tiny_wan.tiny_wan_components()` (tiny preset).\n"
            if config.preset == "tiny"
            else ".\n"
        )
    )


def main(argv: list[str] | None = None) -> None:
    config = draccus.parse(ExportConfig, args=argv)
    try:
        path = export_fastwam(config.policy.path, config.output_dir)
    except ValueError as error:
        print(f"lerobot-gaussianwam-export: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"wrote a plain fastwam checkpoint to {path}")


if __name__ == "__main__":
    main()
