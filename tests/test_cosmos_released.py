"""Loading the released Cosmos Policy LIBERO checkpoint: its DiT under the original names,
its statistics and its pickled instruction embeddings, at tiny size (no weights are
reachable here)."""

import json
import os
import pickle

import pytest
import torch

from lerobot_gaussianwam.files import OutputRefused
from lerobot_gaussianwam.policies.cosmos_policy.components import TINY_DIT, build_transformer
from lerobot_gaussianwam.policies.cosmos_policy.released import (
    CONVERTED_EMBEDDINGS,
    convert_released_checkpoint,
    load_original_dit,
    read_dataset_statistics,
    read_t5_embeddings_pickle,
    released_config,
)


def original_state_dict(dit: dict, seed: int = 0) -> dict[str, torch.Tensor]:
    """A state dict named and shaped as the original MinimalV1LVGDiT's (cosmos-predict2),
    with the bookkeeping buffers the original checkpoint carries."""
    g = torch.Generator().manual_seed(seed)
    d = dit["num_attention_heads"] * dit["attention_head_dim"]
    head, text, lora, layers = (
        dit["attention_head_dim"],
        dit["text_embed_dim"],
        dit["adaln_lora_dim"],
        dit["num_layers"],
    )
    patch_values = 2 * 2
    shapes = {
        "x_embedder.proj.1.weight": (d, (dit["in_channels"] + 1) * patch_values),  # + the padding mask channel
        "t_embedder.1.linear_1.weight": (d, d),
        "t_embedder.1.linear_2.weight": (3 * d, d),
        "t_embedding_norm.weight": (d,),
        "final_layer.linear.weight": (patch_values * dit["out_channels"], d),
        "final_layer.adaln_modulation.1.weight": (lora, d),
        "final_layer.adaln_modulation.2.weight": (2 * d, lora),
    }
    for i in range(layers):
        block = f"blocks.{i}."
        for attention, kv_width in (("self_attn", d), ("cross_attn", text)):
            shapes |= {
                f"{block}{attention}.q_proj.weight": (d, d),
                f"{block}{attention}.k_proj.weight": (d, kv_width),
                f"{block}{attention}.v_proj.weight": (d, kv_width),
                f"{block}{attention}.output_proj.weight": (d, d),
                f"{block}{attention}.q_norm.weight": (head,),
                f"{block}{attention}.k_norm.weight": (head,),
            }
        shapes |= {f"{block}mlp.layer1.weight": (4 * d, d), f"{block}mlp.layer2.weight": (d, 4 * d)}
        for name in ("self_attn", "cross_attn", "mlp"):
            shapes |= {
                f"{block}adaln_modulation_{name}.1.weight": (lora, d),
                f"{block}adaln_modulation_{name}.2.weight": (3 * d, lora),
            }
    state = {f"net.{k}": torch.randn(shape, generator=g) for k, shape in shapes.items()}
    state |= {
        "net.pos_embedder.seq": torch.arange(256.0),
        "net.pos_embedder.dim_spatial_range": torch.arange(8.0),
        "net.pos_embedder.dim_temporal_range": torch.arange(4.0),
        "net.accum_video_sample_counter": torch.tensor(7),
        "net.accum_iteration": torch.tensor(45000),
        "net.blocks.0.self_attn.output_proj._extra_state": torch.zeros(0),
    }
    return state


