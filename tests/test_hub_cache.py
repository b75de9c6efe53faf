"""The default model ids load from a Hugging Face cache with the Hub offline, as on a user's
machine after the downloads: tiny random weights under the published repositories' file names
(``hub_cache.py`` lays the cache out as huggingface_hub does)."""

import json
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from cli import BIN, run_cli
from hub_cache import cache_repository, folder_files, offline_with_cache

from lerobot_gaussianwam.cache import GaussianCache
from lerobot_gaussianwam.teachers.clip import orthogonal_projection, tensor_hash


def run_offline(command: list[str], cache: Path, cwd: Path) -> subprocess.CompletedProcess:
    return run_cli(command, cwd, environment=offline_with_cache(cache))


def python_offline(code: str, cache: Path, cwd: Path) -> str:
    return run_offline([sys.executable, "-c", code], cache, cwd).stdout


@pytest.fixture(scope="module")
def hub(tmp_path_factory, tiny_vggt_dir) -> Path:
    """facebook/VGGT-1B (config.json, and its weights as model.pt, the file its README links) and
    openai/clip-vit-base-patch16 (a whole CLIPModel, text and vision, as published)."""
    from safetensors.torch import load_file
    from transformers import CLIPConfig, CLIPModel

    cache = tmp_path_factory.mktemp("hf") / "hub"
    vggt = tmp_path_factory.mktemp("vggt") / "model.pt"
    torch.save(load_file(tiny_vggt_dir / "model.safetensors"), vggt)
    cache_repository(cache, "facebook/VGGT-1B", {"config.json": tiny_vggt_dir / "config.json", "model.pt": vggt})
    torch.manual_seed(0)
    clip = tmp_path_factory.mktemp("clip")
    CLIPModel(
        CLIPConfig(
            vision_config={
                "image_size": 224,
                "patch_size": 16,
                "hidden_size": 96,
                "intermediate_size": 128,
                "num_hidden_layers": 1,
                "num_attention_heads": 2,
            },
            text_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2},
            projection_dim=32,
        )
    ).save_pretrained(clip)
    cache_repository(cache, "openai/clip-vit-base-patch16", folder_files(clip))
    return cache


def test_the_pass_runs_vggt_and_clip_by_their_hub_ids_from_the_cache(hub, tabletop_root, tmp_path):
    output = tmp_path / "cache"
    run_offline(
        [
            str(BIN / "lerobot-gaussianwam-precompute"),
            "--dataset.repo_id=local/tabletop",
            f"--dataset.root={tabletop_root}",
            "--policy.type=gaussianwam_fastwam",
            "--policy.preset=tiny",
            "--teacher.geometry=vggt",
            "--teacher.semantic=clip",
            "--fit.geometry.mode=quantile",
            "--fit.optim.steps=3",
            "--batch_size=5",
            f"--output_dir={output}",
        ],
        hub,
        tmp_path,
    )
    teachers = GaussianCache(output).manifest.fingerprint["teachers"]
    assert teachers == {
        "geometry": "vggt",
        "semantic": "clip",
        "vggt_model": "facebook/VGGT-1B",
        "vggt_preprocess": "crop",
        "clip_model": "openai/clip-vit-base-patch16",
        "projection_seed": 0,
        "projection_hash": tensor_hash(orthogonal_projection(96, 64, seed=0)),
    }
    # CLIP's vision tower is read out of the whole published CLIPModel: the teacher's weights are its weights
    code = (
        "import torch; from safetensors.torch import load_file; from huggingface_hub import hf_hub_download; "
        "from lerobot_gaussianwam.teachers.clip import ClipSemanticTeacher; "
        "t = ClipSemanticTeacher('openai/clip-vit-base-patch16'); "
        "w = load_file(hf_hub_download('openai/clip-vit-base-patch16', 'model.safetensors')); "
        "print(torch.equal(t.model.vision_model.encoder.layers[0].mlp.fc1.weight, "
        "w['vision_model.encoder.layers.0.mlp.fc1.weight']), t.grid_size)"
    )
    assert python_offline(code, hub, tmp_path).split() == ["True", "14"]


