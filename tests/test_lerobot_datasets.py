"""Datasets that lerobot 0.6.1 itself wrote (tests/fixtures/lerobot_0.6.1, see its README.md).

`mixed_sizes`: a 96x128 front camera and a 64x64 wrist camera as AV1 video, two tasks, an unused
feature (observation.velocity). `image_features`: both cameras as PNG image features in the data
parquet. `*_expected.npz` holds what lerobot's own LeRobotDataset returned for every frame.
"""

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from arpctl.cli import main
from arpctl.data.meta import DatasetMeta
from arpctl.data.reader import ChunkDataset
from arpctl.util.errors import DataError
from mw_fixtures import TINY

FIXTURES = Path(__file__).parent / "fixtures" / "lerobot_0.6.1"


def copy(name: str, tmp_path: Path) -> Path:
    """A writable copy (the reader keeps its decoded-frame cache inside the dataset)."""
    return Path(shutil.copytree(FIXTURES / name, tmp_path / name))


def edit_info(root: Path, change) -> None:
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    change(info)
    path.write_text(json.dumps(info))


@pytest.mark.parametrize("name", ["mixed_sizes", "image_features"])
def test_reader_returns_what_lerobot_returns(tmp_path, name, caplog):
    expected = np.load(FIXTURES / f"{name}_expected.npz")
    with caplog.at_level(logging.INFO, logger="arpctl"):
        ds = ChunkDataset(copy(name, tmp_path), horizon=1)
    assert ds.cameras == ["front", "wrist"]
    batch = ds.batch(np.arange(len(ds)))
    for camera in ds.cameras:
        got = expected[f"got/observation.images.{camera}"]
        assert batch["images"][camera].shape[2:4] == got.shape[1:3] == ds.image_shapes[camera]
        np.testing.assert_array_equal(batch["images"][camera][:, 0], got)   # decoded pixel for pixel
    np.testing.assert_array_equal(batch["actions"][:, 0], expected["got/action"])
    np.testing.assert_array_equal(batch["states"][:, 0], expected["got/observation.state"])
    np.testing.assert_array_equal(batch["episode_index"], expected["got/episode_index"])
    assert [ds.tasks[i] for i in batch["task_index"]] == expected["got/task"].tolist()
    assert len(ds.tasks) == 2
    ignored = [r.getMessage() for r in caplog.records if "ignoring" in r.getMessage()]
    assert len(ignored) == 1 and ignored[0].endswith("does not use: observation.velocity")


def test_mixed_sizes_are_kept_per_camera(tmp_path):
    ds = ChunkDataset(copy("mixed_sizes", tmp_path), horizon=4, history=2)
    assert ds.image_shapes == {"front": (96, 128), "wrist": (64, 64)}
    meta = DatasetMeta.from_dataset(ds)
    assert meta.image_shapes == {"front": [96, 128], "wrist": [64, 64]}
    # a run config written before image_shapes existed still loads: one size for every camera
    old = {k: v for k, v in meta.to_dict().items() if k != "image_shapes"}
    assert DatasetMeta(**old).image_shapes == {"front": [96, 128], "wrist": [96, 128]}


@pytest.mark.parametrize("name", ["mixed_sizes", "image_features"])
def test_train_and_evaluate_offline_on_a_lerobot_dataset(tmp_path, name, capsys):
    data, run = copy(name, tmp_path), tmp_path / "run"
    assert main(["train", str(data), "--out", str(run), *TINY, "--horizon", "4", "--tokenizer-epochs", "1",
                 "--policy-epochs", "1", "--steps-per-epoch", "2"]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["dataset_meta"]["image_shapes"] == {
        "mixed_sizes": {"front": [96, 128], "wrist": [64, 64]},
        "image_features": {"front": [64, 64], "wrist": [64, 64]}}[name]
    capsys.readouterr()
    assert main(["eval", str(run), "--dataset", str(data), "--all-episodes"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["samples"] == {"mixed_sizes": 30, "image_features": 11}[name]
    assert np.isfinite(report["refined_l1"])
    if name == "mixed_sizes":   # a dataset whose cameras have other sizes is refused in one line
        other = copy("image_features", tmp_path)
        assert main(["eval", str(run), "--dataset", str(other), "--all-episodes"]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "do not match the run's 4 / {'front': [96, 128]" in err[0]


def test_meta_world_refuses_cameras_of_different_sizes(tmp_path):
    from arpctl.envs.metaworld import metaworld_env_factory
    from arpctl.util.errors import UsageError

    meta = DatasetMeta.from_dataset(ChunkDataset(copy("mixed_sizes", tmp_path), horizon=1))
    with pytest.raises(UsageError, match="one square size; the run's cameras are front 96x128, wrist 64x64"):
        metaworld_env_factory(meta)


def test_missing_action_feature_is_one_line(tmp_path):
    root = copy("mixed_sizes", tmp_path)
    edit_info(root, lambda info: info["features"].pop("action"))
    with pytest.raises(DataError, match=r"info.json: no 'action' feature \(the dataset has: observation.state"):
        ChunkDataset(root, horizon=1)


def test_feature_without_a_shape_is_one_line(tmp_path):
    root = copy("mixed_sizes", tmp_path)
    edit_info(root, lambda info: info["features"]["observation.velocity"].pop("shape"))
    with pytest.raises(DataError, match="feature 'observation.velocity' has no shape"):
        ChunkDataset(root, horizon=1)


def test_dataset_without_proprioception_reads_images_only(tmp_path):
    root = copy("image_features", tmp_path)
    edit_info(root, lambda info: info["features"].pop("observation.state"))
    ds = ChunkDataset(root, horizon=2)
    assert ds.state_dim == 0 and ds.batch(np.arange(3))["states"].shape == (3, 1, 0)


def test_av1_is_decodable_by_the_installed_pyav():
    import av

    assert "av1" in av.codecs_available or "libdav1d" in av.codecs_available
