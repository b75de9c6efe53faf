"""Every command of the package parses through lerobot's parser.wrap() and reports a bad
command line alike: one line on stderr naming the command, exit 2."""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import pytest
from documented_commands import script_module

from lerobot_gaussianwam.commands import parse_command

SCRIPTS = {
    "run_benchmark": "eval/run_benchmark.py",
    "make_table": "eval/make_table.py",
    "perturbation_gallery": "eval/perturbation_gallery.py",
}


def package_commands() -> dict[str, object]:
    """Each command's name as it reports itself, and its main."""
    scripts = {
        e.name: e
        for e in importlib.metadata.entry_points(group="console_scripts")
        if e.name.startswith("lerobot-gaussianwam")
    }
    return {name: entry.load for name, entry in sorted(scripts.items())}


def command_main(name: str):
    if name in SCRIPTS:
        return script_module(SCRIPTS[name]).main
    if name == "cpu_study":
        from lerobot_gaussianwam.study.runner import main

        return main
    return package_commands()[name]()


COMMANDS = [*package_commands(), *SCRIPTS, "cpu_study"]


def test_the_package_has_the_commands_this_file_checks():
    assert len(COMMANDS) == 13


@pytest.mark.parametrize("name", COMMANDS)
def test_an_unknown_flag_ends_every_command_in_one_line(name, capsys):
    main = command_main(name)
    capsys.readouterr()  # what importing printed
    with pytest.raises(SystemExit) as exit_info:
        main(["--no_such_flag=1"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.splitlines() == [f"{name}: unrecognized arguments: --no_such_flag=1"]


def test_a_value_that_does_not_parse_is_named_in_one_line(capsys):
    from lerobot_gaussianwam.sim.tabletop_dataset import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--num_episodes=many"])
    assert exit_info.value.code == 2  # lerobot's parser alone would exit 1 with its own report
    assert capsys.readouterr().err.splitlines() == [
        "lerobot-gaussianwam-tabletop: `num_episodes`: Couldn't parse 'many' into an int"
    ]


def test_a_checkpoint_and_a_policy_type_together_are_refused_in_one_line(capsys):
    from lerobot_gaussianwam.precompute import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--dataset.repo_id=local/x", "--policy.path=outputs/x", "--policy.type=gaussianwam_fastwam"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.splitlines() == [
        "lerobot-gaussianwam-precompute: Cannot specify both --policy.path and --policy.type"
    ]


def _renamed_cases():
    from lerobot_gaussianwam.policies.cosmos_policy import original_data
    from lerobot_gaussianwam.sim import libero_recorder, tabletop_dataset

    return [
        (tabletop_dataset.COMMAND, tabletop_dataset.RecordConfig, tabletop_dataset.RENAMED_FLAGS),
        (libero_recorder.COMMAND, libero_recorder.LiberoRecordConfig, libero_recorder.RENAMED_FLAGS),
        (original_data.COMMAND, original_data.CosmosDataConfig, original_data.RENAMED_FLAGS),
    ]


@pytest.mark.parametrize("case", range(3))
def test_a_former_flag_name_still_parses_as_its_new_one_with_a_note(case, tmp_path, capsys):
    command, config_class, renamed = _renamed_cases()[case]
    values = {"dataset.root": str(tmp_path / "data"), "dataset.repo_id": "local/renamed"}
    former = [f"--{old}={values[new]}" for old, new in renamed.items()]
    now = [f"--{new}={values[new]}" for new in renamed.values()]
    assert parse_command(command, config_class, now) == parse_command(command, config_class, former, renamed=renamed)
    config = parse_command(command, config_class, now)
    assert (config.dataset.root, config.dataset.repo_id) == (tmp_path / "data", "local/renamed")
    assert capsys.readouterr().err.splitlines() == [
        f"{command}: --{old} is now --{new}; the former name will go in a later release" for old, new in renamed.items()
    ]


def test_the_fits_former_flags_parse_as_fit_flags(capsys):
    from lerobot_gaussianwam import demo, precompute

    config = parse_command(
        precompute.COMMAND,
        precompute.PrecomputeConfig,
        ["--dataset.repo_id=local/x", "--teacher.fit.optim.steps=7", "--teacher.fit.render.backend=reference"],
        renamed=precompute.RENAMED_FLAGS,
    )
    assert (config.fit.optim.steps, config.fit.render.backend) == (7, "reference")
    figure = parse_command(
        "lerobot-gaussianwam-demo", demo.DemoConfig, ["--teacher.tau_alpha=0.01"], renamed=demo.RENAMED_FLAGS
    )
    assert figure.fit.tau_alpha == 0.01
    assert capsys.readouterr().err.splitlines() == [
        f"{precompute.COMMAND}: --teacher.fit.optim.steps is now --fit.optim.steps; the former name will go in a later release",
        f"{precompute.COMMAND}: --teacher.fit.render.backend is now --fit.render.backend; the former name will go in a "
        "later release",
        "lerobot-gaussianwam-demo: --teacher.tau_alpha is now --fit.tau_alpha; the former name will go in a later release",
    ]


def test_the_benchmark_runner_takes_its_former_policy_path_flag(capsys):
    main = command_main("run_benchmark")
    from lerobot_gaussianwam.benchmark.runner import BenchmarkConfig

    config = parse_command(
        "run_benchmark", BenchmarkConfig, ["--policy_path=outputs/x"], renamed={"policy_path": "policy.path"}
    )
    assert config.policy.path == Path("outputs/x")
    assert main.__module__ == "documented_run_benchmark"
    assert "--policy_path is now --policy.path" in capsys.readouterr().err


def test_help_lists_a_policys_fields_only_for_the_chosen_type(capsys):
    from lerobot_gaussianwam.precompute import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    bare = capsys.readouterr().out
    assert "--dataset.repo_id" in bare and "--teacher.geometry" in bare and "--policy.type" in bare
    assert "--policy.lambda_g" not in bare
    with pytest.raises(SystemExit):
        main(["--policy.type=gaussianwam_fastwam", "--help"])
    chosen = capsys.readouterr().out
    assert "--policy.lambda_g" in chosen and "--policy.dit_config" not in chosen  # not Cosmos's fields
    assert len(bare.splitlines()) < 300


def test_policy_path_reads_the_checkpoints_config_with_the_policy_flags_over_it(tmp_path):
    from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import (
        GaussianWamFastWamConfig,
    )
    from lerobot_gaussianwam.precompute import COMMAND, PrecomputeConfig

    GaussianWamFastWamConfig(preset="tiny", lambda_g=1.0, device="cpu").save_pretrained(tmp_path / "checkpoint")
    config = parse_command(
        COMMAND,
        PrecomputeConfig,
        ["--dataset.repo_id=local/x", f"--policy.path={tmp_path / 'checkpoint'}", "--policy.lambda_g=3"],
    )
    assert isinstance(config.policy, GaussianWamFastWamConfig)
    assert (config.policy.lambda_g, config.policy.preset) == (3.0, "tiny")
    assert config.policy.pretrained_path == tmp_path / "checkpoint"


def test_a_missing_required_flag_is_named_in_one_line(capsys):
    from lerobot_gaussianwam.distillation.export import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--output_dir=outputs/plain"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == (
        "lerobot-gaussianwam-export: --policy.path is required: the trained checkpoint's pretrained_model directory\n"
    )


