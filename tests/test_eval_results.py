import json
import sys
from pathlib import Path

import pytest

from lerobot_gaussianwam.benchmark.results import (
    EpisodeResult,
    ResultLog,
    dimension_sources,
    markdown_table,
    sources_note,
    success_table,
)

ROOT = Path(__file__).resolve().parents[1]


def result(dimension, level, success, task=0, episode=0, suite="libero_spatial"):
    return EpisodeResult(suite, dimension, level, task, episode, success)


def test_table_columns_follow_the_paper():
    results = [
        result("clean", 0, True),
        result("clean", 0, False, episode=1),
        result("camera", 1, True),
        result("camera", 3, False),
        result("camera", 0, True, episode=2),
        result("noise", 2, True),
    ]
    table = success_table(results)
    assert list(table) == ["LIBERO", "Camera", "Robot", "Lang.", "Light", "BG", "Noise", "Layout", "Overall"]
    assert table["LIBERO"] == pytest.approx(200 / 3)  # level 0 of a perturbation is a clean run
    assert table["Camera"] == 50.0 and table["Noise"] == 100.0 and table["Robot"] is None
    assert table["Overall"] == pytest.approx(200 / 3)
    text = markdown_table({"FastWAM": table})
    assert text.splitlines()[0].startswith("| Method | LIBERO | Camera |") and "| -- |" in text


def test_official_and_procedural_episodes_pool_per_column_and_are_told_apart(tmp_path):
    results = [
        result("camera", None, True),
        result("camera", 2, False),
        result("noise", None, False),
        result("clean", 0, True),
        result("robot", 0, True, episode=1),
    ]
    table = success_table(results)
    assert table["Camera"] == 50.0 and table["Noise"] == 0.0 and table["LIBERO"] == 100.0
    sources = dimension_sources(results)
    assert sources == {
        "LIBERO": {"LIBERO": 2},
        "Camera": {"official LIBERO-Plus tasks": 1, "procedural wrappers": 1},
        "Noise": {"official LIBERO-Plus tasks": 1},
    }
    assert sources_note(sources).splitlines() == [
        "- LIBERO: LIBERO",
        "- official LIBERO-Plus tasks: Camera, Noise",
        "- procedural wrappers: Camera",
    ]
    log = ResultLog(tmp_path / "episodes.jsonl")
    log.path.write_text(
        '{"suite": "libero_goal", "dimension": "light", "level": 3, "task": 1, "episode": 0, "success": true}\n'
    )  # a line written before task names were logged
    log.append(EpisodeResult("libero_goal", "camera", None, 0, 0, False, task_name="x_view_0_0_100_2_4_initstate_0"))
    assert [(r.level, r.task_name, r.source) for r in log.read()] == [
        (3, None, "procedural wrappers"),
        (None, "x_view_0_0_100_2_4_initstate_0", "official LIBERO-Plus tasks"),
    ]


def test_log_survives_a_crash_mid_line_and_resumes(tmp_path):
    log = ResultLog(tmp_path / "episodes.jsonl")
    log.append(result("clean", 0, True))
    log.append(result("light", 2, False, task=3))
    with open(log.path, "a") as f:
        f.write('{"suite": "libero_spatial", "dimen')  # the process died while writing
    assert log.done() == {("libero_spatial", "clean", 0, 0, 0), ("libero_spatial", "light", 2, 3, 0)}
    log.append(result("light", 2, True, task=4))
    assert len(log.read()) == 3
    with pytest.raises(ValueError, match="unknown perturbation dimension 'lighting'"):
        result("lighting", 1, True)


def make_table_main(monkeypatch):
    """eval/make_table.py's main, loaded in this process."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_table", ROOT / "eval" / "make_table.py")
    script = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "make_table", script)  # draccus reads its config's annotations there
    spec.loader.exec_module(script)
    return script.main


def test_make_table_cli_writes_markdown_json_and_plot(tmp_path, monkeypatch, capsys):
    log = ResultLog(tmp_path / "a" / "episodes.jsonl")
    for i, success in enumerate([True, True, False]):
        log.append(result("robot", 1, success, episode=i))
    record = {"checkpoint": "/runs/g/pretrained_model", "checkpoint_digest": "0123456789abcdef0123", "seed": 1000}
    (tmp_path / "a" / "run.json").write_text(json.dumps(record))  # the runner's record beside its log
    out = tmp_path / "table"
    other = ResultLog(tmp_path / "b.jsonl")
    other.append(result("robot", 1, False))
    make_table_main(monkeypatch)(
        [f'--logs={{"FastWAM + GaussianWAM": {log.path}, FastWAM: {other.path}}}', f"--output_dir={out}"]
    )
    stdout = capsys.readouterr().out
    assert "| FastWAM + GaussianWAM | -- | -- | 66.67 |" in stdout
    assert stdout.index("| FastWAM + GaussianWAM |") < stdout.index("| FastWAM | -- | -- | 0.00 |")
    assert "- procedural wrappers: Robot" in (out / "table.md").read_text()
    assert (
        "Checkpoints:\n- FastWAM + GaussianWAM: `/runs/g/pretrained_model` (files 0123456789ab, seed 1000)\n"
        "- FastWAM: checkpoint not recorded\n"
    ) in (out / "table.md").read_text()
    assert (out / "table.json").is_file() and (out / "bars.png").read_bytes()[:4] == b"\x89PNG"


def test_make_table_names_a_log_that_is_not_there(tmp_path, capsys, monkeypatch):
    with pytest.raises(SystemExit) as exit_info:
        make_table_main(monkeypatch)([f"--logs={{A: {tmp_path / 'none.jsonl'}}}"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == f"make_table: no episode log at ['{tmp_path / 'none.jsonl'}']\n"
