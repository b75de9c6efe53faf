"""Export a trained GaussianWAM checkpoint as its plain base policy.

    lerobot-gaussianwam-export --policy.path=outputs/train/checkpoints/last/pretrained_model --output_dir=outputs/plain

The result has the base's own config.json (e.g. type ``fastwam``), model.safetensors
without the distillation heads, and the processors without the targets step: it is
the deployed policy, which plain lerobot loads with no plugin (``lerobot-eval
--policy.path=...``). It works for every base: the checkpoint's config says what
its plain form is (``DistillationConfig.plain_config``).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from safetensors.torch import load_file, save_file

from ..commands import PolicyPath, parse_command, reported_user_errors
from ..config_errors import ConfigError
from ..files import atomic_directory, check_output_directory
from .config import DistillationConfig
from .policy import HEADS_ATTRIBUTE
from .processor import without_targets_step

PREPROCESSOR = "policy_preprocessor"
EXPORT_KIND = "plain policy export"


@dataclass
class ExportConfig:
    """Export a trained GaussianWAM checkpoint as its plain base policy."""

    policy: PolicyPath | None = None  # --policy.path: the checkpoint's pretrained_model directory
    output_dir: Path | None = None  # where the plain policy goes (new, empty, or an earlier export)

    def __post_init__(self) -> None:
        if self.policy is None:
            raise ConfigError("--policy.path is required: the trained checkpoint's pretrained_model directory")
        if self.output_dir is None:
            raise ConfigError("--output_dir is required: where the plain policy goes")


def gaussianwam_policy_types() -> list[str]:
    """The registered policy types that carry GaussianWAM distillation."""
    import lerobot_gaussianwam  # noqa: F401  (registers the plugin's policy types)
    from lerobot.configs import PreTrainedConfig

    return sorted(
        name for name, cls in PreTrainedConfig.get_known_choices().items() if issubclass(cls, DistillationConfig)
    )


def _read_config(checkpoint: Path) -> DistillationConfig:
    from lerobot.configs import PreTrainedConfig

    config_file = checkpoint / "config.json"
    if not config_file.is_file():
        raise ValueError(f"{checkpoint} is not a policy checkpoint: it has no config.json")
    policy_type = json.loads(config_file.read_text()).get("type")
    known = gaussianwam_policy_types()
    if policy_type not in known:
        raise ValueError(
            f"{checkpoint} is a {policy_type!r} checkpoint, not a {' or '.join(known)} one: nothing to export"
        )
    return PreTrainedConfig.from_pretrained(checkpoint)


def export_plain_policy(checkpoint: str | Path, output_dir: str | Path) -> Path:
    """Write the plain base checkpoint; ``output_dir`` appears whole or not at all, and
    replaces only an earlier export (``files.check_output_directory``)."""
    from lerobot.processor import PolicyProcessorPipeline

    checkpoint, output_dir = Path(checkpoint), Path(output_dir)
    check_output_directory(output_dir, EXPORT_KIND)  # before any work: nothing of the user's is replaced
    config = _read_config(checkpoint)
    weights = checkpoint / "model.safetensors"
    if not weights.is_file():
        raise ValueError(f"{checkpoint} has no model.safetensors")
    state = {k: v for k, v in load_file(weights).items() if not k.startswith(f"{HEADS_ATTRIBUTE}.")}
    plain = config.plain_config()
    with atomic_directory(output_dir, EXPORT_KIND) as staging:
        plain.save_pretrained(staging)
        save_file(state, staging / "model.safetensors", metadata={"format": "pt"})
        if (checkpoint / f"{PREPROCESSOR}.json").is_file():
            preprocessor = PolicyProcessorPipeline.from_pretrained(checkpoint, config_filename=f"{PREPROCESSOR}.json")
            without_targets_step(preprocessor).save_pretrained(staging)
        for processor_file in checkpoint.glob("policy_postprocessor*"):
            shutil.copy2(processor_file, staging / processor_file.name)
        (staging / "README.md").write_text(_exported_card(checkpoint, config, plain.type))
    return output_dir


def _exported_card(checkpoint: Path, config: DistillationConfig, plain_type: str) -> str:
    note = config.plain_loading_note()
    return (
        f"# {config.base_name} (trained with GaussianWAM)\n\n"
        f"Inference-only export of the `{config.type}` checkpoint `{checkpoint}`: a plain "
        f"`{plain_type}` policy (no distillation heads, no targets step in the preprocessor). "
        "Load it with plain lerobot (`lerobot-eval --policy.path=...`)." + (f"\n\n{note}\n" if note else "\n")
    )


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors("lerobot-gaussianwam-export"):
        config = parse_command("lerobot-gaussianwam-export", ExportConfig, argv)
        path = export_plain_policy(config.policy.path, config.output_dir)
    plain_type = json.loads((path / "config.json").read_text())["type"]
    print(f"wrote a plain {plain_type} checkpoint to {path}")


if __name__ == "__main__":
    main()