def test_a_config_file_names_the_checkpoint_and_its_policy_settings(tmp_path):
    from cli import fresh_parser_state

    from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import (
        GaussianWamFastWamConfig,
    )
    from lerobot_gaussianwam.precompute import COMMAND, PrecomputeConfig

    GaussianWamFastWamConfig(preset="tiny", device="cpu").save_pretrained(tmp_path / "checkpoint")
    settings = tmp_path / "pass.yaml"
    settings.write_text(
        f"dataset:\n  repo_id: local/x\npolicy:\n  path: {tmp_path / 'checkpoint'}\n  lambda_g: 2.0\nbatch_size: 4\n"
    )
    with fresh_parser_state():
        config = parse_command(COMMAND, PrecomputeConfig, [f"--config_path={settings}", "--shard_size=8"])
    assert (config.dataset.repo_id, config.batch_size, config.shard_size) == ("local/x", 4, 8)
    assert (config.policy.lambda_g, config.policy.pretrained_path) == (2.0, tmp_path / "checkpoint")


def test_a_setting_out_of_range_is_refused_as_the_command_line_is_parsed(capsys):
    from lerobot_gaussianwam.inspection import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--policy.type=gaussianwam_fastwam", "--dataset.repo_id=local/x", "--samples=0"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.splitlines() == [
        "lerobot-gaussianwam-inspect: --samples must be an integer >= 1, got 0"
    ]


@pytest.mark.parametrize("case", range(3))
def test_a_command_that_writes_a_dataset_needs_its_folder(case, capsys):
    command = _renamed_cases()[case][0]
    main = command_main(command)
    capsys.readouterr()  # what importing printed
    purpose = "write the converted dataset into" if "cosmos" in command else "record the dataset into"
    with pytest.raises(SystemExit) as exit_info:
        main(["--dataset.root=null"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.splitlines() == [f"{command}: --dataset.root is required: the folder to {purpose}"]
