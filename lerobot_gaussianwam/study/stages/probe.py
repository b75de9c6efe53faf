"""Stage 4: the depth probe and the object-class k-NN on frozen current-observation tokens."""

from __future__ import annotations

import re
from pathlib import Path

import torch

from ..loading import load_dataset, load_policy
from ..probes import balanced_subsample, capture_observation_tokens, depth_probe, knn_accuracy, token_classes
from ..records import read_json, write_json
from ..settings import StudyConfig, StudyPaths


def body_class(body: str) -> str:
    """The object class of a MuJoCo body of a LIBERO scene: the robot, the table, the
    room, or the object's name without its instance number."""
    if body.startswith(("robot0", "gripper0", "mount0")):
        return "robot"
    if "table" in body:
        return "table"
    if body in ("", "world") or any(word in body for word in ("floor", "wall")):
        return "room"
    return re.sub(r"(_\d+)?(_main)?$", "", body)


def class_maps(root: Path, indices: list[int], cameras: list[str], vocabulary: list[str]) -> torch.Tensor:
    """Per-pixel class ids [B, V, H, W] of frames ``indices`` from the simulator channels,
    in the stored images' frame, -1 where nothing is."""
    from ...image_frame import CAMERA, convert
    from ...sim_channels import SimChannels, episode_geom_bodies

    channels = SimChannels(root)
    segmentation = channels.batch(indices, cameras, ("segmentation",))["segmentation"].long()  # [B, V, H, W] geom ids
    episodes = load_dataset(root).hf_dataset["episode_index"]
    out = torch.full_like(segmentation, -1)
    lookup: dict[int, torch.Tensor] = {}
    for row, index in enumerate(indices):
        episode = int(episodes[index])
        if episode not in lookup:
            lookup[episode] = torch.tensor(
                [vocabulary.index(body_class(b)) for b in episode_geom_bodies(root, episode)]
            )
        geoms = segmentation[row]
        out[row] = torch.where(geoms >= 0, lookup[episode][geoms.clamp_min(0)], -1)
    return convert(out, CAMERA, channels.image_frame)  # the channels are of their cameras


def class_vocabulary(roots: list[Path]) -> list[str]:
    from ...sim_channels import SIM_CHANNELS_DIR, episode_geom_bodies

    names = set()
    for root in roots:
        for path in sorted((root / SIM_CHANNELS_DIR).glob("episode_*.safetensors")):
            names |= {body_class(b) for b in episode_geom_bodies(root, int(path.stem.split("_")[1]))}
    return sorted(names)


def token_features(
    policy, preprocessor, dataset, indices: list[int], layers: list[int], batch_size: int = 8
) -> dict[int, torch.Tensor]:
    """Current-observation tokens [N, frames, h, w, D] of the frames ``indices`` per layer (0-based)."""
    from torch.utils.data import default_collate

    parts: dict[int, list[torch.Tensor]] = {layer: [] for layer in layers}
    torch.manual_seed(0)
    for first in range(0, len(indices), batch_size):
        batch = preprocessor(default_collate([dataset[i] for i in indices[first : first + batch_size]]))
        for layer, tokens in capture_observation_tokens(policy, batch, layers).items():
            parts[layer].append(tokens.float().cpu())  # the probes fit on the CPU, whatever the policy's device
    return {layer: torch.cat(chunks) for layer, chunks in parts.items()}


def probe_sets(config: StudyConfig, paths: StudyPaths) -> dict[str, tuple[Path, int]]:
    """The probe's two sets: (dataset root, frame stride) of the training and held-out frames."""
    return {
        "train": (paths.train_data, config.probe_train_stride),
        "heldout": (paths.heldout, config.probe_heldout_stride),
    }


def probe_targets(config: StudyConfig, paths: StudyPaths, layout, vocabulary: list[str]) -> dict[str, tuple]:
    """What the probe scores tokens against, per set: the frame indices, the simulator's depth on
    the token grid and where it is valid (the direct 2D maps of the set's cache), and each token's
    object class. The same for every model, so computed once."""
    from ...cache import GaussianCache

    targets = {}
    for name, (root, stride) in probe_sets(config, paths).items():
        indices = list(range(0, load_dataset(root).num_frames, stride))
        direct = GaussianCache(root / "gaussian_cache").lookup(torch.tensor(indices), direct=True)
        classes = token_classes(class_maps(root, indices, list(layout.cameras), vocabulary), layout, len(vocabulary))
        targets[name] = (indices, direct["depth"], direct["valid"] & (direct["depth"] > 0), classes)
    return targets


def probe_one(config: StudyConfig, paths: StudyPaths, arm: str, seed: int, vocabulary: list[str], shared: dict) -> dict:
    """One model's probe scores. ``shared`` keeps what every model's probe reads the same
    (the targets, the datasets with the policy's frame offsets) across calls."""
    policy, preprocessor, _ = load_policy(paths.checkpoint(arm, seed))
    if "targets" not in shared:
        shared["targets"] = probe_targets(config, paths, policy.config.token_layout, vocabulary)
        shared["datasets"] = {
            name: load_dataset(root, policy.config) for name, (root, _) in probe_sets(config, paths).items()
        }
    layers = [layer - 1 for layer in config.probe_layers]
    sets = {}
    for name, (indices, depth, valid, classes) in shared["targets"].items():
        tokens = token_features(policy, preprocessor, shared["datasets"][name], indices, layers)
        sets[name] = (tokens, depth, valid, classes)
    result = {"layers": {}}
    for layer in layers:
        (train_tokens, train_depth, train_valid, train_classes) = sets["train"]
        (test_tokens, test_depth, test_valid, test_classes) = sets["heldout"]
        d = train_tokens[layer].shape[-1]
        scores = depth_probe(
            train_tokens[layer][train_valid].reshape(-1, d),
            train_depth[train_valid],
            test_tokens[layer][test_valid].reshape(-1, d),
            test_depth[test_valid],
            config.probe_ridge,
        )
        has_train, has_test = train_classes >= 0, test_classes >= 0
        scores["knn_class_accuracy"] = knn_accuracy(
            train_tokens[layer][has_train],
            train_classes[has_train],
            test_tokens[layer][has_test],
            test_classes[has_test],
        )
        scores["tokens"] = {"train": int(train_valid.sum()), "heldout": int(test_valid.sum())}
        result["layers"][str(layer + 1)] = scores
    # The held-out tokens of the last probed layer for the t-SNE picture: a fixed subsample.
    last = layers[-1]
    test_tokens, test_classes = sets["heldout"][0][last], sets["heldout"][3]
    keep = test_classes >= 0
    flat_tokens, flat_classes = test_tokens[keep], test_classes[keep]
    chosen = balanced_subsample(flat_classes, config.tsne_tokens)
    torch.save(
        {"tokens": flat_tokens[chosen], "classes": flat_classes[chosen], "layer": last + 1},
        paths.results / f"tokens_{arm}_seed{seed}.pt",
    )
    return result


def probe(config: StudyConfig, paths: StudyPaths) -> dict:
    vocabulary = class_vocabulary([paths.train_data, paths.heldout])
    results, shared = {}, {}
    for arm in config.arms:
        for seed in config.seeds:
            path = paths.result("probe", f"{arm}_seed{seed}")
            if not path.is_file():
                print(f"probing {arm} seed {seed}", flush=True)
                write_json(path, probe_one(config, paths, arm, seed, vocabulary, shared))
            results[f"{arm}_seed{seed}"] = read_json(path)
    return {"vocabulary": vocabulary, "models": results}
