"""ChunkDataset: chunks, padding, history, video cache, bad folders."""

import json
import os
import shutil

import numpy as np
import pytest

from arpctl.data import reader
from arpctl.data.lerobot import write_dataset
from arpctl.data.reader import ChunkDataset
from arpctl.util.errors import DataError
from tests.test_lerobot_writer import make_episode

LENGTHS = (9, 5, 7)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("reader") / "ds"
    episodes = [make_episode(n, task="ab"[i % 2], seed=i, size=32, cameras=("corner2", "wrist"))
                for i, n in enumerate(LENGTHS)]
    write_dataset(episodes, root, fps=10, robot_type="sawyer", provenance={})
    return root, episodes


def test_attributes(dataset):
    root, _ = dataset
    ds = ChunkDataset(root, horizon=4, history=2)
    assert len(ds) == sum(LENGTHS) and ds.num_episodes == 3
    assert (ds.fps, ds.action_dim, ds.state_dim) == (10.0, 4, 8)
    assert ds.cameras == ["corner2", "wrist"] and ds.image_shape == (32, 32)
    assert ds.tasks == ["a", "b"]
    assert ds.stats["action"]["mean"].shape == (4,)
    np.testing.assert_array_equal(ds.episode_index_of_sample, np.repeat([0, 1, 2], LENGTHS))
    np.testing.assert_array_equal(ds.sample_ids([2, 0]), list(range(14, 21)) + list(range(9)))


def test_chunks_pad_and_history(dataset):
    root, episodes = dataset
    ds = ChunkDataset(root, horizon=4, history=3)
    # Episode 1 is rows 9..13: sample at its frame 3 (row 12) runs past the end.
    b = ds.batch(np.array([12, 9, 0]))
    ep1 = episodes[1]
    np.testing.assert_allclose(b["actions"][0], ep1.actions[[3, 4, 4, 4]], atol=1e-7)
    np.testing.assert_array_equal(b["action_is_pad"][0], [False, False, True, True])
    np.testing.assert_array_equal(b["action_is_pad"][2], [False] * 4)
    # History: frames t-2..t, clamped at the episode start, never from the previous episode.
    np.testing.assert_allclose(b["states"][0], ep1.states[[1, 2, 3]], atol=1e-7)
    np.testing.assert_allclose(b["states"][1], ep1.states[[0, 0, 0]], atol=1e-7)
    np.testing.assert_allclose(b["states"][2], episodes[0].states[[0, 0, 0]], atol=1e-7)
    np.testing.assert_array_equal(b["task_index"], [1, 1, 0])
    np.testing.assert_array_equal(b["episode_index"], [1, 1, 0])
    assert b["actions"].dtype == np.float32 and b["states"].dtype == np.float32
    assert b["images"]["corner2"].shape == (3, 3, 32, 32, 3)
    assert b["images"]["corner2"].dtype == np.uint8
    assert b["task_index"].dtype == np.int64


def test_images_match_originals_and_are_upright(dataset):
    root, episodes = dataset
    ds = ChunkDataset(root, horizon=1, history=1)
    b = ds.batch(ds.sample_ids([0, 1, 2]))
    for camera in ("corner2", "wrist"):
        original = np.concatenate([e.images[camera] for e in episodes]).astype(np.int16)
        decoded = b["images"][camera][:, 0].astype(np.int16)
        # lossless storage: the frames come back exactly
        assert np.abs(decoded - original).max() == 0
        # Each decoded frame is closest to its own original, not to a neighbour.
        err = np.abs(decoded[:, None] - original[None]).mean(axis=(2, 3, 4))
        np.testing.assert_array_equal(err.argmin(axis=1), np.arange(len(original)))
        # Upright, not mirrored: far closer to the original than to its flips.
        for flipped in (original[:, ::-1], original[:, :, ::-1]):
            assert np.abs(decoded - flipped).mean() > 5 * np.abs(decoded - original).mean()


def test_no_future_frames_in_history(dataset):
    root, episodes = dataset
    ds = ChunkDataset(root, horizon=2, history=4)
    ids = np.arange(len(ds))
    b = ds.batch(ids)
    states = np.concatenate([e.states for e in episodes])
    # The last history entry is the current frame; earlier ones are never later than it.
    np.testing.assert_allclose(b["states"][:, -1], states, atol=1e-7)
    matches = (b["states"][:, :, None, :] == states[None, None]).all(-1)
    rows = matches.argmax(-1)
    assert (rows <= ids[:, None]).all()


def test_video_cache_is_reused(dataset, tmp_path):
    root, _ = dataset
    cache = tmp_path / "cache"
    first = ChunkDataset(root, horizon=2, cache_dir=cache)
    files = list(cache.glob("*/*.u8"))
    assert len(files) == 2
    stamp = {f: f.stat().st_mtime_ns for f in files}
    second = ChunkDataset(root, horizon=2, cache_dir=cache)
    assert {f: f.stat().st_mtime_ns for f in files} == stamp
    ids = np.array([0, 5, 20])
    np.testing.assert_array_equal(first.batch(ids)["images"]["wrist"],
                                  second.batch(ids)["images"]["wrist"])


def test_read_only_dataset_caches_elsewhere(dataset, tmp_path, monkeypatch):
    root, _ = dataset
    copy = tmp_path / "ro"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns(".arpctl_cache"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    if os.geteuid() == 0:  # root writes anywhere: make the dataset folder read-only to os.access
        real_access = os.access
        monkeypatch.setattr(reader.os, "access", lambda p, mode: real_access(p, mode)
                            and not str(p).startswith(str(copy)))
    os.chmod(copy, 0o555)
    try:
        ds = ChunkDataset(copy, horizon=2)
        assert len(ds.batch(np.array([1]))["images"]["corner2"]) == 1
        assert list((tmp_path / "home/.cache/arpctl").glob("*/*.u8"))
    finally:
        os.chmod(copy, 0o755)


def test_not_a_dataset(tmp_path):
    with pytest.raises(DataError, match=r"meta/info.json missing"):
        ChunkDataset(tmp_path, horizon=4)


def test_bad_fields_are_named(dataset, tmp_path):
    root, _ = dataset
    copy = tmp_path / "copy"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns(".arpctl_cache"))
    info_path = copy / "meta/info.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(DataError, match="codebase_version is 'v2.1'"):
        ChunkDataset(copy, horizon=4)
    del info["fps"]
    info_path.write_text(json.dumps(info))
    with pytest.raises(DataError, match="field 'fps' missing"):
        ChunkDataset(copy, horizon=4)
    info["fps"] = 10
    info_path.write_text(json.dumps(info))
    (copy / "meta/tasks.parquet").unlink()
    with pytest.raises(DataError, match="tasks.parquet: missing"):
        ChunkDataset(copy, horizon=4)
