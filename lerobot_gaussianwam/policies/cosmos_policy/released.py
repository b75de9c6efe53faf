"""Loading the released Cosmos Policy LIBERO checkpoint (nvidia/Cosmos-Policy-LIBERO-Predict2-2B).

The release holds a PyTorch state dict of the whole model (the DiT under ``net.``,
original module names), ``libero_dataset_statistics.json`` (min/max/mean/std/median
of the 7-D actions and the 9-D proprio) and ``libero_t5_embeddings.pkl`` (a pickled
dict: instruction -> bf16 tensor [1, 512, 1024]). ``convert_released_checkpoint``
turns them into a ``cosmos_policy`` checkpoint directory that ``lerobot-eval
--policy.path=...`` loads:

    lerobot-gaussianwam-cosmos-convert --source=nvidia/Cosmos-Policy-LIBERO-Predict2-2B \\
        --output_dir=outputs/cosmos_policy_libero
"""

from __future__ import annotations

import io
import json
import pickle
import re
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from ...commands import parse_command, reported_user_errors
from ...files import atomic_directory, check_output_directory

RELEASED_REPO = "nvidia/Cosmos-Policy-LIBERO-Predict2-2B"
STATISTICS_FILE = "libero_dataset_statistics.json"
EMBEDDINGS_FILE = "libero_t5_embeddings.pkl"
CONVERTED_EMBEDDINGS = "text_embeddings.safetensors"
CONVERTED_KIND = "converted Cosmos Policy checkpoint"

# Original (cosmos-policy / Cosmos-Predict2 MinimalV1LVGDiT) -> diffusers CosmosTransformer3DModel names,
# applied in order to a key without its ``net.`` prefix. The adaLN renames come before the attention ones
# (``adaln_modulation_self_attn`` contains ``self_attn``).
RENAMES = (
    (r"^x_embedder\.proj\.1\.", "patch_embed.proj."),
    (r"^t_embedder\.1\.", "time_embed.t_embedder."),
    (r"^t_embedding_norm\.", "time_embed.norm."),
    (r"^blocks\.(\d+)\.", r"transformer_blocks.\1."),
    (r"\.adaln_modulation_self_attn\.(\d)\.", r".norm1.linear_\1."),
    (r"\.adaln_modulation_cross_attn\.(\d)\.", r".norm2.linear_\1."),
    (r"\.adaln_modulation_mlp\.(\d)\.", r".norm3.linear_\1."),
    (r"\.self_attn\.", ".attn1."),
    (r"\.cross_attn\.", ".attn2."),
    (r"\.q_proj\.", ".to_q."),
    (r"\.k_proj\.", ".to_k."),
    (r"\.v_proj\.", ".to_v."),
    (r"\.output_proj\.", ".to_out.0."),
    (r"\.q_norm\.", ".norm_q."),
    (r"\.k_norm\.", ".norm_k."),
    (r"\.mlp\.layer1\.", ".ff.net.0.proj."),
    (r"\.mlp\.layer2\.", ".ff.net.2."),
    (r"^final_layer\.adaln_modulation\.(\d)\.", r"norm_out.linear_\1."),
    (r"^final_layer\.linear\.", "proj_out."),
)
# Buffers and bookkeeping of the original network that diffusers' model recomputes or has no use for.
DROPPED = (r"^accum_", r"^pos_embedder\.", r"_extra_state$")


def diffusers_key(original: str) -> str:
    key = original
    for pattern, replacement in RENAMES:
        key = re.sub(pattern, replacement, key)
    return key


