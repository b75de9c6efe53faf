"""eval/cpu_study.py end to end at a small size: every stage, the report, and a rerun
that skips what is finished."""

import ast
import json
import shutil
import sys
from pathlib import Path

import pytest

from cli import run_cli
from lerobot_gaussianwam.study.records import log_stage_time, stage_times
from lerobot_gaussianwam.study.settings import DATA_SETTINGS, StudyPaths

ROOT = Path(__file__).resolve().parents[1]
STUDY = [sys.executable, str(ROOT / "eval" / "cpu_study.py")]

SMALL = [
    "--task_ids=[0]",
    "--train_episodes=2",
    "--heldout_episodes=2",
    "--heldout_first_init_state=10",
    "--episode_length=16",
    "--dimensions=[noise]",
    "--levels=[5]",
    "--arms=[fastwam,gaussianwam]",
    "--seeds=[0]",
    "--steps=2",
    "--save_freq=1",  # a checkpoint on the way: the learning curve
    "--batch_size=2",
    "--tsne_tokens=60",
    "--probe_train_stride=2",
    "--open_loop_stride=8",
    "--closed_loop_dimensions=[clean]",
    "--closed_loop_episode_length=4",
    "--closed_loop_episodes=2",
    "--closed_loop_task_ids=[0]",
    "--fit_steps=5",
    "--image_size=64",
]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    command = [*STUDY, f"--output_dir={root / 'out'}", f"--report={root / 'doc' / 'study.md'}", *SMALL]
    run = run_cli(command, cwd=root, timeout=1500)
    return root, command, run


def test_every_stage_runs_and_the_report_holds_each_arms_measurements(study):
    root, _, run = study
    report = (root / "doc" / "study.md").read_text()
    for section in (
        "## Reliance on vision",
        "## Training",
        "## Depth probe",
        "## Open-loop action error",
        "## Closed loop",
        "## Reading",
        "## Wall time",
    ):
        assert section in report
    assert "| closed_loop | " in report.split("## Wall time")[1]
    assert (
        "libero_object tasks [0], 2 episodes each, 4 steps, dimensions clean. The episodes start from init states "
        "0-1: 2 of the 2 rollouts a cell has start from a scene their task was trained on (init states [0, 1])."
        in report
    )
    for model in ("fastwam_seed0", "gaussianwam_seed0"):
        episodes = (root / "out" / "closed_loop" / model / "episodes.jsonl").read_text().splitlines()
        assert len(episodes) == 2
    assert "- FastWAM + GaussianWAM - FastWAM, layer 2 depth-probe R^2: " in report  # paired by seed
    for arm in ("| FastWAM |", "| FastWAM + GaussianWAM |"):
        assert report.count(arm) == 4  # reliance, training, probe and open-loop tables
    assert report.index("## Reliance on vision") < report.index("## Training")  # stated before any comparison
    # 16 steps are too few for the scripted controller to complete a task
    assert json.loads((root / "out" / "results" / "record.json").read_text())["demonstrations"] == {
        "episodes": 2,
        "completed": 0,
    }
    assert (
        "Demonstrations: the scripted controller's, at most 16 steps each (an episode stops when its task is done); "
        "0 of the 2 training episodes complete their task. So the policies have no completed task to imitate, and a "
        "closed-loop success of 0 says nothing of how they see.\n" in report
    )
    assert (root / "doc" / "study" / "tsne.png").stat().st_size > 10_000
    assert (root / "doc" / "study" / "open_loop.png").stat().st_size > 10_000
    assert (
        f"python eval/cpu_study.py --output_dir={root / 'out'} --report={root / 'doc' / 'study.md'} '--task_ids=[0]' "
        "--train_episodes=2" in report
    )  # the command that reruns it