def test_the_original_dit_names_load_strictly_into_diffusers_cosmos_transformer():
    transformer = build_transformer(TINY_DIT)
    state = original_state_dict(TINY_DIT)
    load_original_dit(transformer, state)
    own = transformer.state_dict()
    pairs = {
        "transformer_blocks.1.attn1.to_q.weight": "net.blocks.1.self_attn.q_proj.weight",
        "transformer_blocks.0.attn2.to_k.weight": "net.blocks.0.cross_attn.k_proj.weight",
        "transformer_blocks.0.attn2.to_out.0.weight": "net.blocks.0.cross_attn.output_proj.weight",
        "transformer_blocks.1.attn1.norm_k.weight": "net.blocks.1.self_attn.k_norm.weight",
        "transformer_blocks.0.norm1.linear_2.weight": "net.blocks.0.adaln_modulation_self_attn.2.weight",
        "transformer_blocks.1.norm3.linear_1.weight": "net.blocks.1.adaln_modulation_mlp.1.weight",
        "transformer_blocks.0.ff.net.0.proj.weight": "net.blocks.0.mlp.layer1.weight",
        "transformer_blocks.0.ff.net.2.weight": "net.blocks.0.mlp.layer2.weight",
        "patch_embed.proj.weight": "net.x_embedder.proj.1.weight",
        "time_embed.t_embedder.linear_2.weight": "net.t_embedder.1.linear_2.weight",
        "time_embed.norm.weight": "net.t_embedding_norm.weight",
        "norm_out.linear_2.weight": "net.final_layer.adaln_modulation.2.weight",
        "proj_out.weight": "net.final_layer.linear.weight",
    }
    for ours, original in pairs.items():
        assert torch.equal(own[ours], state[original]), ours
    converted_count = sum(1 for k in state if "pos_embedder" not in k and "accum_" not in k and "_extra_state" not in k)
    assert len(own) == converted_count


def test_a_checkpoint_of_another_size_or_kind_is_refused():
    transformer = build_transformer(TINY_DIT)
    with pytest.raises(ValueError, match="other shape .*patch_embed.proj.weight.*is dit_config the checkpoint's"):
        load_original_dit(transformer, original_state_dict({**TINY_DIT, "attention_head_dim": 32}))
    with pytest.raises(ValueError, match=r"missing \['transformer_blocks.1."):
        load_original_dit(transformer, original_state_dict({**TINY_DIT, "num_layers": 1}))
    with pytest.raises(ValueError, match="no 'net.' tensors among the checkpoint's 1 keys"):
        load_original_dit(transformer, {"weight": torch.zeros(1)})


def released_statistics() -> dict:
    return {
        **{
            f"actions_{s}": [float(i) + o for i in range(7)]
            for s, o in (("min", -1.0), ("max", 1.0), ("mean", 0.0), ("std", 0.5), ("median", 0.0))
        },
        **{
            f"proprio_{s}": [float(i) + o for i in range(9)]
            for s, o in (("min", -2.0), ("max", 2.0), ("mean", 0.0), ("std", 1.0), ("median", 0.0))
        },
    }


def test_the_released_statistics_become_lerobots_normalisation_stats(tmp_path):
    path = tmp_path / "libero_dataset_statistics.json"
    path.write_text(json.dumps(released_statistics()))
    stats = read_dataset_statistics(path)
    assert set(stats) == {"observation.state", "action"}
    torch.testing.assert_close(stats["action"]["min"], torch.arange(7.0) - 1)
    torch.testing.assert_close(stats["observation.state"]["max"], torch.arange(9.0) + 2)
    path.write_text(json.dumps({"actions_min": [0.0]}))
    with pytest.raises(
        ValueError,
        match=r"has no \['actions_max', 'proprio_min', 'proprio_max'\]: not a Cosmos Policy dataset statistics file",
    ):
        read_dataset_statistics(path)


def test_the_pickled_t5_embeddings_are_read_as_tensors_and_nothing_else(tmp_path):
    embeddings = {
        "put the bowl on the plate": torch.randn(1, 512, 1024).bfloat16(),
        "open the drawer": torch.randn(1, 512, 1024).bfloat16(),
    }
    path = tmp_path / "libero_t5_embeddings.pkl"
    with open(path, "wb") as handle:
        pickle.dump(embeddings, handle)  # as the original writes them
    read = read_t5_embeddings_pickle(path)
    assert set(read) == set(embeddings)
    torch.testing.assert_close(read["open the drawer"], embeddings["open the drawer"][0].float())

    class Exploit:
        def __reduce__(self):
            return (os.system, ("echo owned",))

    with open(path, "wb") as handle:
        pickle.dump({"x": Exploit()}, handle)
    with pytest.raises(pickle.UnpicklingError, match=r"(posix|os)\.system is not a tensor"):
        read_t5_embeddings_pickle(path)


