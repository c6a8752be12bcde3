"""The LeRobotDataset v3.0 writer: layout, values, stats, atomicity, bad input."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from arpctl.data.episode import Episode
from arpctl.data.lerobot import write_dataset
from arpctl.util.errors import ArpctlError, DataError


def make_episode(length, task="reach-v3", seed=0, size=32, cameras=("corner2",)):
    rng = np.random.default_rng(seed)
    images = {}
    for c, camera in enumerate(cameras):
        # A smooth picture plus a bright bar whose row encodes the frame: frames are distinct.
        yy, xx = np.mgrid[0:size, 0:size]
        base = np.stack([xx * 4, yy * 4, np.full_like(xx, 60 + 40 * c + 25 * (seed % 4))], -1).astype(np.uint8)
        frames = np.repeat(base[None], length, axis=0)
        for t in range(length):
            row = (t * 2 + seed * 5) % (size - 4)
            frames[t, row:row + 4, :, :] = 250
        images[camera] = frames
    return Episode(actions=rng.uniform(-1, 1, (length, 4)), states=rng.normal(size=(length, 8)),
                   images=images, task=task, success=True, source=f"synthetic-{seed}")


def write(tmp_path, episodes, **kw):
    return write_dataset(episodes, tmp_path / "ds", fps=20, robot_type="sawyer",
                         provenance={"recipe": "test"}, **kw)


def test_layout_and_metadata(tmp_path):
    eps = [make_episode(7, "a", 0), make_episode(5, "b", 1), make_episode(6, "a", 2)]
    summary = write(tmp_path, iter(eps))
    root = tmp_path / "ds"
    assert summary["episodes"] == 3 and summary["frames"] == 18 and summary["tasks"] == ["a", "b"]

    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["total_episodes"] == 3 and info["total_frames"] == 18 and info["total_tasks"] == 2
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    video = info["features"]["observation.images.corner2"]
    assert video["dtype"] == "video" and video["shape"] == [32, 32, 3]
    # lossless RGB H.264 (what lerobot's decoders read back exactly)
    assert video["info"]["video.codec"] == "h264" and video["info"]["video.pix_fmt"] == "gbrp"
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert key in info["features"]
    assert (root / "videos/observation.images.corner2/chunk-000/file-000.mp4").stat().st_size > 0

    data = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    assert data["index"] == list(range(18))
    assert data["episode_index"] == [0] * 7 + [1] * 5 + [2] * 6
    assert data["frame_index"][7:12] == list(range(5))
    assert data["task_index"] == [0] * 7 + [1] * 5 + [0] * 6
    np.testing.assert_allclose(data["timestamp"][7:9], [0.0, 0.05], atol=1e-6)
    np.testing.assert_allclose(np.array(data["action"][12:]), eps[2].actions, atol=1e-7)

    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["length"] for e in episodes] == [7, 5, 6]
    assert [e["tasks"] for e in episodes] == [["a"], ["b"], ["a"]]
    assert episodes[1]["dataset_from_index"] == 7 and episodes[1]["dataset_to_index"] == 12
    assert episodes[2]["videos/observation.images.corner2/from_timestamp"] == pytest.approx(12 / 20)
    assert episodes[2]["videos/observation.images.corner2/to_timestamp"] == pytest.approx(18 / 20)
    assert episodes[0]["meta/episodes/chunk_index"] == 0

    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["a", "b"]
    assert tasks.column("task_index").to_pylist() == [0, 1]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]

    prov = json.loads((root / "meta/arpctl_provenance.json").read_text())
    assert prov["recipe"] == "test" and "synthetic-1" in prov["sources"] and prov["created"]


def test_stats(tmp_path):
    eps = [make_episode(9, seed=3), make_episode(4, seed=4)]
    write(tmp_path, eps)
    stats = json.loads((tmp_path / "ds/meta/stats.json").read_text())
    actions = np.concatenate([e.actions for e in eps])
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], actions.std(0), atol=1e-6)
    np.testing.assert_allclose(stats["action"]["q50"], np.median(actions, 0), atol=1e-6)
    assert stats["action"]["count"] == [13]
    for key in ("min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99"):
        assert key in stats["observation.state"]
    image = stats["observation.images.corner2"]
    assert np.array(image["mean"]).shape == (3, 1, 1)
    pixels = np.concatenate([e.images["corner2"] for e in eps]).reshape(-1, 3) / 255.0
    np.testing.assert_allclose(np.array(image["mean"]).ravel(), pixels.mean(0), atol=1e-9)
    np.testing.assert_allclose(np.array(image["max"]).ravel(), pixels.max(0))
    np.testing.assert_allclose(np.array(image["q50"]).ravel(),
                               np.quantile(pixels, 0.5, axis=0, method="inverted_cdf"))
    assert image["count"] == [13]


def test_refuses_existing_output_without_force(tmp_path):
    write(tmp_path, [make_episode(3)])
    with pytest.raises(ArpctlError, match="already exists"):
        write(tmp_path, [make_episode(4)])
    write(tmp_path, [make_episode(4)], force=True)
    assert json.loads((tmp_path / "ds/meta/info.json").read_text())["total_frames"] == 4


def test_failure_mid_write_leaves_nothing(tmp_path):
    def episodes():
        yield make_episode(5)
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        write(tmp_path, episodes())
    assert list(tmp_path.iterdir()) == []


def test_failure_mid_write_keeps_previous_output(tmp_path):
    write(tmp_path, [make_episode(3)])
    before = (tmp_path / "ds/meta/info.json").read_text()
    bad = make_episode(4, seed=1)
    bad.actions[2, 1] = np.nan
    with pytest.raises(DataError):
        write(tmp_path, [make_episode(5), bad], force=True)
    assert (tmp_path / "ds/meta/info.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


@pytest.mark.parametrize("field", ["actions", "states"])
def test_nan_or_inf_names_episode_and_field(tmp_path, field):
    bad = make_episode(6, seed=2, size=16)
    getattr(bad, field)[3, 0] = np.inf if field == "states" else np.nan
    name = "action" if field == "actions" else "observation.state"
    with pytest.raises(DataError, match=rf"episode 1 \(synthetic-2\): {name} has NaN/inf \(first at frame 3\)"):
        write(tmp_path, [make_episode(4, size=16), bad])
    assert not (tmp_path / "ds").exists()


def test_inconsistent_episodes_are_refused(tmp_path):
    other = make_episode(4, seed=1, size=16)
    other.actions = np.zeros((4, 7), np.float32)
    with pytest.raises(DataError, match="episode 1 .*action has dim 7"):
        write(tmp_path, [make_episode(4, size=16), other])
    with pytest.raises(DataError, match="cameras"):
        write(tmp_path, [make_episode(4, size=16), make_episode(4, size=16, cameras=("a",))])
    with pytest.raises(DataError, match="frames are"):
        write(tmp_path, [make_episode(4, size=16), make_episode(4, size=32)])
    with pytest.raises(DataError, match="no episodes"):
        write(tmp_path, [])
    assert not (tmp_path / "ds").exists()


def test_write_video_pads_odd_sizes_and_is_atomic(tmp_path):
    from arpctl.data.video import decode_video, write_video

    frames = make_episode(5, size=16).images["corner2"][:, :15, :15]
    path = write_video(tmp_path / "clip.mp4", frames, fps=30)
    decoded = []
    assert decode_video(path, 30, lambda t, rgb: decoded.append((t, rgb))) == 5
    assert [round(t * 30) for t, _ in decoded] == [0, 1, 2, 3, 4]
    assert decoded[0][1].shape == (16, 16, 3)
    assert np.abs(decoded[2][1][:15, :15].astype(int) - frames[2]).mean() < 8
    assert [p.name for p in tmp_path.iterdir()] == ["clip.mp4"]


def test_video_encoding_runs_behind_the_writer_and_its_errors_surface(tmp_path):
    """A part is encoded in the background: its error is raised by the next write, and close waits
    for the encoder, so the file holds every frame written."""
    from arpctl.data.video import VideoWriter, decode_video

    frames = make_episode(5, size=16).images["corner2"]
    writer = VideoWriter(tmp_path / "bad.mp4", 20, width=16, height=16)
    writer.write(np.zeros((2, 16, 16, 4), np.uint8))   # four channels: the encoder thread fails
    with pytest.raises(ValueError, match="shape"):
        writer.write(frames)
    writer.abort()
    writer = VideoWriter(tmp_path / "good.mp4", 20, width=16, height=16)
    for t in range(5):
        writer.write(frames[t:t + 1])
    writer.close()
    decoded = []
    decode_video(tmp_path / "good.mp4", 20, lambda t, rgb: decoded.append(rgb))
    np.testing.assert_array_equal(np.stack(decoded), frames)


def test_episodes_are_streamed_not_kept(tmp_path):
    import gc
    import weakref

    refs = []

    def episodes():
        for i in range(4):
            if i >= 2:
                gc.collect()
                assert refs[i - 2]() is None, f"episode {i - 2}'s frames are still held"
            episode = make_episode(6, seed=i, size=16)
            refs.append(weakref.ref(episode.images["corner2"]))
            yield episode
            del episode

    assert write(tmp_path, episodes())["episodes"] == 4


def test_no_cameras_and_no_state(tmp_path):
    from arpctl.data.reader import ChunkDataset

    ep = Episode(actions=np.ones((5, 3)), states=np.zeros((5, 0)), images={}, task="t")
    summary = write(tmp_path, [ep])
    assert summary["cameras"] == []
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["video_path"] is None and info["features"]["observation.state"]["shape"] == [0]
    ds = ChunkDataset(tmp_path / "ds", horizon=2)
    b = ds.batch(np.array([4]))
    assert b["states"].shape == (1, 1, 0) and b["images"] == {} and ds.cameras == []
    np.testing.assert_array_equal(b["action_is_pad"], [[False, True]])


def test_files_roll_over_at_the_size_limits(tmp_path):
    """Tiny limits: every episode starts a new data file and new videos; the reader sees one dataset."""
    from arpctl.data.reader import ChunkDataset

    eps = [make_episode(n, "ab"[i % 2], seed=i, cameras=("corner2", "wrist")) for i, n in enumerate((6, 4, 5))]
    one = write_dataset(eps, tmp_path / "one", fps=20, robot_type="sawyer", provenance={})
    many = write_dataset(eps, tmp_path / "many", fps=20, robot_type="sawyer", provenance={},
                         data_files_size_in_mb=1e-6, video_files_size_in_mb=1e-6)
    assert one["files"] == {"data": 1, "video": {"corner2": 1, "wrist": 1}}
    assert many["files"] == {"data": 3, "video": {"corner2": 3, "wrist": 3}}
    root = tmp_path / "many"
    assert sorted(p.name for p in (root / "data/chunk-000").iterdir()) == [
        "file-000.parquet", "file-001.parquet", "file-002.parquet"]
    rows = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["data/file_index"] for r in rows] == [0, 1, 2]
    assert [r["videos/observation.images.wrist/file_index"] for r in rows] == [0, 1, 2]
    assert [r["videos/observation.images.wrist/from_timestamp"] for r in rows] == [0.0, 0.0, 0.0]
    info = json.loads((root / "meta/info.json").read_text())
    assert info["data_files_size_in_mb"] == 1e-6 and info["total_frames"] == 15
    a, b = (ChunkDataset(tmp_path / name, horizon=3, history=2) for name in ("one", "many"))
    ids = np.arange(len(a))
    for key in ("actions", "states", "task_index", "episode_index"):
        np.testing.assert_array_equal(a.batch(ids)[key], b.batch(ids)[key])
    for camera in ("corner2", "wrist"):   # lossless video: every file gives back the frames exactly
        source = np.concatenate([e.images[camera] for e in eps])
        for ds in (a, b):
            np.testing.assert_array_equal(ds.batch(ids)["images"][camera][:, -1], source)


def test_episode_in_parts_is_one_episode(tmp_path):
    whole = make_episode(9, seed=3)
    parts = [Episode(actions=whole.actions[a:b], states=whole.states[a:b],
                     images={c: v[a:b] for c, v in whole.images.items()}, task=whole.task,
                     source=whole.source, continued=b < 9) for a, b in ((0, 4), (4, 8), (8, 9))]
    write_dataset([whole], tmp_path / "whole", fps=20, robot_type="x", provenance={})
    write_dataset(parts, tmp_path / "parts", fps=20, robot_type="x", provenance={})
    for name in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/stats.json"):
        assert (tmp_path / "whole" / name).read_bytes() == (tmp_path / "parts" / name).read_bytes()
    with pytest.raises(DataError, match="its last part never came"):
        write_dataset(parts[:2], tmp_path / "cut", fps=20, robot_type="x", provenance={})
    assert not (tmp_path / "cut").exists()