def test_the_measurements_are_finite_and_in_their_ranges(study):
    root = study[0]
    probe = json.loads((root / "out" / "results" / "probe.json").read_text())
    assert "robot" in probe["vocabulary"] and "alphabet_soup" in probe["vocabulary"]
    for model in ("fastwam_seed0", "gaussianwam_seed0"):
        for layer in ("1", "2"):
            scores = probe["models"][model]["layers"][layer]
            assert scores["r2"] <= 1.0 and scores["abs_rel"] > 0 and 0 <= scores["knn_class_accuracy"] <= 1
            assert scores["tokens"]["heldout"] > 0
    open_loop = json.loads((root / "out" / "results" / "open_loop.json").read_text())
    errors = open_loop["models"]
    # two held-out episodes of 16 frames at stride 8: chunks at frames 0 and 8 of each, with their own
    # images, another episode's and black ones, and noisy
    assert {k: len(v) for k, v in errors["gaussianwam_seed0"].items()} == {
        "clean_0": 4,
        "images_other_episode": 4,
        "images_blank": 4,
        "training_episodes": 4,  # as many training episodes as held-out ones
        "noise_5": 4,
    }
    assert all(0 < e < 2 for e in errors["fastwam_seed0"]["clean_0"])
    report = (root / "doc" / "study.md").read_text().split("## Reliance on vision")[1].split("## Training")[0]
    for arm, name in (("fastwam", "FastWAM"), ("gaussianwam", "FastWAM + GaussianWAM")):
        own, other, black = (
            sum(errors[f"{arm}_seed0"][key]) / 4 for key in ("clean_0", "images_other_episode", "images_blank")
        )
        fit = sum(errors[f"{arm}_seed0"]["training_episodes"]) / 4
        assert (
            f"| {name} | {own:.3f} | {other:.3f} | {black:.3f} | {other / own:.2f} | {black / own:.2f} | {fit:.3f} |"
            in report
        )
    blind = open_loop["baselines"]["state_nearest"]
    assert len(blind) == 4 and all(0 <= e < 2 for e in blind)  # the frames the policies are scored on
    assert f"with the nearest state, has an error of {sum(blind) / 4:.3f} on the same held-out frames." in report
    same_step = open_loop["baselines"]["same_step"]
    assert len(same_step) == 4 and all(0 <= e < 2 for e in same_step)
    assert f"which needs neither the state nor the images, has an error of {sum(same_step) / 4:.3f}:" in report
    train = json.loads((root / "out" / "results" / "train.json").read_text())
    assert len(train["losses"]["gaussianwam_seed0"]) == 2  # logged at both steps


def test_the_open_loop_measures_each_checkpoint_kept_on_the_way_and_the_report_shows_the_curve(study):
    from lerobot_gaussianwam.study.settings import CURVE_CONDITIONS

    root = study[0]
    assert (root / "out" / "train" / "fastwam_seed0" / "checkpoints" / "000001" / "pretrained_model").is_dir()
    open_loop = json.loads((root / "out" / "results" / "open_loop.json").read_text())
    curve = open_loop["curves"]["gaussianwam_seed0"]
    assert list(curve) == ["1"]  # the last checkpoint, step 2, is the policy of every other section
    assert {key: len(errors) for key, errors in curve["1"].items()} == dict.fromkeys(CURVE_CONDITIONS, 4)
    report = (root / "doc" / "study.md").read_text()
    section = report.split("## Learning curve")[1].split("## Training")[0]
    assert "lerobot-train kept (`--save_freq=1`); the last, at step 2," in section
    for step, result in (("1", curve["1"]), ("2", open_loop["models"]["gaussianwam_seed0"])):
        mean = {key: sum(errors) / len(errors) for key, errors in result.items()}
        own, other, black, fit = (mean[key] for key in CURVE_CONDITIONS)
        row = f"| FastWAM + GaussianWAM, seed 0 | {step} | {own:.3f} | {other:.3f} | {black:.3f} | {fit:.3f} |"
        assert f"{row} {other / own:.2f} | {black / own:.2f} |" in section
    assert (root / "doc" / "study" / "learning_curve.png").stat().st_size > 10_000


def test_a_rerun_skips_every_finished_stage(study):
    root, command, _ = study
    run = run_cli(command, cwd=root, timeout=600)
    assert run.stdout.count("done in an earlier run") == 6
    logged = [
        json.loads(line)["stage"] for line in (root / "out" / "logs" / "stage_times.jsonl").read_text().splitlines()
    ]
    assert logged == ["record", "precompute", "train", "probe", "open_loop", "closed_loop"]  # the rerun logged nothing