def test_the_cosmos_release_converts_from_its_hub_id(tmp_path):
    """nvidia/Cosmos-Policy-LIBERO-Predict2-2B as released (a .pt state dict, the dataset
    statistics, the pickled T5 embeddings), at the tiny DiT size."""
    from test_cosmos_released import original_state_dict, released_statistics

    from lerobot_gaussianwam.policies.cosmos_policy.components import TINY_DIT

    release = tmp_path / "release"
    release.mkdir()
    torch.save(original_state_dict(TINY_DIT), release / "Cosmos-Policy-LIBERO-Predict2-2B.pt")
    (release / "libero_dataset_statistics.json").write_text(json.dumps(released_statistics()))
    with open(release / "libero_t5_embeddings.pkl", "wb") as handle:
        pickle.dump({"put the bowl on the plate": torch.randn(1, 32, 32).bfloat16()}, handle)
    cache = tmp_path / "hub"
    cache_repository(cache, "nvidia/Cosmos-Policy-LIBERO-Predict2-2B", folder_files(release))
    output = tmp_path / "converted"
    code = (
        "from lerobot_gaussianwam.policies.cosmos_policy.released import convert_released_checkpoint, released_config; "
        f"convert_released_checkpoint('nvidia/Cosmos-Policy-LIBERO-Predict2-2B', '{output}', "
        "config=released_config(preset='tiny'))"
    )
    python_offline(code, cache, tmp_path)
    from lerobot_gaussianwam.policies.cosmos_policy.modeling_cosmos_policy import CosmosPolicy

    policy = CosmosPolicy.from_pretrained(output)
    original = original_state_dict(TINY_DIT)
    assert torch.equal(
        policy.transformer.transformer_blocks[0].attn1.to_q.weight, original["net.blocks.0.self_attn.q_proj.weight"]
    )
    assert json.loads((output / "config.json").read_text())["type"] == "cosmos_policy"


def t5_tokenizer(folder: Path, model_config) -> Path:
    """A T5 tokenizer (a unigram vocabulary over a few pieces, SentencePiece's word boundary,
    </s> appended) within a tiny text encoder's vocabulary, saved by transformers beside the
    model's config.json, as a T5 model repository holds them."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import T5Tokenizer

    pieces = ["<pad>", "</s>", "<unk>", *(chr(c) for c in range(ord("a"), ord("z") + 1)), "\u2581", "\u2581the"]
    backend = Tokenizer(models.Unigram([(piece, -1.0) for piece in pieces], unk_id=2))
    backend.pre_tokenizer = pre_tokenizers.Metaspace()
    backend.decoder = decoders.Metaspace()
    tokenizer = T5Tokenizer(
        tokenizer_object=backend, eos_token="</s>", pad_token="<pad>", unk_token="<unk>", extra_ids=0
    )
    tokenizer.save_pretrained(folder)
    model_config.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def wan_hub(tmp_path_factory) -> tuple[Path, Path]:
    """The repositories a FastWAM+G of the paper's preset reads, at small size: the Wan2.2 VAE
    and UMT5 encoder (Wan-AI/Wan2.2-TI2V-5B-Diffusers vae/ and text_encoder/), the UMT5
    tokenizer (google/umt5-xxl) and lerobot/fastwam_base."""
    from lerobot_gaussianwam.policies.tiny_wan import tiny_wan_text_encoder, tiny_wan_vae
    from test_gaussianwam_fastwam import _plain_tiny_fastwam, tiny_config

    root = tmp_path_factory.mktemp("wan")
    cache = root / "hub"
    diffusers_repo = root / "Wan2.2-TI2V-5B-Diffusers"
    tiny_wan_vae().vae.save_pretrained(diffusers_repo / "vae")  # config.json, diffusion_pytorch_model.safetensors
    tiny_wan_text_encoder().model.save_pretrained(diffusers_repo / "text_encoder")  # config.json, model.safetensors
    cache_repository(cache, "Wan-AI/Wan2.2-TI2V-5B-Diffusers", folder_files(diffusers_repo))
    umt5 = tiny_wan_text_encoder().model.config
    cache_repository(cache, "google/umt5-xxl", folder_files(t5_tokenizer(root / "umt5-xxl", umt5)))
    torch.manual_seed(7)
    _plain_tiny_fastwam(tiny_config()).save_pretrained(root / "fastwam_base")
    cache_repository(cache, "lerobot/fastwam_base", folder_files(root / "fastwam_base"))
    return cache, root


def test_the_full_preset_loads_the_wan_components_and_fastwam_base_by_their_hub_ids(wan_hub, tmp_path):
    """The paper's preset's loading code (``preset=full``: FastWAM's own Wan loaders) with the
    experts' sizes set small and ``--policy.base_weights=lerobot/fastwam_base``. (At the paper's
    size the base comes from ``base_model_id`` by itself: FastWAM takes it only for the published
    architecture, so that step does not run at this size.)"""
    cache, root = wan_hub
    code = f"""
