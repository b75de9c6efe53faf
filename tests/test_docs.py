"""Every command line in the README and docs/ names only flags its command takes."""

import pytest
from documented_commands import (
    command_lines,
    command_name,
    command_parser,
    documented_pages,
    field_exists,
    flags_of,
    unknown_flags,
)

import lerobot_gaussianwam.envs.configs  # noqa: F401  (registers the LIBERO perturbation envs)
import lerobot_gaussianwam.policies  # noqa: F401  (registers the policies)


def documented_commands() -> list[tuple[str, str, dict[str, str]]]:
    found = []
    for page in documented_pages():
        for words in command_lines(page):
            named = command_name(words)
            if named is not None:
                found.append((page.name, named[0], flags_of(named[1])))
    return found


def test_the_docs_document_the_package_commands():
    names = {name for _, name, _ in documented_commands()}
    assert {"lerobot-train", "lerobot-eval", "lerobot-gaussianwam-precompute", "lerobot-gaussianwam-record"} <= names


@pytest.mark.parametrize("page", [p.name for p in documented_pages()])
def test_every_documented_flag_is_one_its_command_takes(page):
    wrong = []
    for where, command, flags in documented_commands():
        if where == page and flags:
            wrong += [f"{command} --{flag}" for flag in unknown_flags(command_parser(command), flags)]
    assert wrong == []


def test_the_check_finds_a_misspelt_flag_in_a_chosen_policy():
    from lerobot.configs.train import TrainPipelineConfig

    flags = flags_of(["--policy.type=gaussianwam_fastwam", "--policy.lambda_g=0.1", "--policy.lamda_sem=1", "--step=3"])
    assert unknown_flags(TrainPipelineConfig, flags) == ["policy.lamda_sem", "step"]
    assert field_exists(TrainPipelineConfig, ["dataset", "root"], {})
    assert not field_exists(TrainPipelineConfig, ["policy", "preset"], {"policy.type": "act"})  # not ACT's