def test_the_gpu_studys_config_runs_here_at_its_smallest_size(study, tmp_path):
    """configs/study/gpu.yaml as bench/gpu_study.sh runs it, here on the CPU at 2 steps of its
    distilled arm, on the recordings of the study above (the GPU machine's are made beforehand
    the same way). The probe, the same code at another layer count, runs in the study above."""
    root = study[0]
    sizes = {*DATA_SETTINGS, "steps", "batch_size", "open_loop_stride"}
    small = [flag for flag in SMALL if flag.split("=")[0].removeprefix("--") in sizes]  # the study's recordings
    out = tmp_path / "gpu"
    command = [
        *STUDY,
        f"--config_path={ROOT / 'configs' / 'study' / 'gpu.yaml'}",
        f"--output_dir={out}",
        f"--report={tmp_path / 'gpu.md'}",
        f"--data_dir={root / 'out' / 'data'}",
        *small,
        "--device=cpu",
        "--num_workers=0",
        "--arms=[gaussianwam]",
        "--seeds=[0]",
        "--stages=[train,open_loop,report]",
    ]
    run_cli(command, cwd=tmp_path, timeout=900)
    settings = json.loads((out / "settings.json").read_text())
    assert (settings["preset"], settings["use_amp"], settings["probe_layers"]) == ("small", True, [3, 6])
    log = (out / "logs" / "train_gaussianwam_seed0.log").read_text()
    for setting in ("'preset': 'small',", "'optimizer_lr': 0.0005,", "'use_amp': True,"):  # bf16, as on the GPU
        assert setting in log
    report = (tmp_path / "gpu.md").read_text()
    assert report.startswith("# CPU study") and "Model: the small FastWAM preset (`--policy.preset=small`;" in report
    assert "| FastWAM + GaussianWAM |" in report.split("## Reliance on vision")[1]


def test_the_study_trains_its_preset_at_its_learning_rate():
    from lerobot_gaussianwam.study.settings import StudyConfig

    assert StudyConfig().policy_flags() == ["--policy.type=gaussianwam_fastwam", "--policy.preset=tiny"]
    assert StudyConfig(preset="small", optimizer_lr=1e-3, use_amp=True, probe_layers=[3, 6]).policy_flags() == [
        "--policy.type=gaussianwam_fastwam",
        "--policy.preset=small",
        "--policy.optimizer_lr=0.001",
        "--policy.use_amp=true",
    ]


def test_a_study_without_proprio_trains_fastwam_without_its_proprio_token():
    from lerobot_gaussianwam.commands import parse_command
    from lerobot_gaussianwam.precompute import COMMAND, PrecomputeConfig
    from lerobot_gaussianwam.study.settings import StudyConfig

    flags = StudyConfig(proprio=False).policy_flags()
    assert flags[-1] == "--policy.proprio_dim=null"
    config = parse_command(COMMAND, PrecomputeConfig, ["--dataset.repo_id=local/x", *flags])
    assert (config.policy.preset, config.policy.proprio_dim) == ("tiny", None)


def test_the_wall_time_sums_every_run_of_a_stage(tmp_path):
    paths = StudyPaths(tmp_path)
    log_stage_time(paths, "train", 60.0)
    log_stage_time(paths, "probe", 5.0)
    log_stage_time(paths, "train", 30.5)  # resumed: the runs that were missing
    assert stage_times(paths) == {"train": 90.5, "probe": 5.0}


def test_a_rerun_with_other_settings_is_refused_before_anything_runs(study, capsys):
    from lerobot_gaussianwam.study.runner import main

    root, command, _ = study
    with pytest.raises(SystemExit) as exit_info:
        main([*command[2:], "--steps=3"])  # the command's flags, in this process
    assert exit_info.value.code == 2
    assert f"{root / 'out'} holds a study with other settings" in capsys.readouterr().err