import json, torch
from safetensors.torch import load_file
from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import (
    GaussianWamFastWamConfig, offline_preset_fields)
from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy
from test_gaussianwam_fastwam import training_batch
sizes = {{k: v for k, v in offline_preset_fields(7).items() if k != "base_model_id"}}
config = GaussianWamFastWamConfig(preset="full", device="cpu", base_weights="lerobot/fastwam_base", **sizes)
policy = GaussianWamFastWamPolicy(config)
root = "{root}"
def same(module, file):
    saved = load_file(file)
    return all(torch.equal(module.state_dict()[k], v) for k, v in saved.items())
ids, mask = policy.model.tokenizer("the cube", return_mask=True)  # \u2581the \u2581 c u b e </s>
loss, metrics = policy.forward(training_batch())
print(json.dumps({{
    "base_weights": config.base_weights,
    "vae": same(policy.model.vae.vae, root + "/Wan2.2-TI2V-5B-Diffusers/vae/diffusion_pytorch_model.safetensors"),
    "text_encoder": same(policy.model.text_encoder.model, root + "/Wan2.2-TI2V-5B-Diffusers/text_encoder/model.safetensors"),
    "base": same(policy, root + "/fastwam_base/model.safetensors"),
    "tokens": int(mask.sum()), "loss_finite": bool(torch.isfinite(loss)), "loss_sem": "loss_sem" in metrics,
}}))
"""
    result = json.loads(python_offline(code, cache, Path(__file__).parent).strip().splitlines()[-1])
    assert result == {
        "base_weights": "lerobot/fastwam_base",
        "vae": True,
        "text_encoder": True,
        "base": True,
        "tokens": 7,
        "loss_finite": True,
        "loss_sem": True,
    }


def test_cosmos_policys_frozen_vae_and_t5_load_by_their_hub_ids(tmp_path):
    """The full preset's frozen networks: Wan-AI/Wan2.1-T2V-1.3B-Diffusers vae/ and
    google-t5/t5-11b (encoder weights and tokenizer), at small size."""
    from lerobot_gaussianwam.policies.cosmos_policy.components import tiny_text_encoder, tiny_vae

    cache = tmp_path / "hub"
    tiny_vae().save_pretrained(tmp_path / "wan21" / "vae")
    cache_repository(cache, "Wan-AI/Wan2.1-T2V-1.3B-Diffusers", folder_files(tmp_path / "wan21"))
    encoder = tiny_text_encoder(32).encoder
    encoder.save_pretrained(tmp_path / "t5")
    cache_repository(cache, "google-t5/t5-11b", folder_files(t5_tokenizer(tmp_path / "t5", encoder.config)))
    code = f"""
import json, torch
from safetensors.torch import load_file
from test_cosmos_policy import features
from lerobot_gaussianwam.policies.cosmos_policy.configuration_cosmos_policy import CosmosConfig
from lerobot_gaussianwam.policies.cosmos_policy.modeling_cosmos_policy import FrozenComponents
frozen = FrozenComponents(CosmosConfig(device="cpu", **features(image_size=224)))
vae = load_file("{tmp_path}/wan21/vae/diffusion_pytorch_model.safetensors")
t5 = load_file("{tmp_path}/t5/model.safetensors")
latents = frozen.vae(torch.zeros(1, 3, 5, 64, 64))
text = frozen.text(["the cube"])
print(json.dumps({{"vae": all(torch.equal(frozen.vae.vae.state_dict()[k], v) for k, v in vae.items()),
                  "t5": all(torch.equal(frozen.text.encoder.state_dict()[k], v) for k, v in t5.items()),
                  "latents": list(latents.shape), "text": list(text.shape),
                  "padded": bool((text[0, 7:] == 0).all())}}))
"""
    result = json.loads(python_offline(code, cache, Path(__file__).parent).strip().splitlines()[-1])
    assert result == {"vae": True, "t5": True, "latents": [1, 16, 2, 8, 8], "text": [1, 512, 32], "padded": True}
