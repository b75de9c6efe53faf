"""The command lines of the README and docs/, and the flags each names that its parser does
not know (for test_docs.py)."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import importlib.util
import inspect
import re
import shlex
import sys
import types
import typing
from collections.abc import Iterator
from pathlib import Path
from unittest import mock

import draccus

ROOT = Path(__file__).resolve().parents[1]
# lerobot's parser reads these itself, before the config's fields.
PARSER_FLAGS = {"config_path", "help"}
SEPARATORS = {"&&", "||", ";", "|"}


def documented_pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def command_lines(page: Path) -> Iterator[list[str]]:
    """The words of each command in the page's ```bash blocks: continued lines joined,
    comments dropped, ``a && b`` split in two."""
    for block in re.findall(r"```bash\n(.*?)```", page.read_text(), flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words: list[str] = []
            for word in shlex.split(line, comments=True):
                if word in SEPARATORS:
                    yield words
                    words = []
                else:
                    words.append(word)
            yield words


def command_name(words: list[str]) -> tuple[str, list[str]] | None:
    """The package's, lerobot's or a script's command among ``words`` (after a launcher such
    as torchrun or python), with the words after it; None for other commands (make, pip)."""
    for position, word in enumerate(words):
        name = word.removeprefix("./")
        if Path(name).name.startswith("lerobot-") or re.fullmatch(r"(eval|bench)/\w+\.py", name):
            return Path(name).name if name.startswith((".venv", "/")) else name, words[position + 1 :]
    return None


def flags_of(words: list[str]) -> dict[str, str]:
    """``--name=value`` and ``--name value`` words as {name: value}."""
    flags, position = {}, 0
    while position < len(words):
        word = words[position]
        if word.startswith("--"):
            name, equals, value = word[2:].partition("=")
            if not equals and position + 1 < len(words) and not words[position + 1].startswith("--"):
                value, position = words[position + 1], position + 1
            flags[name] = value
        position += 1
    return flags


def script_module(path: str) -> types.ModuleType:
    """The script imported as ``python path`` runs it: its folder first on the path."""
    name = f"documented_{Path(path).stem}"
    if name not in sys.modules:  # dataclasses look their module up there
        spec = importlib.util.spec_from_file_location(name, ROOT / path)
        sys.modules[name] = importlib.util.module_from_spec(spec)
        with mock.patch.object(sys, "path", [str((ROOT / path).parent), *sys.path]):
            spec.loader.exec_module(sys.modules[name])
    return sys.modules[name]


class _Parsed(BaseException):  # past the commands' error reporters, which catch Exception
    def __init__(self, parser) -> None:
        self.parser = parser


def _parser_of(main) -> object:
    """The config class or argparse parser ``main`` parses its command line with, caught as
    it parses (the command runs nothing)."""

    def caught_argparse(parser, *_, **__):
        raise _Parsed(parser)

    def caught_draccus(config_class, *_, **__):
        raise _Parsed(config_class)

    with (
        mock.patch.object(argparse.ArgumentParser, "parse_args", caught_argparse),
        mock.patch.object(draccus, "parse", caught_draccus),
    ):
        try:
            main(*([[]] if inspect.signature(main).parameters else []))
        except _Parsed as parsed:
            return parsed.parser
    raise AssertionError(f"{main.__module__}.main parsed no command line")


def command_parser(command: str):
    """What parses ``command``'s flags: lerobot's pipeline configs for its commands, and the
    config class (which lerobot's parser.wrap() hands to draccus) or argparse parser (the
    benches') the package's commands and scripts parse with."""
    from lerobot.configs.eval import EvalPipelineConfig
    from lerobot.configs.train import TrainPipelineConfig

    known = {"lerobot-train": TrainPipelineConfig, "lerobot-eval": EvalPipelineConfig}
    if command in known:
        return known[command]
    if command.endswith(".py"):
        return _parser_of(script_module(command).main)
    scripts = {e.name: e for e in importlib.metadata.entry_points(group="console_scripts")}
    if command not in scripts or not scripts[command].value.startswith("lerobot_gaussianwam."):
        raise AssertionError(f"{command} is not a command of this package or one the docs' check knows")
    return _parser_of(scripts[command].load())


def _unwrapped(hint):
    """``X | None`` -> X."""
    arguments = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(arguments) == 1:
        return arguments[0]
    return hint


def _choices(base, chosen: str | None, default) -> list[type]:
    if chosen:
        return [base.get_choice_class(chosen)]
    if default is not None and not isinstance(default, type(dataclasses.MISSING)):
        return [type(default)]
    return list(base.get_known_choices().values())  # --policy.path: any policy's field may be overridden


def _default(field: dataclasses.Field):
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None


def field_exists(config_class: type, path: list[str], flags: dict[str, str], prefix: str = "") -> bool:
    """Whether ``--a.b.c`` names a field of ``config_class``: through nested dataclasses, and
    through a choice (``--policy.type``, ``--env.type``) to the chosen class's fields."""
    fields = {f.name: f for f in dataclasses.fields(config_class)}
    if path[0] not in fields:
        return False
    if len(path) == 1:
        return True
    hint = _unwrapped(typing.get_type_hints(config_class)[path[0]])
    name = f"{prefix}{path[0]}."
    if isinstance(hint, type) and issubclass(hint, draccus.ChoiceRegistry):
        if path[1:] in (["type"], ["path"]):
            return True
        choices = _choices(hint, flags.get(f"{name}type"), _default(fields[path[0]]))
        return any(field_exists(choice, path[1:], flags, name) for choice in choices)
    if dataclasses.is_dataclass(hint):
        return field_exists(hint, path[1:], flags, name)
    return typing.get_origin(hint) is dict or hint is dict  # a mapping's keys are the user's


def unknown_flags(parser, flags: dict[str, str]) -> list[str]:
    """The names of ``flags`` that ``parser`` (a config class, or an argparse parser) does not take."""
    if isinstance(parser, argparse.ArgumentParser):  # argparse lists its options in no public attribute
        return [name for name in flags if f"--{name}" not in parser._option_string_actions]
    return [name for name in flags if name not in PARSER_FLAGS and not field_exists(parser, name.split("."), flags)]
