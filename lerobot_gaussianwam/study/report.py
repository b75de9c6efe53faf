"""The CPU study's report: tables and figures from the stage results, as measured."""

from __future__ import annotations

import dataclasses
import json
import re
import shlex
import statistics
from pathlib import Path

import torch

from ..files import atomic_write_bytes
from ..figures import save_figure
from ..benchmark.results import COLUMNS, markdown_table
from .records import stage_times
from .settings import (
    ARM_NAMES,
    BLIND_BASELINE,
    CURVE_CONDITIONS,
    DOSES,
    RELIANCE_PREFIX,
    SCENE_BLIND_BASELINE,
    STAGES,
    TRAINING_FIT,
)

BASELINE = "fastwam"
PRESET_MODELS = {
    "tiny": "video and action experts of 2 layers, hidden 32, seeded small Wan VAE and text encoder; about 1.4 s a "
    "step at batch 4 and 128 px on 2 CPU cores",
    "small": "video and action experts of 6 layers, 4 heads of 64, hidden 256 and 128, the tiny preset's VAE and text "
    "encoder; about 1.7 s a step at batch 4 and 64 px on 2 CPU cores",
    "full": "FastWAM as released, the Wan2.2 components",
}


def spread(values: list[float], digits: int = 3) -> str:
    """``mean ±h`` with h half the range over seeds (no ± for one seed)."""
    if not values:
        return "--"
    mean = statistics.fmean(values)
    if len(values) == 1:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ±{(max(values) - min(values)) / 2:.{digits}f}"


def command_line(config) -> str:
    """The command that runs this study again: the flags that differ from the defaults."""
    defaults = type(config)()
    flags = []
    for f in dataclasses.fields(config):
        value, default = getattr(config, f.name), getattr(defaults, f.name)
        if value != default and f.name != "stages":
            text = "[" + ",".join(map(str, value)) + "]" if isinstance(value, list) else str(value)
            flags.append(shlex.quote(f"--{f.name}={text}"))
    return " ".join(["python eval/cpu_study.py", *flags])


