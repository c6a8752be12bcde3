"""arpctl info: datasets, run folders, anything else."""

import json

import pytest

from arpctl.cli import main
from arpctl.data.lerobot import write_dataset
from tests.test_lerobot_writer import make_episode


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("info") / "ds"
    write_dataset([make_episode(6, "reach-v3", 0, size=16), make_episode(4, "push-v3", 1, size=16)],
                  root, fps=80, robot_type="sawyer", provenance={"source": "test"})
    return root


def test_dataset_json(dataset, capsys):
    assert main(["info", str(dataset), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["episodes"] == 2 and doc["frames"] == 10 and doc["fps"] == 80
    assert doc["tasks"] == ["reach-v3", "push-v3"]
    assert doc["features"]["observation.images.corner2"] == {"dtype": "video", "shape": [16, 16, 3]}
    assert doc["features"]["action"]["shape"] == [4]
    assert len(doc["stats"]["action"]["mean"]) == 4 and "timestamp" not in doc["stats"]
    assert doc["provenance"]["source"] == "test"


def test_dataset_human(dataset, capsys):
    assert main(["info", str(dataset)]) == 0
    out = capsys.readouterr().out
    assert "2 episodes, 10 frames at 80 fps" in out
    assert "observation.images.corner2  video" in out and "16x16x3" in out


def test_run_folder_uses_describe_run(tmp_path, capsys, monkeypatch):
    import arpctl.train.run_folder

    (tmp_path / "config.json").write_text("{}")
    monkeypatch.setattr(arpctl.train.run_folder, "describe_run", lambda path: {"run": str(path), "stages": {}})
    assert main(["info", str(tmp_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"run": str(tmp_path), "stages": {}}


def test_unknown_folder(tmp_path, capsys):
    assert main(["info", str(tmp_path)]) == 1
    assert "neither a dataset" in capsys.readouterr().err
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    assert main(["info", str(tmp_path)]) == 1
    assert "info.json: field 'fps' missing" in capsys.readouterr().err


def test_a_scalar_action_shape_is_a_one_line_error(dataset, tmp_path, capsys):
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy)
    info = json.loads((copy / "meta/info.json").read_text())
    info["features"]["action"]["shape"] = []
    (copy / "meta/info.json").write_text(json.dumps(info))
    assert main(["info", str(copy)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith("info.json: feature 'action' has shape [], expected [dim]") and len(err.splitlines()) == 1