def convert_original_state_dict(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """The ``net.`` tensors of an original checkpoint under diffusers' names (``net_ema.``
    and anything else outside ``net.`` is left out; so are the dropped buffers)."""
    converted = {}
    for key, value in state.items():
        if not key.startswith("net."):
            continue
        key = key[len("net.") :].replace("_checkpoint_wrapped_module.", "")
        if any(re.search(pattern, key) for pattern in DROPPED):
            continue
        converted[diffusers_key(key)] = value
    if not converted:
        raise ValueError(f"no 'net.' tensors among the checkpoint's {len(state)} keys: not a Cosmos Policy state dict")
    return converted


def load_original_dit(transformer: torch.nn.Module, state: dict[str, Tensor]) -> None:
    """Load an original state dict into ``transformer`` (strict: every tensor accounted for)."""
    converted = convert_original_state_dict(state)
    own = transformer.state_dict()
    missing, unexpected = sorted(set(own) - set(converted)), sorted(set(converted) - set(own))
    misshapen = sorted(k for k in set(own) & set(converted) if tuple(own[k].shape) != tuple(converted[k].shape))
    if missing or unexpected or misshapen:
        raise ValueError(
            "the checkpoint does not match the DiT of this config: "
            f"missing {missing[:8]}, unexpected {unexpected[:8]}, other shape {misshapen[:8]}"
            + (" (is dit_config the checkpoint's?)" if misshapen else "")
        )
    transformer.load_state_dict({k: v.to(own[k].dtype) for k, v in converted.items()}, strict=True)


def read_original_checkpoint(path: str | Path) -> dict[str, Tensor]:
    """A ``.pt`` state dict, read with ``weights_only`` (tensors and plain containers only)."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    for wrapper in ("model", "state_dict"):  # checkpoints that nest the state dict once
        if isinstance(state, dict) and wrapper in state and isinstance(state[wrapper], dict):
            state = state[wrapper]
    return state


def read_dataset_statistics(path: str | Path) -> dict[str, dict[str, Tensor]]:
    """``libero_dataset_statistics.json`` as lerobot's normalisation stats of
    ``observation.state`` (the 9-D proprio) and ``action``."""
    raw = json.loads(Path(path).read_text())
    missing = [f"{p}_{s}" for p in ("actions", "proprio") for s in ("min", "max") if f"{p}_{s}" not in raw]
    if missing:
        raise ValueError(f"{path} has no {missing}: not a Cosmos Policy dataset statistics file")
    stats = {}
    for prefix, feature in (("proprio", "observation.state"), ("actions", "action")):
        stats[feature] = {
            name: torch.tensor(raw[f"{prefix}_{name}"], dtype=torch.float32)
            for name in ("min", "max", "mean", "std")
            if f"{prefix}_{name}" in raw
        }
    return stats


class _TensorsOnlyUnpickler(pickle.Unpickler):
    """Unpickles dicts of torch tensors and nothing else: a pickled tensor names only
    torch's tensor rebuild function and its storage bytes, which are read back with
    ``torch.load(weights_only=True)``; any other global is refused."""

    def find_class(self, module: str, name: str):
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            from torch._utils import _rebuild_tensor_v2

            return _rebuild_tensor_v2
        if (module, name) == ("torch.storage", "_load_from_bytes"):
            return lambda data: torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
        if (module, name) == ("collections", "OrderedDict"):
            from collections import OrderedDict

            return OrderedDict
        raise pickle.UnpicklingError(f"{module}.{name} is not a tensor: the embeddings file holds something else")


def read_t5_embeddings_pickle(path: str | Path) -> dict[str, Tensor]:
    """``libero_t5_embeddings.pkl`` -> instruction -> [512, 1024] float32, read without
    running any code the file names."""
    with open(path, "rb") as handle:
        raw = _TensorsOnlyUnpickler(handle).load()
    if not isinstance(raw, dict) or not all(isinstance(k, str) and isinstance(v, Tensor) for k, v in raw.items()):
        raise ValueError(f"{path} is not a dict of instruction -> tensor")
    return {text: value.float().reshape(value.shape[-2:]).contiguous() for text, value in raw.items()}


def released_config(**overrides):
    """The cosmos_policy config of the released LIBERO checkpoint: full preset, its 9-D proprio
    from lerobot's state, lerobot's images mirrored back, JPEG 95 and the centre crop at inference."""
    from lerobot.configs import FeatureType, PolicyFeature

    from .configuration_cosmos_policy import RELEASED_PROPRIO_DIM, CosmosConfig

    features = {
        "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        "observation.state": PolicyFeature(FeatureType.STATE, (RELEASED_PROPRIO_DIM,)),
    }
    values = dict(
        preset="full",
        proprio_format="libero_released",
        flip_images=True,
        jpeg_quality=95,
        image_augmentation=True,
        text_embeddings=CONVERTED_EMBEDDINGS,
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
    )
    return CosmosConfig(**{**values, **overrides})


def _source_file(source: str, pattern: str) -> Path:
    root = Path(source)
    if not root.is_dir():
        from huggingface_hub import snapshot_download

        root = Path(snapshot_download(repo_id=source, allow_patterns=[pattern]))
    found = sorted(root.glob(pattern))
    if not found:
        raise ValueError(f"{source} has no file matching {pattern!r}")
    return found[0]


def convert_released_checkpoint(
    source: str, output_dir: str | Path, checkpoint_file: str = "*.pt", config=None
) -> Path:
    """Write a cosmos_policy checkpoint (config, DiT weights, processors with the release's
    statistics, instruction embeddings as safetensors) from a release directory or Hub id;
    ``output_dir`` appears whole or not at all."""
    from safetensors.torch import save_file

    from .modeling_cosmos_policy import CosmosPolicy
    from .processor_cosmos_policy import make_cosmos_policy_pre_post_processors

    check_output_directory(Path(output_dir), CONVERTED_KIND)  # before any work: nothing of the user's is replaced
    config = config or released_config()
    statistics = read_dataset_statistics(_source_file(source, STATISTICS_FILE))
    embeddings = read_t5_embeddings_pickle(_source_file(source, EMBEDDINGS_FILE))
    policy = CosmosPolicy(config)
    load_original_dit(policy.transformer, read_original_checkpoint(_source_file(source, checkpoint_file)))
    preprocessor, postprocessor = make_cosmos_policy_pre_post_processors(config, statistics)
    with atomic_directory(Path(output_dir), CONVERTED_KIND) as staging:
        policy.save_pretrained(staging)
        save_file(embeddings, staging / CONVERTED_EMBEDDINGS)
        preprocessor.save_pretrained(staging)
        postprocessor.save_pretrained(staging)
    return Path(output_dir)


@dataclass
class ConvertConfig:
    """Convert Cosmos Policy's released LIBERO checkpoint into a cosmos_policy checkpoint."""

    source: str = RELEASED_REPO  # a Hub id or a directory with the release's files
    output_dir: Path = Path("outputs/cosmos_policy_libero")
    checkpoint_file: str = "*.pt"  # glob of the state dict inside the release


COMMAND = "lerobot-gaussianwam-cosmos-convert"


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors(COMMAND):
        args = parse_command(COMMAND, ConvertConfig, argv)
        path = convert_released_checkpoint(args.source, args.output_dir, args.checkpoint_file)
    print(f"wrote a cosmos_policy checkpoint to {path}")


if __name__ == "__main__":
    main()