def test_a_converted_release_loads_with_lerobot_and_acts_from_lerobots_libero_observation(tmp_path):
    """The conversion at tiny size: a release directory with the original files, converted,
    loaded by lerobot's factory like lerobot-eval loads it, then fed lerobot's 8-D state."""
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    release = tmp_path / "release"
    release.mkdir()
    torch.save(original_state_dict(TINY_DIT), release / "Cosmos-Policy-LIBERO-Predict2-2B.pt")
    (release / "libero_dataset_statistics.json").write_text(json.dumps(released_statistics()))
    instruction = "put the bowl on the plate"
    with open(release / "libero_t5_embeddings.pkl", "wb") as handle:
        pickle.dump({instruction: torch.randn(1, 32, 32).bfloat16()}, handle)
    output = convert_released_checkpoint(str(release), tmp_path / "converted", config=released_config(preset="tiny"))
    assert (output / CONVERTED_EMBEDDINGS).is_file() and json.loads((output / "config.json").read_text())[
        "type"
    ] == "cosmos_policy"
    with pytest.raises(
        OutputRefused,
        match=rf"^--output_dir={release} already exists and is not written by this package "
        "as a converted Cosmos Policy checkpoint",
    ):
        convert_released_checkpoint(str(release), release, config=released_config(preset="tiny"))
    assert sorted(p.name for p in release.iterdir()) == [
        "Cosmos-Policy-LIBERO-Predict2-2B.pt",
        "libero_dataset_statistics.json",
        "libero_t5_embeddings.pkl",
    ]

    policy = get_policy_class("cosmos_policy").from_pretrained(output)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(output))
    original = original_state_dict(TINY_DIT)
    assert torch.equal(
        policy.transformer.transformer_blocks[0].attn1.to_q.weight, original["net.blocks.0.self_attn.q_proj.weight"]
    )
    lerobot_state = torch.tensor([[0.0, 1.0, 2.0, 0.0, 0.0, 0.0, 3.0, 4.0]])  # eef_pos, axis-angle 0, gripper
    batch = preprocessor(
        {
            "observation.images.image": torch.rand(1, 3, 256, 256),
            "observation.images.image2": torch.rand(1, 3, 256, 256),
            "observation.state": lerobot_state,
            "task": [instruction],
        }
    )
    # [gripper 3, 4, eef 0, 1, 2, quaternion 0 0 0 1], min-max scaled with min = i - 2, max = i + 2
    released = torch.tensor([3.0, 4.0, 0.0, 1.0, 2.0, 0.0, 0.0, 0.0, 1.0])
    torch.testing.assert_close(batch["observation.state"], ((released - (torch.arange(9.0) - 2)) / 4 * 2 - 1)[None])
    actions = postprocessor(policy.select_action(batch))
    assert actions.shape == (1, 7) and torch.isfinite(actions).all()
    with pytest.raises(KeyError, match=r"no precomputed text embedding for \['open the drawer'\]"):
        policy.predict_action_chunk({**batch, "task": ["open the drawer"]})


def test_the_convert_cli_names_the_missing_release_file(tmp_path, capsys):
    from lerobot_gaussianwam.policies.cosmos_policy.released import main

    with pytest.raises(SystemExit) as exit_info:
        main([f"--source={tmp_path}", f"--output_dir={tmp_path / 'out'}"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == (
        f"lerobot-gaussianwam-cosmos-convert: {tmp_path} has no file matching 'libero_dataset_statistics.json'\n"
    )
    assert not (tmp_path / "out").exists()
