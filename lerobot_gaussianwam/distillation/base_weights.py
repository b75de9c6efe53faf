"""Starting a new GaussianWAM policy from a plain base checkpoint's weights.

A trained checkpoint's own weights replace the base's when it is loaded, so
``from_pretrained`` never reads the base (``loading_checkpoint``)."""

from __future__ import annotations

import contextlib
import contextvars
import logging
from collections.abc import Iterator
from pathlib import Path

from safetensors.torch import load_file
from torch import nn

_LOADING_CHECKPOINT = contextvars.ContextVar("gaussianwam_loading_checkpoint", default=False)


@contextlib.contextmanager
def loading_checkpoint() -> Iterator[None]:
    """While a trained checkpoint is loaded: its policy is built without its base weights."""
    token = _LOADING_CHECKPOINT.set(True)
    try:
        yield
    finally:
        _LOADING_CHECKPOINT.reset(token)


def is_loading_checkpoint() -> bool:
    return _LOADING_CHECKPOINT.get()


def base_weights_file(source: str) -> Path:
    """model.safetensors of a checkpoint directory or Hub repository."""
    if Path(source).is_dir():
        return Path(source) / "model.safetensors"
    from huggingface_hub import hf_hub_download

    return Path(hf_hub_download(repo_id=source, filename="model.safetensors"))


def load_matching_weights(module: nn.Module, weights: Path) -> list[str]:
    """Copy in every tensor of ``weights`` that ``module`` has at the same shape; the
    names of the rest (another embodiment's action layers, say) are returned and logged."""
    own = module.state_dict()
    state = load_file(weights)
    matching = {k: v for k, v in state.items() if k in own and tuple(own[k].shape) == tuple(v.shape)}
    module.load_state_dict(matching, strict=False)
    skipped = sorted(set(state) - set(matching))
    if skipped:
        logging.warning(
            "base weights %s: %d tensors of another name or shape left out: %s", weights, len(skipped), skipped
        )
    return skipped
