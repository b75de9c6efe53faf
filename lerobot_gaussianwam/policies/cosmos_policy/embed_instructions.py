"""``lerobot-gaussianwam-cosmos-embed``: a dataset's instructions through the T5 encoder
once, into the safetensors file Cosmos Policy reads with ``--policy.text_embeddings``
(so neither training nor evaluation holds T5-11B in memory).

    lerobot-gaussianwam-cosmos-embed --dataset.repo_id=HuggingFaceVLA/libero \\
        --output=outputs/libero_t5_embeddings.safetensors --device=cuda
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from ...commands import DatasetArgs, parse_command, reported_user_errors
from ...config_errors import check_device, check_number, reported_config_errors
from ...files import atomic_write_bytes
from .components import TINY_DIT, T5TextEncoder, pretrained_text_encoder, tiny_text_encoder


@dataclass
class LiberoDatasetArgs(DatasetArgs):
    repo_id: str = "HuggingFaceVLA/libero"


@dataclass
class EmbedConfig:
    """Encode a dataset's instructions with T5 once, into the file ``--policy.text_embeddings`` reads."""

    dataset: LiberoDatasetArgs = field(default_factory=LiberoDatasetArgs)
    output: Path = Path("outputs/t5_embeddings.safetensors")
    preset: str = "full"  # full: text_encoder_id's T5; tiny: the tiny preset's seeded one-layer T5
    text_encoder_id: str = "google-t5/t5-11b"
    max_tokens: int = 512
    batch_size: int = 8
    device: str = "cpu"

    def __post_init__(self) -> None:
        with reported_config_errors():
            check_number("--max_tokens", self.max_tokens, low=1, integer=True)
            check_number("--batch_size", self.batch_size, low=1, integer=True)
            check_device("--device", self.device)


def embed_instructions(
    instructions: Sequence[str],
    encoder: T5TextEncoder,
    batch_size: int = 8,
) -> dict[str, Tensor]:  # instruction -> [max_tokens, D] float32 (bf16 in the original; float32 loses nothing)
    texts = sorted(set(instructions))
    embeddings = {}
    for start in range(0, len(texts), batch_size):
        chunk = texts[start : start + batch_size]
        embeddings.update(zip(chunk, encoder(chunk).float().cpu()))
    return embeddings


def dataset_instructions(repo_id: str, root: Path | None) -> list[str]:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    if root is not None and not Path(root).is_dir():
        raise ValueError(f"there is no dataset at {root}")
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    if meta.tasks is None or len(meta.tasks) == 0:
        raise ValueError(f"dataset {repo_id} has no tasks (instructions) to embed")
    return [str(task) for task in meta.tasks.index]


def run_embed(config: EmbedConfig) -> Path:
    from safetensors.torch import save

    instructions = dataset_instructions(config.dataset.repo_id, config.dataset.root)
    if config.preset == "tiny":
        encoder = tiny_text_encoder(TINY_DIT["text_embed_dim"])
    else:
        encoder = pretrained_text_encoder(config.text_encoder_id, config.max_tokens)
    encoder.to(torch.device(config.device))
    embeddings = embed_instructions(instructions, encoder, config.batch_size)
    atomic_write_bytes(Path(config.output), save({k: v.contiguous() for k, v in embeddings.items()}))
    return Path(config.output)


COMMAND = "lerobot-gaussianwam-cosmos-embed"


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors(COMMAND):
        config = parse_command(COMMAND, EmbedConfig, argv)
        path = run_embed(config)
    print(f"wrote the embeddings of {config.dataset.repo_id}'s instructions to {path}")


if __name__ == "__main__":
    main()