def test_another_study_reads_the_recordings_only_with_their_data_settings(study, tmp_path, capsys):
    from lerobot_gaussianwam.study.runner import main

    root, command, _ = study
    flags = [flag for flag in command[2:] if not flag.startswith(("--output_dir", "--report", "--image_size"))]
    data = root / "out" / "data"
    with pytest.raises(SystemExit) as exit_info:
        main([f"--output_dir={tmp_path / 'other'}", f"--data_dir={data}", *flags, "--image_size=32"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.startswith(
        f"cpu_study: the recordings in {data} were made with other data settings (image_size; see "
        f"{data / 'settings.json'}): pass those, or another --data_dir"
    )
    assert not (tmp_path / "other").exists()  # refused before anything is written


def test_a_setting_added_since_an_earlier_run_counts_as_its_default():
    from lerobot_gaussianwam.study.runner import differing
    from lerobot_gaussianwam.study.settings import StudyConfig

    earlier = StudyConfig().data_settings()
    del earlier["scene_layout_level"]  # recorded before the setting existed
    assert differing(earlier, StudyConfig().data_settings()) == []
    assert differing(earlier, StudyConfig(scene_layout_level=2, dimensions=[], stages=["record"]).data_settings()) == [
        "dimensions",
        "scene_layout_level",
    ]


def test_more_arms_or_seeds_widen_a_study_and_fewer_are_refused():
    from lerobot_gaussianwam.study.runner import differing
    from lerobot_gaussianwam.study.settings import StudyConfig

    earlier = StudyConfig(arms=["fastwam", "gaussianwam"], seeds=[0, 1]).settings()
    assert (
        differing(earlier, StudyConfig(arms=["fastwam", "gaussianwam", "lambda_10"], seeds=[0, 1, 2]).settings()) == []
    )
    assert differing(earlier, StudyConfig(arms=["fastwam"], seeds=[0, 1, 2], steps=3).settings()) == ["arms", "steps"]


def test_a_widened_study_runs_its_per_model_stages_on_the_models_they_lack(tmp_path):
    from lerobot_gaussianwam.study.runner import stage_done
    from lerobot_gaussianwam.study.settings import StudyConfig

    first = StudyConfig(arms=["fastwam", "gaussianwam"], seeds=[0, 1])
    wider = StudyConfig(arms=["fastwam", "gaussianwam", "lambda_10"], seeds=[0, 1])
    train = tmp_path / "train.json"
    train.write_text(json.dumps({"losses": {f"{a}_seed{s}": [1.0] for a in first.arms for s in first.seeds}}))
    closed = tmp_path / "closed_loop.json"
    closed.write_text(json.dumps({"tables": {"fastwam_seed0": {}, "gaussianwam_seed0": {}}}))  # closed-loop seed 0
    record = tmp_path / "record.json"
    record.write_text(json.dumps({"datasets": 2, "demonstrations": {"episodes": 16, "completed": 0}}))  # no models
    assert [stage_done(first, "train", train), stage_done(wider, "train", train)] == [True, False]
    assert [stage_done(first, "closed_loop", closed), stage_done(wider, "closed_loop", closed)] == [True, False]
    assert stage_done(wider, "record", record) and not stage_done(wider, "probe", tmp_path / "probe.json")


def test_an_open_loop_result_without_a_baseline_added_since_is_run_again(tmp_path):
    from lerobot_gaussianwam.study.runner import stage_done
    from lerobot_gaussianwam.study.settings import StudyConfig

    config = StudyConfig(arms=["fastwam"], seeds=[0])
    path = tmp_path / "open_loop.json"
    path.write_text(json.dumps({"models": {"fastwam_seed0": {}}, "baselines": {"state_nearest": [0.1]}}))
    assert not stage_done(config, "open_loop", path)
    path.write_text(
        json.dumps({"models": {"fastwam_seed0": {}}, "baselines": {"state_nearest": [0.1], "same_step": [0.05]}})
    )
    assert stage_done(config, "open_loop", path)


def test_a_record_result_without_the_demonstrations_count_is_made_again(tmp_path):
    from lerobot_gaussianwam.study.runner import stage_done
    from lerobot_gaussianwam.study.settings import StudyConfig

    path = tmp_path / "record.json"
    path.write_text(json.dumps({"datasets": 2}))
    assert not stage_done(StudyConfig(), "record", path)
    path.write_text(json.dumps({"datasets": 2, "demonstrations": {"episodes": 16, "completed": 0}}))
    assert stage_done(StudyConfig(), "record", path)


def test_the_report_says_how_many_demonstrations_complete_their_task():
    from lerobot_gaussianwam.study.report import demonstrations_line
    from lerobot_gaussianwam.study.settings import StudyConfig

    config = StudyConfig(episode_length=150)
    assert demonstrations_line(config, {"episodes": 16, "completed": 13}) == (
        "Demonstrations: the scripted controller's, at most 150 steps each (an episode stops when its task is done); "
        "13 of the 16 training episodes complete their task.\n"
    )


def test_a_layout_randomised_study_records_training_and_held_out_scenes_from_two_seeds(tmp_path, monkeypatch):
    import lerobot_gaussianwam.sim.libero_recorder as recorder
    from lerobot_gaussianwam.study.settings import StudyConfig
    from lerobot_gaussianwam.study.stages import data

    made = []
    monkeypatch.setattr(recorder, "record_libero_dataset", made.append)
    monkeypatch.setattr(data, "completed", lambda root: {"episodes": 16, "completed": 0})
    config = StudyConfig(scene_layout_level=4, dimensions=[], stages=["record"])
    assert data.record(config, StudyPaths(tmp_path)) == {
        "datasets": 2,
        "demonstrations": {"episodes": 16, "completed": 0},
    }
    assert [(c.dataset.root.name, c.perturbation, c.level, c.perturbation_seed) for c in made] == [
        ("train", "layout", 4, 0),
        ("heldout", "layout", 4, 1),
    ]
    assert [c.sim_channels for c in made] == [True, True]  # the pass and the probe read them


def test_unknown_arms_and_sizes_are_refused_with_the_choices(capsys):
    from lerobot_gaussianwam.study.runner import main

    for argv, message in (
        (["--arms=[fastwam,bigger]"], "unknown arms ['bigger']; choose from ['fastwam', 'gaussianwam', 'direct_2d'"),
        (["--steps=0"], "--steps must be an integer >= 1, got 0"),
        (["--closed_loop_episodes=0"], "--closed_loop_episodes must be an integer >= 1, got 0"),
        (["--preset=huge"], "unknown preset ['huge']; choose from ['full', 'small', 'tiny']"),
        (["--optimizer_lr=0"], "--optimizer_lr must be a finite number > 0, got 0.0"),
        (["--heldout_episodes=1"], "--heldout_episodes=1: the study needs at least 2, since it measures each policy's"),
        (
            ["--scene_layout_level=5"],
            "--scene_layout_level=5 records every episode under the layout perturbation, which the perturbed "
            "recordings and the closed loop's envs would not have: pass --dimensions=[] and stages without closed_loop",
        ),
        (
            ["--preset=small"],
            "--probe_layers=[1, 2]: the probe's layers are 1..6 in the small preset, the last one given the "
            "distilled one (6), which the report compares",
        ),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
        assert capsys.readouterr().err.startswith(f"cpu_study: {message}")


def test_the_closed_loop_says_which_rollouts_start_from_a_training_scene():
    from lerobot_gaussianwam.study.report import closed_loop_scenes
    from lerobot_gaussianwam.study.settings import StudyConfig

    # training episode e is task [0, 1, 2, 3][e % 4] from init state e, e < 16
    config = StudyConfig(closed_loop_task_ids=[0, 1], closed_loop_episodes=6, closed_loop_first_init_state=12)
    assert closed_loop_scenes(config) == (
        "The episodes start from init states 12-17: 2 of the 12 rollouts a cell has start from a scene their "
        "task was trained on (init states [12, 13])."
    )
    config = StudyConfig(closed_loop_task_ids=[0, 1], closed_loop_episodes=1, closed_loop_first_init_state=16)
    assert closed_loop_scenes(config) == (
        "The episodes start from init state 16: no rollout starts from a scene its task was trained on."
    )


def test_the_report_reads_the_settings_and_results_alone():
    """The report is written from the settings and the stages' result files: it imports no stage."""
    tree = ast.parse((ROOT / "lerobot_gaussianwam" / "study" / "report.py").read_text())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.level > 0}
    assert imported == {"benchmark.results", "figures", "files", "records", "settings"}


def test_the_dose_arms_are_reported_against_lambda_g(tmp_path):
    from lerobot_gaussianwam.study.records import write_json
    from lerobot_gaussianwam.study.report import write_report
    from lerobot_gaussianwam.study.settings import DOSES, StudyConfig

    arms = ["fastwam", "gaussianwam", "lambda_10"]
    config = StudyConfig(
        output_dir=tmp_path / "out",
        report=tmp_path / "doc" / "study.md",
        arms=arms,
        seeds=[0, 1],
        dimensions=["noise"],
        levels=[5],
        stages=["report"],
    )
    paths = StudyPaths(tmp_path / "out")
    (paths.root / "logs").mkdir(parents=True)
    models, losses = {}, {}
    for dose, arm in enumerate(arms):
        for seed in config.seeds:
            clean = 0.2 + 0.1 * dose + 0.01 * seed
            models[f"{arm}_seed{seed}"] = {
                "clean_0": [clean, clean],
                "images_other_episode": [1.5 * clean, 1.5 * clean],
                "images_blank": [2 * clean, 2 * clean],
                "noise_5": [clean + 0.05, clean + 0.05],
            }
            video = [1.0, 0.5 + dose, 0.4 + dose, 0.3 + dose]  # the last three logs count
            semantic = f" loss_sem:{0.9 - 0.2 * dose:.3f}" if dose else ""  # plain FastWAM logs no term
            (paths.root / "logs" / f"train_{arm}_seed{seed}.log").write_text(
                "".join(
                    f"step:{i} loss:{v + 0.1:.3f} loss_video:{v:.3f} loss_action:0.100{semantic}\n"
                    for i, v in enumerate(video)
                )
            )
            losses[f"{arm}_seed{seed}"] = [v + 0.1 for v in video]
        if dose:  # what the reading weighs each logged term by: the trained policy's own config
            policy = paths.checkpoint(arm, 0)
            policy.mkdir(parents=True)
            weights = {"lambda_sem": 0.01, "lambda_depth": 0.01, "lambda_alpha": 0.005}
            switches = {"use_semantic_loss": True, "use_depth_loss": True, "use_alpha_loss": True}
            values = {"lambda_g": DOSES[arm], "distill_mode": "gaussian", **weights, **switches}
            (policy / "config.json").write_text(json.dumps(values))
    paths.results.mkdir(parents=True)
    baselines = {"state_nearest": [0.2, 0.3], "same_step": [0.1, 0.2]}
    write_json(paths.result("open_loop"), {"models": models, "baselines": baselines})
    write_json(paths.result("train"), {"losses": losses})
    report = write_report(config, paths).read_text()
    assert (
        "has an error of 0.250 on the same held-out frames. Above it with their own images: FastWAM + GaussianWAM, "
        "GaussianWAM, lambda_g 10.\n" in report
    )
    assert (
        "which needs neither the state nor the images, has an error of 0.150: the task's demonstrations lie that "
        "far apart at one step," in report
    )
    assert "Every arm's error with its own images is above it (the lowest 0.205): they have not yet learnt" in report
    assert "| FastWAM | 0.205 ±0.005 | 0.308 ±0.008 | 0.410 ±0.010 | 1.50 ±0.00 | 2.00 ±0.00 | -- |" in report
    dose = report.split("## Dose of distillation")[1].split("\n## ")[0]
    assert "| measure | lambda_g 0 | lambda_g 1 | lambda_g 10 |" in dose
    assert "| open-loop error, clean | 0.205 ±0.005 | 0.305 ±0.005 | 0.405 ±0.005 |" in dose
    assert "| open-loop error, noise | 0.255 ±0.005 | 0.355 ±0.005 | 0.455 ±0.005 |" in dose
    assert "| reliance on vision | 1.500 ±0.000 | 1.500 ±0.000 | 1.500 ±0.000 |" in dose
    assert "| training loss_video | 0.400 ±0.000 | 1.400 ±0.000 | 2.400 ±0.000 |" in dose
    assert "| training loss_sem | -- | 0.700 ±0.000 | 0.500 ±0.000 |" in dose
    assert (
        "- GaussianWAM, lambda_g 10, seed 0, last logged distillation terms: loss_sem 0.500; weighted as this policy "
        in report
    )
    assert "trained them they add 0.0500 to a logged training loss of 2.400." in report  # 10 * 0.01 * 0.5
    assert "| depth-probe R^2, layer 2 | -- | -- | -- |" in dose  # not probed
    assert (tmp_path / "doc" / "study" / "dose.png").stat().st_size > 10_000
    assert "Every arm relies on its images (reliance 1.10 or more with another episode's)." in report


def test_the_reliance_verdict_tells_policies_that_see_only_the_arm_from_blind_ones():
    """Another episode's images barely move the error while black ones triple it: the policies
    see, though not the scene, and the report must not call them blind."""
    from lerobot_gaussianwam.study.report import reliance_verdict
    from lerobot_gaussianwam.study.settings import StudyConfig

    config = StudyConfig(arms=["fastwam", "gaussianwam"], seeds=[0])

    def models(black: float) -> dict:
        one = {"clean_0": [0.2], "images_other_episode": [0.204], "images_blank": [0.2 * black]}
        return {"fastwam_seed0": one, "gaussianwam_seed0": {**one, "images_blank": [0.2 * (black + 1)]}}

    assert reliance_verdict(config, models(black=3.0)) == (
        "No arm's error grows by 10% or more with another episode's images, but black images multiply every "
        "arm's error by 3.00 or more: these policies use their images for what episodes share at the same step "
        "(where the arm is), not for what differs between their scenes, so the perturbation columns below test "
        "that use only."
    )
    assert reliance_verdict(config, models(black=1.0)).endswith(
        "these policies hardly act on what they see, so the perturbation columns below cannot separate arms that "
        "differ in how they see."
    )


def test_the_sweep_summary_holds_each_settings_reliance_and_names_those_not_run(tmp_path):
    from lerobot_gaussianwam.study.records import write_json
    from lerobot_gaussianwam.study.sweep import SETTINGS, SweepConfig, write_summary

    sweep = SweepConfig(output_dir=tmp_path / "sweep", report=tmp_path / "sweep.md")
    run = tmp_path / "sweep" / "default_250"
    own, other, black = [0.4, 0.6], [0.6, 0.9], [1.0, 1.0]
    write_json(
        run / "results" / "open_loop.json",
        {
            "models": {
                "fastwam_seed0": {
                    "clean_0": own,
                    "images_other_episode": other,
                    "images_blank": black,
                    "training_episodes": [0.3, 0.5],
                }
            },
            "baselines": {"state_nearest": [0.01, 0.03], "same_step": [0.1, 0.2]},
        },
    )
    (run / "logs").mkdir()
    (run / "logs" / "train_fastwam_seed0.log").write_text(
        "".join(f"step:{i} loss_action:{v}\n" for i, v in enumerate([0.9, 0.3, 0.2, 0.1]))
    )
    text = write_summary(sweep).read_text()
    assert (
        "| default_250 | the study's defaults | 0.500 | 0.750 | 1.000 | 1.50 | 2.00 | 0.400 | 0.020 | 0.200 | 0.150 |"
        in text
    )
    assert "| default_1000 | steps=1000 | not run | not run |" in text
    assert text.count(" | not run" * 9 + " |") == len(SETTINGS) - 1
    assert "## Learning curve" not in text  # no setting with a curve has run
    shutil.rmtree(run)  # the runs cleaned, or made on another machine: the measured row stays
    assert write_summary(sweep).read_text() == text
    # a row written before the same-step column existed is kept, that cell empty
    sweep.report.write_text(text.replace(" | 0.200 | 0.150 |", " | 0.200 |"))
    assert write_summary(sweep).read_text() == text.replace(" | 0.200 | 0.150 |", " | 0.200 | -- |")


def test_the_sweep_summary_shows_the_learning_curve_of_a_setting_that_kept_checkpoints(tmp_path):
    from lerobot_gaussianwam.study.records import write_json
    from lerobot_gaussianwam.study.sweep import SweepConfig, write_summary

    sweep = SweepConfig(output_dir=tmp_path / "sweep", report=tmp_path / "sweep.md")

    def result(own: float, other: float) -> dict:
        return {"clean_0": [own], "images_other_episode": [other], "images_blank": [own], "training_episodes": [own]}

    curves = {str(step): result(0.2, 0.2) for step in (500, 1000, 1500, 2000)}
    write_json(
        tmp_path / "sweep" / "layout5_64px_small_2500" / "results" / "open_loop.json",
        {
            "models": {"fastwam_seed0": result(0.05, 0.1)},
            "curves": {"fastwam_seed0": curves},
            "baselines": {"state_nearest": [0.087]},
        },
    )
    section = write_summary(sweep).read_text().split("## Learning curve: layout5_64px_small_2500")[1]
    assert "(`--save_freq=500`); the last, at step 2500," in section
    assert "The image-blind predictor's error on the same held-out frames: 0.087." in section
    assert "| FastWAM, seed 0 | 500 | 0.200 | 0.200 | 0.200 | 0.200 | 1.00 | 1.00 |" in section
    assert "| FastWAM, seed 0 | 2500 | 0.050 | 0.100 | 0.050 | 0.050 | 2.00 | 1.00 |" in section
    assert section.count("| FastWAM, seed 0 |") == 5
    assert (tmp_path / "sweep" / "layout5_64px_small_2500_curve.png").stat().st_size > 10_000
    text = sweep.report.read_text()
    shutil.rmtree(tmp_path / "sweep" / "layout5_64px_small_2500")
    assert write_summary(sweep).read_text() == text  # the row and the curve an earlier summary wrote


def test_an_unknown_sweep_setting_is_refused_with_the_choices(capsys):
    from lerobot_gaussianwam.study.sweep import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--settings=[default_250,huge]"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.startswith("reliance_sweep: unknown settings ['huge']; choose from ['default_250',")


def test_a_sweep_setting_measured_with_raw_vae_latents_is_not_run_again(capsys):
    from lerobot_gaussianwam.study.sweep import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--settings=[default_250]"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.startswith(
        "reliance_sweep: settings ['default_250'] were measured with the tiny VAE's raw latents, which it no "
        "longer has: their rows stay as measured; choose from ['layout5_64px_small_noproprio_1000_std', "
        "'layout5_64px_small_1000_std', 'layout5_64px_small_noproprio_2000_std']"
    )


def test_open_loop_results_made_before_the_reliance_say_how_to_add_it(tmp_path):
    from lerobot_gaussianwam.study.records import write_json
    from lerobot_gaussianwam.study.report import write_report
    from lerobot_gaussianwam.study.settings import StudyConfig

    config = StudyConfig(
        output_dir=tmp_path / "out", report=tmp_path / "study.md", arms=["fastwam"], seeds=[0], dimensions=["noise"]
    )
    paths = StudyPaths(tmp_path / "out")
    result = {"clean_0": [0.4], "noise_1": [0.4], "noise_3": [0.4], "noise_5": [0.5]}
    write_json(paths.result("open_loop"), {"models": {"fastwam_seed0": result}})
    report = write_report(config, paths).read_text()
    assert "## Reliance on vision\n\nNot measured: these open-loop results were made before the study" in report
    assert "| FastWAM | 0.400 | 0.433 | 0.433 | 1.08 |" in report  # the open-loop table is still written


def test_a_study_without_perturbed_recordings_reports_the_clean_error_alone(tmp_path):
    from lerobot_gaussianwam.study.records import write_json
    from lerobot_gaussianwam.study.report import write_report
    from lerobot_gaussianwam.study.settings import StudyConfig

    config = StudyConfig(
        output_dir=tmp_path / "out",
        report=tmp_path / "study.md",
        arms=["fastwam"],
        seeds=[0],
        dimensions=[],
        scene_layout_level=5,
        stages=["report"],
    )
    paths = StudyPaths(tmp_path / "out")
    result = {"clean_0": [0.2], "images_other_episode": [0.3], "images_blank": [0.4], "training_episodes": [0.1]}
    write_json(paths.result("open_loop"), {"models": {"fastwam_seed0": result}})
    report = write_report(config, paths).read_text()
    assert "| Arm | Clean |\n|---|---|\n| FastWAM | 0.200 |\n" in report
    assert "| FastWAM | 0.200 | 0.300 | 0.400 | 1.50 | 2.00 | 0.100 |" in report
    assert "![open-loop error by level]" not in report and not (tmp_path / "study" / "open_loop.png").exists()