def _read(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _by_arm(config, models: dict, value) -> dict[str, list[float]]:
    """{arm: [value(result of seed) for each seed with a result]}."""
    return {
        arm: [value(models[f"{arm}_seed{s}"]) for s in config.seeds if f"{arm}_seed{s}" in models]
        for arm in config.arms
    }


def probe_section(config, probe: dict) -> str:
    models = probe["models"]
    header = ["Arm"]
    for layer in config.probe_layers:
        header += [f"layer {layer} depth R^2", f"layer {layer} AbsRel", f"layer {layer} k-NN class acc."]
    rows = []
    for arm in config.arms:
        row = [ARM_NAMES[arm]]
        for layer in config.probe_layers:
            for key, digits in (("r2", 3), ("abs_rel", 3), ("knn_class_accuracy", 3)):
                row.append(
                    spread(
                        _by_arm(config, models, lambda m, layer=layer, key=key: m["layers"][str(layer)][key])[arm],
                        digits,
                    )
                )
        rows.append(row)
    first = next(iter(models.values()))["layers"][str(config.probe_layers[-1])]["tokens"]
    classes = ", ".join(probe["vocabulary"])
    return (
        "## Depth probe and object classes in the tokens\n\n"
        "A linear (ridge) probe from the frozen current-observation tokens to the simulator's depth on the "
        "token grid, fitted on training-episode tokens and scored on held-out episodes "
        f"({first['train']} / {first['heldout']} valid tokens), and the accuracy of a 10-nearest-neighbour "
        f"(cosine) vote for the token's object class, neighbours from the training tokens. Classes: {classes}. "
        f"Layer {config.probe_layers[-1]} is the distilled (last) layer. Mean ±half-range over seeds "
        f"{config.seeds}.\n\n" + table(header, rows)
    )


# A policy relies on its images when another episode's raise its open-loop error by 10% or more.
RELIES_AT = 1.10


def _mean_error(result: dict, keys: list[str]) -> float:
    return statistics.fmean(e for key in keys for e in result[key])


def reliance(result: dict, images: str) -> float:
    """One policy's open-loop error on the clean held-out episodes shown ``images``
    (``other_episode`` or ``blank``), over its error with their own images."""
    return _mean_error(result, [f"{RELIANCE_PREFIX}{images}"]) / _mean_error(result, ["clean_0"])


def reliance_section(config, open_loop: dict) -> str:
    """Each arm's reliance on vision, stated before any comparison between arms: a policy that
    does not use its images cannot be more or less robust to what changes them."""
    models = open_loop["models"]
    if any(f"{RELIANCE_PREFIX}other_episode" not in result for result in models.values()):
        return (
            "## Reliance on vision\n\nNot measured: these open-loop results were made before the study measured "
            "it. Delete `results/open_loop.json` and run `--stages='[open_loop,report]'`: the recordings each "
            "model has been measured on are kept, the images of other episodes and black images are added.\n"
        )
    header = [
        "Arm",
        "own images",
        "another episode's",
        "black",
        "reliance (another's)",
        "reliance (black)",
        "training episodes",
    ]
    keys = ("clean_0", f"{RELIANCE_PREFIX}other_episode", f"{RELIANCE_PREFIX}blank")
    rows = []
    for arm in config.arms:
        row = [ARM_NAMES[arm]]
        for key in keys:
            row.append(spread(_by_arm(config, models, lambda m, key=key: _mean_error(m, [key]))[arm]))
        for images in ("other_episode", "blank"):
            row.append(spread(_by_arm(config, models, lambda m, images=images: reliance(m, images))[arm], 2))
        fits = _by_arm(config, models, lambda m: _mean_error(m, [TRAINING_FIT]) if TRAINING_FIT in m else None)
        row.append(spread(fits[arm]) if None not in fits[arm] else "--")
        rows.append(row)
    return (
        "## Reliance on vision\n\n"
        "Open-loop action error (as below) on the clean held-out episodes with each frame's own images, with "
        "those of the same step of another held-out episode (with the frame's own state and task), and with black "
        "images; reliance is the error's ratio to that with the frame's own images. The last column is the error "
        f"on the first {config.heldout_episodes} training episodes, with their own images: how well each policy "
        "fits what it was trained on. Mean ±half-range over seeds.\n\n"
        + table(header, rows)
        + f"\n{reliance_verdict(config, models)}\n"
        + blind_baseline_line(config, open_loop)
        + scene_blind_line(config, open_loop)
    )


def reliance_verdict(config, models: dict) -> str:
    blind = [
        ARM_NAMES[arm]
        for arm in config.arms
        if (values := _by_arm(config, models, lambda m: reliance(m, "other_episode"))[arm])
        and statistics.fmean(values) < RELIES_AT
    ]
    if len(blind) == len(config.arms):
        black = min(statistics.fmean(v) for v in _by_arm(config, models, lambda m: reliance(m, "blank")).values())
        if black >= RELIES_AT:
            return (
                f"No arm's error grows by {100 * (RELIES_AT - 1):.0f}% or more with another episode's images, but "
                f"black images multiply every arm's error by {black:.2f} or more: these policies use their images "
                "for what episodes share at the same step (where the arm is), not for what differs between their "
                "scenes, so the perturbation columns below test that use only."
            )
        return (
            f"No arm's error grows by {100 * (RELIES_AT - 1):.0f}% or more with another episode's images: these "
            "policies hardly act on what they see, so the perturbation columns below cannot separate arms that "
            "differ in how they see."
        )
    if blind:
        return (
            f"Below {RELIES_AT:.2f} (hardly acting on what they see): {', '.join(blind)}; their perturbation "
            "columns below say little."
        )
    return f"Every arm relies on its images (reliance {RELIES_AT:.2f} or more with another episode's)."


def clean_means(config, open_loop: dict) -> dict[str, float]:
    """{arm: its mean clean held-out error over seeds}, for the arms measured; the baselines'
    sentences set it against theirs."""
    clean = _by_arm(config, open_loop["models"], lambda m: _mean_error(m, ["clean_0"]))
    return {arm: statistics.fmean(values) for arm, values in clean.items() if values}


def blind_baseline_line(config, open_loop: dict) -> str:
    """The error of the predictor that sees the state and task but no image, against the arms':
    a policy above it has not yet learnt what needs no images, and its reliance then says more
    of its training than of its eyes."""
    errors = open_loop.get("baselines", {}).get(BLIND_BASELINE)
    if not errors:
        return ""
    baseline = statistics.fmean(errors)
    above = [ARM_NAMES[arm] for arm, mean in clean_means(config, open_loop).items() if mean > baseline]
    line = (
        "\nA predictor that sees the state and task but no image, playing the actions recorded after the "
        f"training frame of the same task with the nearest state, has an error of {baseline:.3f} on the same "
        "held-out frames."
    )
    if len(above) == len(config.arms):
        line += (
            " Every arm's error with its own images is above it: the policies have not yet learnt what the state "
            "and task alone tell, so a reliance near 1 says they are undertrained, not that the images could "
            "not help them."
        )
    elif above:
        line += f" Above it with their own images: {', '.join(above)}."
    return line + "\n"


def scene_blind_line(config, open_loop: dict) -> str:
    """The error of playing what followed the same step of the task's training episodes, against
    the arms': what a policy blind to the scene errs by, and so the most that reliance on another
    episode's images can show of its use of the scene."""
    errors = open_loop.get("baselines", {}).get(SCENE_BLIND_BASELINE)
    if not errors:
        return ""
    baseline = statistics.fmean(errors)
    means = list(clean_means(config, open_loop).values())
    line = (
        "\nPlaying the actions recorded from the same step of each training episode of the task (mean error over "
        f"them), which needs neither the state nor the images, has an error of {baseline:.3f}: the task's "
        "demonstrations lie that far apart at one step, so a policy that plays its task's motion step by step, "
        "blind to what differs between scenes, errs about that much, and seeing the scene can take off about that at most."
    )
    if means and min(means) > baseline:
        line += (
            f" Every arm's error with its own images is above it (the lowest {min(means):.3f}): they have not yet "
            "learnt their task's motion, so another episode's images, which show the same step, cannot yet show "
            "whether they would use the scene."
        )
    return line + "\n"


# The learning curve's measures, named in its table and figure.
CURVE_MEASURES = dict(
    zip(CURVE_CONDITIONS, ("own images", "another episode's", "black", "training episodes"), strict=True)
)


def curve_points(config, open_loop: dict, name: str) -> dict[int, dict]:
    """One model's open-loop results by training step: every checkpoint kept, then the last."""
    points = {int(step): result for step, result in open_loop["curves"][name].items()}
    return {**points, config.steps: open_loop["models"][name]}


def learning_curve_section(config, open_loop: dict, figure: Path, title: str = "Learning curve") -> str:
    """Each model's held-out error and reliance at every checkpoint lerobot-train kept: does it
    begin to use its images once it fits what the state and task tell?"""
    header = ["Model", "step", *CURVE_MEASURES.values(), "reliance (another's)", "reliance (black)"]
    rows = []
    for arm in config.arms:
        for seed in config.seeds:
            for step, result in sorted(curve_points(config, open_loop, f"{arm}_seed{seed}").items()):
                errors = [f"{_mean_error(result, [key]):.3f}" for key in CURVE_MEASURES]
                ratios = [f"{reliance(result, images):.2f}" for images in ("other_episode", "blank")]
                rows.append([f"{ARM_NAMES[arm]}, seed {seed}", str(step), *errors, *ratios])
    found = open_loop.get("baselines", {})
    blind, same_step = found.get(BLIND_BASELINE), found.get(SCENE_BLIND_BASELINE)
    return (
        f"## {title}\n\n"
        f"The reliance table's measures at every checkpoint lerobot-train kept (`--save_freq={config.save_freq}`); "
        f"the last, at step {config.steps}, is the policy that every other section measures."
        + (
            f" The image-blind predictor's error on the same held-out frames: {statistics.fmean(blind):.3f}."
            if blind
            else ""
        )
        + (f" The same-step replay's: {statistics.fmean(same_step):.3f}." if same_step else "")
        + "\n\n"
        + table(header, rows)
        + f"\n![learning curve]({figure})\n"
    )


def learning_curve_figure(config, open_loop: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(config.arms), figsize=(3.4 * len(config.arms), 2.6), sharey=True, squeeze=False)
    found = open_loop.get("baselines", {})
    lines = {"image-blind predictor": found.get(BLIND_BASELINE), "same-step replay": found.get(SCENE_BLIND_BASELINE)}
    for ax, arm in zip(axes[0], config.arms, strict=True):
        for number, (key, label) in enumerate(CURVE_MEASURES.items()):
            for seed in config.seeds:
                points = sorted(curve_points(config, open_loop, f"{arm}_seed{seed}").items())
                means = [_mean_error(result, [key]) for _, result in points]
                ax.plot(
                    [step for step, _ in points],
                    means,
                    marker="o",
                    color=f"C{number}",
                    label=label if seed == config.seeds[0] else None,
                )
        for (label, errors), style in zip(lines.items(), ("--", ":"), strict=True):
            if errors:
                ax.axhline(statistics.fmean(errors), color="gray", linestyle=style, label=label)
        ax.set_title(ARM_NAMES[arm], fontsize=8)
        ax.set_xlabel("training step")
    axes[0][0].set_ylabel("action chunk MAE")
    axes[0][-1].legend(fontsize=6)
    fig.tight_layout()
    return save_figure(fig, path)


def open_loop_section(config, open_loop: dict, figure: Path | None) -> str:
    models = open_loop["models"]
    columns = [("Clean", ["clean_0"])] + [
        (name, [f"{d}_{level}" for level in config.levels]) for name, d in COLUMNS if d in config.dimensions
    ]
    perturbed = [f"{d}_{level}" for d in config.dimensions for level in config.levels]

    header = ["Arm", *(name for name, _ in columns)] + (["Perturbed (all)", "Perturbed / clean"] if perturbed else [])
    rows = []
    for arm in config.arms:
        row = [ARM_NAMES[arm]]
        for _, keys in columns:
            row.append(spread(_by_arm(config, models, lambda m, keys=keys: _mean_error(m, keys))[arm]))
        if perturbed:
            row.append(spread(_by_arm(config, models, lambda m: _mean_error(m, perturbed))[arm]))
            ratio = _by_arm(config, models, lambda m: _mean_error(m, perturbed) / _mean_error(m, ["clean_0"]))
            row.append(spread(ratio[arm], 2))
        rows.append(row)
    text = (
        "## Open-loop action error under perturbation\n\n"
        "Mean absolute error of each policy's action chunk (every step of it that the episode still has, all 7 "
        "action dimensions, actions in [-1, 1]) against the scripted controller's recorded actions, at every "
        f"{config.open_loop_stride}th frame of the {config.heldout_episodes} held-out {config.episode_length}-step "
        f"episodes; the perturbed columns average levels {config.levels}, each recorded from the same init states "
        "and controller seeds. Lower is better. Mean ±half-range over seeds.\n\n" + table(header, rows)
    )
    if figure is not None:
        text += f"\n![open-loop error by level]({figure})\n"
    return text


def open_loop_figure(config, open_loop: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = open_loop["models"]
    dims = [d for _, d in COLUMNS if d in config.dimensions]
    fig, axes = plt.subplots(1, len(dims), figsize=(2.2 * len(dims), 2.6), sharey=True, squeeze=False)
    for ax, dimension in zip(axes[0], dims, strict=True):
        for arm in config.arms:
            levels = [0, *config.levels]
            keys = ["clean_0", *(f"{dimension}_{level}" for level in config.levels)]
            means = [
                statistics.fmean(statistics.fmean(models[f"{arm}_seed{s}"][k]) for s in config.seeds) for k in keys
            ]
            ax.plot(levels, means, marker="o", label=ARM_NAMES[arm])
        ax.set_title(dimension)
        ax.set_xlabel("level")
    axes[0][0].set_ylabel("action chunk MAE")
    axes[0][-1].legend(fontsize=6)
    return save_figure(fig, path)


def tsne_figure(config, results_dir: Path, vocabulary: list[str], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE

    seed = config.seeds[0]
    fig, axes = plt.subplots(1, len(config.arms), figsize=(3.4 * len(config.arms), 3.4), squeeze=False)
    cmap = plt.get_cmap("tab20")
    for ax, arm in zip(axes[0], config.arms, strict=True):
        saved = torch.load(results_dir / f"tokens_{arm}_seed{seed}.pt")
        points = TSNE(n_components=2, perplexity=30, init="pca", random_state=0).fit_transform(saved["tokens"].numpy())
        for label in sorted(set(saved["classes"].tolist())):
            chosen = (saved["classes"] == label).numpy()
            colour = cmap((2 * label) % 20 + (label // 10) % 2)  # tab20's ten dark colours, then its light ones
            ax.scatter(points[chosen, 0], points[chosen, 1], s=3, color=colour, label=vocabulary[label])
        ax.set_title(f"{ARM_NAMES[arm]} (layer {saved['layer']})", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0][-1].legend(fontsize=6, markerscale=3, loc="center left", bbox_to_anchor=(1, 0.5))
    return save_figure(fig, path)


def training_section(config, train: dict) -> str:
    def final(losses: list[float]) -> float:
        return statistics.fmean(losses[-3:]) if losses else float("nan")

    rows = [
        [
            ARM_NAMES[arm],
            spread(
                [final(train["losses"][f"{arm}_seed{s}"]) for s in config.seeds if f"{arm}_seed{s}" in train["losses"]]
            ),
        ]
        for arm in config.arms
    ]
    return (
        "## Training\n\nlerobot-train's logged loss (FastWAM's loss plus lambda_g * L_G where distilled), "
        "mean of the last three logs.\n\n" + table(["Arm", "final training loss"], rows)
    )


def demonstrations_line(config, demonstrations: dict) -> str:
    completed, episodes = demonstrations["completed"], demonstrations["episodes"]
    line = (
        f"Demonstrations: the scripted controller's, at most {config.episode_length} steps each (an episode stops when "
        f"its task is done); {completed} of the {episodes} training episodes complete their task."
    )
    if not completed:
        line += (
            " So the policies have no completed task to imitate, and a closed-loop success of 0 says nothing of how "
            "they see."
        )
    return line + "\n"


def closed_loop_section(config, closed: dict) -> str:
    rows = {
        f"{ARM_NAMES[name.rsplit('_seed', 1)[0]]} (seed {name.rsplit('_seed', 1)[1]})": table
        for name, table in closed["tables"].items()
    }
    dims = ", ".join(config.closed_loop_dimensions)
    count = config.closed_loop_episodes
    episodes = "one episode" if count == 1 else f"{count} episodes"
    perturbed = any(d != "clean" for d in config.closed_loop_dimensions)
    level = f" at level {config.closed_loop_level}" if perturbed else ""
    return (
        "## Closed loop\n\n"
        f"Success rate (%) of `eval/run_benchmark.py`'s rollouts (lerobot-eval's `eval_policy`), {config.suite} tasks "
        f"{config.closed_loop_task_ids}, {episodes} each, {config.closed_loop_episode_length} steps, dimensions {dims}"
        f"{level}. {closed_loop_scenes(config)}\n\n" + markdown_table(rows)
    )


def closed_loop_scenes(config) -> str:
    """Which init states the rollouts start from, and whether the policies were trained on them."""
    first = config.closed_loop_first_init_state
    last = first + config.closed_loop_episodes - 1
    states = f"init state {first}" if first == last else f"init states {first}-{last}"
    # training episode e is the recorder's task task_ids[e % n] from init state e
    seen = [
        e
        for e in range(first, min(last + 1, config.train_episodes))
        if config.task_ids[e % len(config.task_ids)] in config.closed_loop_task_ids
    ]
    if not seen:
        return f"The episodes start from {states}: no rollout starts from a scene its task was trained on."
    rollouts = len(config.closed_loop_task_ids) * config.closed_loop_episodes
    return (
        f"The episodes start from {states}: {len(seen)} of the {rollouts} rollouts a cell has start from a scene "
        f"their task was trained on (init states {seen})."
    )


VISUAL_DIMENSIONS = ("camera", "light", "background", "noise")  # change the images only, not the state


def _paired(config, models: dict, arm: str, value) -> list[float]:
    """value(arm) - value(baseline) per seed that both have (same data, same seeds)."""
    return [
        value(models[f"{arm}_seed{s}"]) - value(models[f"{BASELINE}_seed{s}"])
        for s in config.seeds
        if f"{arm}_seed{s}" in models and f"{BASELINE}_seed{s}" in models
    ]


def _half_range(values: list[float]) -> float:
    return (max(values) - min(values)) / 2 if len(values) > 1 else float("nan")


def logged(log: Path, name: str) -> list[float]:
    """Every value of ``name`` (``loss_video``, ``loss_sem``, ...) lerobot-train logged, in order."""
    text = log.read_text() if log.is_file() else ""
    return [float(value) for value in re.findall(rf"\b{name}:([0-9.eE+-]+)", text)]


def _final_terms(log: Path) -> dict[str, float]:
    """The distillation terms lerobot-train logged last (loss_sem, loss_depth, loss_alpha)."""
    return {name: values[-1] for name in ("loss_sem", "loss_depth", "loss_alpha") if (values := logged(log, name))}


def reading_section(config, stage: dict, paths) -> str:
    """The differences to the undistilled arm, next to the spread between its own seeds:
    what the numbers above say, computed, with nothing chosen by hand."""
    if BASELINE not in config.arms:
        return ""
    lines = []
    last = str(config.probe_layers[-1])
    if stage["probe"]:
        models = stage["probe"]["models"]
        for key, name in (("r2", "depth-probe R^2"), ("knn_class_accuracy", "k-NN class accuracy")):
            spread_base = _half_range(_by_arm(config, models, lambda m, key=key: m["layers"][last][key])[BASELINE])
            for arm in config.arms:
                if arm != BASELINE:
                    deltas = _paired(config, models, arm, lambda m, key=key: m["layers"][last][key])
                    if deltas:
                        lines.append(
                            f"- {ARM_NAMES[arm]} - FastWAM, layer {last} {name}: "
                            f"{', '.join(f'{d:+.3f}' for d in deltas)} (seeds {config.seeds}); FastWAM's own "
                            f"seeds differ by ±{spread_base:.3f}."
                        )
    if stage["open_loop"]:
        models = stage["open_loop"]["models"]
        visual = [d for d in VISUAL_DIMENSIONS if d in config.dimensions]

        def shift(result: dict) -> float:  # the largest relative change of the error under an image-only dimension
            clean = statistics.fmean(result["clean_0"])
            return max(
                abs(statistics.fmean(result[f"{d}_{level}"]) - clean) / clean for d in visual for level in config.levels
            )

        if visual:
            worst = max(shift(m) for m in models.values())
            line = (
                f"- Under the image-only dimensions ({', '.join(visual)}) no policy's open-loop error moves by "
                f"more than {100 * worst:.2f}% of its clean error at any level"
            )
            if worst < 0.01:
                line += ": the policies hardly act on what they see, so these columns cannot separate the arms"
            lines.append(line + ".")
    if stage["train"]:
        seed = config.seeds[0]
        terms = {
            arm: _final_terms(paths.root / "logs" / f"train_{arm}_seed{seed}.log")
            for arm in config.arms
            if arm != BASELINE
        }
        for arm, values in terms.items():
            losses = stage["train"]["losses"].get(f"{arm}_seed{seed}", [])
            if values and losses:
                weights = term_weights(paths.checkpoint(arm, seed) / "config.json")
                weighted = sum(weights[name] * value for name, value in values.items() if name in weights)
                listed = ", ".join(f"{k} {v:.3f}" for k, v in values.items())
                lines.append(
                    f"- {ARM_NAMES[arm]}, seed {seed}, last logged distillation terms: {listed}; weighted as "
                    f"this policy trained them they add {weighted:.4f} to a logged training loss of "
                    f"{losses[-1]:.3f}."
                )
    if not lines:
        return ""
    return "## Reading\n\nComputed from the tables above:\n\n" + "\n".join(lines) + "\n"


def dose_measures(config, stage: dict, paths) -> dict[str, object]:
    """{what: value(arm, seed) or None where not measured}, for the dose arms."""
    last = str(config.probe_layers[-1])
    probe = (stage["probe"] or {}).get("models", {})
    loop = (stage["open_loop"] or {}).get("models", {})

    def from_results(results: dict, value):
        return lambda arm, seed: value(results[f"{arm}_seed{seed}"]) if f"{arm}_seed{seed}" in results else None

    def final_logged(name: str):
        def value(arm, seed):
            values = logged(paths.root / "logs" / f"train_{arm}_seed{seed}.log", name)
            return statistics.fmean(values[-3:]) if values else None

        return value

    measures = {
        f"depth-probe R^2, layer {last}": from_results(probe, lambda m: m["layers"][last]["r2"]),
        f"k-NN class accuracy, layer {last}": from_results(probe, lambda m: m["layers"][last]["knn_class_accuracy"]),
        "open-loop error, clean": from_results(loop, lambda m: _mean_error(m, ["clean_0"])),
    }
    for _, dimension in COLUMNS:
        if dimension in config.dimensions:
            keys = [f"{dimension}_{level}" for level in config.levels]
            measures[f"open-loop error, {dimension}"] = from_results(loop, lambda m, keys=keys: _mean_error(m, keys))
    measures["reliance on vision"] = from_results(
        loop, lambda m: reliance(m, "other_episode") if f"{RELIANCE_PREFIX}other_episode" in m else None
    )
    measures["training loss_video"] = final_logged("loss_video")
    measures["training loss_action"] = final_logged("loss_action")
    for term in ("loss_sem", "loss_depth", "loss_alpha"):  # how well the heads fit their targets; none at 0
        measures[f"training {term}"] = final_logged(term)
    return measures


def dose_arms(config) -> list[str]:
    return sorted((arm for arm in config.arms if arm in DOSES), key=DOSES.get)


def dose_section(config, stage: dict, paths, figure: Path, link: Path) -> str:
    """Each measure against lambda_g over the arms that differ only in it, per seed and its mean."""
    arms = dose_arms(config)
    measures = dose_measures(config, stage, paths)
    rows = []
    for name, value in measures.items():
        row = [name]
        for arm in arms:
            values = [v for s in config.seeds if (v := value(arm, s)) is not None]
            row.append(spread(values))
        rows.append(row)
    header = ["measure", *(f"lambda_g {DOSES[arm]:g}" for arm in arms)]
    dose_figure(config, arms, measures, figure)
    return (
        "## Dose of distillation\n\n"
        f"The arms that differ only in lambda_g (the three terms together, at the paper's weights), seeds "
        f"{config.seeds}; the training losses are the mean of the last three logs. Mean ±half-range over seeds.\n\n"
        + table(header, rows)
        + f"\n![measures against lambda_g]({link})\n"
    )


def dose_figure(config, arms: list[str], measures: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = 4
    count = len(measures)
    fig, axes = plt.subplots(-(-count // columns), columns, figsize=(3.0 * columns, 2.4 * -(-count // columns)))
    axes = list(getattr(axes, "flat", [axes]))
    doses = [DOSES[arm] for arm in arms]
    for ax, (name, value) in zip(axes, measures.items()):
        means = []
        for arm, dose in zip(arms, doses, strict=True):
            values = [v for s in config.seeds if (v := value(arm, s)) is not None]
            ax.scatter([dose] * len(values), values, s=10, color="tab:blue", alpha=0.6)
            means.append(statistics.fmean(values) if values else float("nan"))
        ax.set_title(name, fontsize=8)
        if all(mean != mean for mean in means):  # NaN everywhere: a stage that did not run
            ax.text(0.5, 0.5, "not measured", ha="center", va="center", transform=ax.transAxes, fontsize=8)
            ax.axis("off")
            continue
        ax.plot(doses, means, color="tab:blue")
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_xticks(doses, [f"{dose:g}" for dose in doses], fontsize=7)
        ax.set_xlabel("lambda_g", fontsize=7)
    for ax in axes[count:]:
        ax.axis("off")
    fig.tight_layout()
    return save_figure(fig, path)


def term_weights(policy_config: Path) -> dict[str, float]:
    """The weight of each logged distillation term in the training loss, lambda_g * lambda_x,
    from a trained policy's own ``config.json`` (0 for a switched-off term)."""
    values = json.loads(policy_config.read_text())
    alpha_on = values["use_alpha_loss"] and values["distill_mode"] == "gaussian"  # direct 2D has no coverage target
    return {
        "loss_sem": values["lambda_g"] * values["lambda_sem"] * values["use_semantic_loss"],
        "loss_depth": values["lambda_g"] * values["lambda_depth"] * values["use_depth_loss"],
        "loss_alpha": values["lambda_g"] * values["lambda_alpha"] * alpha_on,
    }


def write_report(config, paths) -> Path:
    report = Path(config.report)
    figures = report.with_suffix("")
    figures.mkdir(parents=True, exist_ok=True)
    relative = Path(figures.name)
    stage = {
        name: _read(paths.result(name))
        for name in ("record", "precompute", "train", "probe", "open_loop", "closed_loop")
    }
    settings = json.dumps(config.settings(), indent=1)
    parts = [
        f"# {'CPU' if config.device == 'cpu' else 'GPU'} study: what Gaussian distillation changes in a small FastWAM\n\n"
        "Generated by the command below from its own runs; every number is as measured. The settings were "
        "fixed before the run (`settings.json` of the output directory) and are the same for every arm.\n\n"
        f"```\n{command_line(config)}\n```\n\n"
        f"Model: the {config.preset} FastWAM preset (`--policy.preset={config.preset}`; {PRESET_MODELS[config.preset]}). "
        "Targets: the simulator teacher (exact depth and cameras, segmentation codes as semantics), fitted "
        f"{config.fit_steps} steps. Arms differ only in their distillation flags (`ARMS` in "
        "`lerobot_gaussianwam/study/settings.py`).\n\n"
        f"<details><summary>settings.json</summary>\n\n```json\n{settings}\n```\n</details>\n"
    ]
    if stage["record"] and "demonstrations" in stage["record"]:
        parts.append(demonstrations_line(config, stage["record"]["demonstrations"]))
    if stage["open_loop"]:
        parts.append(reliance_section(config, stage["open_loop"]))
        if "curves" in stage["open_loop"]:
            curve = learning_curve_figure(config, stage["open_loop"], figures / "learning_curve.png")
            parts.append(learning_curve_section(config, stage["open_loop"], relative / curve.name))
    if stage["train"]:
        parts.append(training_section(config, stage["train"]))
    if stage["probe"]:
        parts.append(probe_section(config, stage["probe"]))
        tsne = tsne_figure(config, paths.results, stage["probe"]["vocabulary"], figures / "tsne.png")
        parts.append(
            f"\n![t-SNE of held-out tokens]({relative / tsne.name})\n\n"
            f"t-SNE (perplexity 30, PCA init, seed 0) of {config.tsne_tokens} held-out tokens of the last "
            f"probed layer, seed {config.seeds[0]}'s policy of each arm, coloured by object class.\n"
        )
    if stage["open_loop"]:
        figure = open_loop_figure(config, stage["open_loop"], figures / "open_loop.png") if config.dimensions else None
        parts.append(open_loop_section(config, stage["open_loop"], relative / figure.name if figure else None))
    if len(dose_arms(config)) >= 3 and (stage["train"] or stage["probe"] or stage["open_loop"]):
        parts.append(dose_section(config, stage, paths, figures / "dose.png", relative / "dose.png"))
    if stage["closed_loop"]:
        parts.append(closed_loop_section(config, stage["closed_loop"]))
    parts.append(reading_section(config, stage, paths))
    seconds = stage_times(paths)
    timing = [[name, f"{seconds[name] / 60:.1f}"] for name in STAGES if name in seconds]
    total = sum(seconds.values())
    parts.append(
        f"## Wall time\n\nOn the machine that ran it (device {config.device}), minutes per stage, summed over every run of the "
        "stage that did work (an interrupted or widened stage runs again on what is missing).\n\n"
        + table(["stage", "minutes"], [*timing, ["total", f"{total / 60:.1f}"]])
    )
    atomic_write_bytes(report, "\n".join(parts).encode())
    return report
