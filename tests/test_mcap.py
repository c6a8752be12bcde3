import gc
import tracemalloc

import numpy as np
import pytest

from arpctl.util.errors import DataError
from arpctl.sources import frame_decoding
from arpctl.sources.mcap import McapSource, find_bags, resample, split_points
from arpctl.sources.recipe import load_recipe
from fixtures import (MARKER, at_ns, grey_of, mcap_file, ordinal_of, truncate, write_bag,
                      write_recipe)


def convert(bag, recipe_path, salvage=False):
    source = McapSource(find_bags([bag]), load_recipe(recipe_path), salvage=salvage)
    return list(source), source


def camera_times(duration=1.0, hz=30.0, offset=0.005):
    return np.array([at_ns(offset + i / hz) for i in range(int(duration * hz) + 1)
                     if offset + i / hz <= duration])


# -- resampling, on its own ----------------------------------------------------------------------

def test_resample_takes_latest_at_or_before_never_future():
    rng = np.random.default_rng(1)
    times = {s: np.sort(rng.integers(0, 10**9, n)) for s, n in (("a", 40), ("b", 300))}
    res = resample(times, fps=25, max_age={"a": 1.0, "b": 1.0}, on_stale="drop")
    assert res.ticks[0] == max(t[0] for t in times.values())
    assert np.all(np.diff(res.ticks) == 40_000_000)
    for s, t in times.items():
        picked = t[res.picks[s]]
        assert np.all(picked <= res.ticks)                      # never from the future
        later = np.append(t, np.iinfo(np.int64).max)[res.picks[s] + 1]
        assert np.all(later > res.ticks)                        # and the latest such


def test_resample_stale_ticks_drop_or_end():
    ms = 1_000_000
    cam = np.array([0, 100, 200, 600, 700, 800]) * ms         # a 400 ms hole
    joints = np.arange(0, 801, 5) * ms
    ages = {"cam": 0.15, "joints": 0.15}
    drop = resample({"cam": cam, "joints": joints}, 10, ages, "drop")
    kept = (drop.ticks // ms).tolist()
    assert kept == [0, 100, 200, 300, 600, 700, 800] and drop.stale == 2
    end = resample({"cam": cam, "joints": joints}, 10, ages, "end")
    assert (end.ticks // ms).tolist() == [0, 100, 200, 300] and end.discarded == 5 and end.stale == 0


def test_split_points_on_silence():
    s = 1_000_000_000
    spans = split_points([np.array([0, s, 2 * s, 9 * s]), np.array([s // 2, 10 * s])], gap=3.0)
    assert spans == [(0, 2 * s), (9 * s, 10 * s)]
    assert split_points([np.array([0, 9 * s])], gap=None) == [(0, 9 * s)]


# -- bags -> episodes ----------------------------------------------------------------------------

def test_values_end_to_end_latest_at_or_before_each_tick(tmp_path):
    bag = write_bag(tmp_path / "bag", duration=1.0)
    (ep,), source = convert(bag, write_recipe(tmp_path / "r.toml", fps=7))
    cams = camera_times()
    ticks = cams[0] + np.round(np.arange(ep.length) * 1e9 / 7).astype(np.int64)
    assert ticks[-1] <= cams[-1] < ticks[-1] + 1e9 / 7
    # actions: [t, i] recorded at t + 1 us, 200 Hz
    action_ns = at_ns(0) + np.round(ep.actions[:, 0].astype(np.float64) * 1e9) + 1_000
    assert np.all(action_ns <= ticks + 1_000) and np.all(ticks - action_ns < 5_000_000 + 1_000)
    np.testing.assert_array_equal(ep.actions[:, 1], np.floor((ticks - at_ns(0) - 1_000) / 5e6))
    # frames: the latest camera frame at or before each tick
    expected = np.searchsorted(cams, ticks, side="right") - 1
    assert [ordinal_of(g) for g in grey_of(ep.images["image"])] == expected.tolist()
    assert source.stats[0]["frames"] == ep.length and source.stats[0]["stale_ticks_dropped"] == 0


def test_joints_sorted_by_name_or_recipe_order(tmp_path):
    bag = write_bag(tmp_path / "bag", joints=("j2", "j0", "j1"))
    (ep,), _ = convert(bag, write_recipe(tmp_path / "r.toml"))
    assert ep.state_names == ["j0.position", "j1.position", "j2.position"]
    np.testing.assert_allclose(ep.states[:, 1] - ep.states[:, 0], 1, atol=1e-6)
    np.testing.assert_allclose(ep.states[:, 2] - ep.states[:, 0], 2, atol=1e-6)
    recipe = write_recipe(tmp_path / "r2.toml",
                          state_extra='joints = ["j2", "j1"]\nfields = ["velocity", "position"]')
    (ep,), _ = convert(bag, recipe)
    assert ep.state_names == ["j2.velocity", "j1.velocity", "j2.position", "j1.position"]
    np.testing.assert_allclose(ep.states[0, :2], [-2, -1])
    np.testing.assert_allclose(ep.states[:, 2] - ep.states[:, 3], 1, atol=1e-6)


def test_empty_joint_field_is_an_error(tmp_path):
    bag = write_bag(tmp_path / "bag")   # effort is recorded empty, as many drivers do
    recipe = write_recipe(tmp_path / "r.toml", state_extra='fields = ["position", "effort"]')
    with pytest.raises(DataError, match=r"/joint_states at t=.*: effort has 0 values for 3 joints"):
        convert(bag, recipe)


def test_missing_joint_is_named(tmp_path):
    bag = write_bag(tmp_path / "bag")
    recipe = write_recipe(tmp_path / "r.toml", state_extra='joints = ["j0", "elbow"]')
    with pytest.raises(DataError, match=r"/joint_states at t=.*: joint 'elbow' missing \(the message has: j2, j0, j1\)"):
        convert(bag, recipe)


@pytest.mark.parametrize("image", ["png", "rgb8", "bgr8", "mono8"])
def test_image_encodings_upright_rgb(tmp_path, image):
    bag = write_bag(tmp_path / "bag", image=image, size=(48, 64))
    (ep,), _ = convert(bag, write_recipe(tmp_path / "r.toml"))
    frames = ep.images["image"]
    assert frames.shape == (ep.length, 24, 32, 3)
    marker = (255, 255, 255) if image == "mono8" else MARKER
    assert tuple(frames[1, 2, 2]) == marker          # marker block: top-left 6x8 after the resize
    assert tuple(frames[1, -2, -2]) != marker
    assert [ordinal_of(g) for g in grey_of(frames)][:3] == [0, 3, 6]


def test_jpeg_marker_lands_top_left(tmp_path):
    bag = write_bag(tmp_path / "bag", size=(96, 128))   # decoded at reduced size, then resized
    (ep,), _ = convert(bag, write_recipe(tmp_path / "r.toml"))
    corner = ep.images["image"][:, :4, :4].reshape(-1, 3).mean(axis=0)
    assert corner[0] > 200 and corner[1] < 60 and corner[2] < 60
    assert np.all(ep.images["image"][:, -4:, -4:, 0] < 230)


def test_header_time_base_uses_capture_stamps(tmp_path):
    bag = write_bag(tmp_path / "bag", camera_latency=0.05)
    (log_ep,), _ = convert(bag, write_recipe(tmp_path / "log.toml", fps=10))
    (hdr_ep,), _ = convert(bag, write_recipe(tmp_path / "hdr.toml", fps=10, time_base="header"))
    log_frames = [ordinal_of(g) for g in grey_of(log_ep.images["image"])]
    hdr_frames = [ordinal_of(g) for g in grey_of(hdr_ep.images["image"])]
    # log clock: the grid starts at the first frame (5 ms), frames 0, 3, 6 sit on the ticks.
    assert log_frames[:3] == [0, 3, 6]
    # capture clock: frame i is stamped at -45 ms + i/30 s, so the grid starts with the first
    # action (1 us, no header: log time); the latest frame stamped at or before 0, 100, 200 ms
    # is 1, 4, 7.
    assert hdr_frames[:3] == [1, 4, 7]
    np.testing.assert_allclose(hdr_ep.actions[:3, 0], [0.0, 0.1, 0.2], atol=1e-6)


def test_action_as_joint_state(tmp_path):
    bag = write_bag(tmp_path / "bag", action_type="joint_state")
    (ep,), _ = convert(bag, write_recipe(tmp_path / "r.toml"))
    assert ep.action_names == ["g0.position", "g1.position"]
    np.testing.assert_allclose(ep.actions[:, 0], -ep.actions[:, 1])
    assert np.all(np.diff(ep.actions[:, 1]) > 0)


def test_camera_outage_drops_or_ends(tmp_path):
    bag = write_bag(tmp_path / "bag", duration=1.0, camera_outage=(0.4, 0.75))
    (dropped,), source = convert(bag, write_recipe(tmp_path / "d.toml", fps=10, extra="max_age = 0.15"))
    # frames at 372 ms, then 772 ms: ticks at 605 and 705 ms have none within 150 ms
    assert source.stats[0]["stale_ticks_dropped"] == 2 and dropped.length == 8
    (ended,), source = convert(bag, write_recipe(tmp_path / "e.toml", fps=10, on_stale="end",
                                                 extra="max_age = 0.15"))
    assert ended.length == 6 and source.stats[0]["ticks_discarded"] == 4
    np.testing.assert_array_equal(ended.actions, dropped.actions[:6])


def test_split_on_gaps_and_folder_of_bags(tmp_path):
    write_bag(tmp_path / "bags" / "a", duration=2.5, gaps=((0.8, 1.6),))
    write_bag(tmp_path / "bags" / "b", duration=0.6)
    recipe = write_recipe(tmp_path / "r.toml", extra="split_gap = 0.5")
    source = McapSource(find_bags([tmp_path / "bags"]), load_recipe(recipe))
    episodes = list(source)
    assert [e.source.rsplit("/", 1)[1] for e in episodes] == ["a#0", "a#1", "b"]
    assert episodes[0].actions[-1, 0] < 0.8 and episodes[1].actions[0, 0] >= 1.6
    assert [s["episodes"] for s in source.stats] == [2, 1]


def test_bare_mcap_file(tmp_path):
    bag = write_bag(tmp_path / "bag")
    (ep,), _ = convert(mcap_file(bag), write_recipe(tmp_path / "r.toml"))
    assert ep.length == 10


def test_find_bags_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="empty: not a rosbag2 folder"):
        find_bags([tmp_path / "empty"])
    with pytest.raises(DataError, match="nothere: not found"):
        find_bags([tmp_path / "nothere"])
    (tmp_path / "x.bag").write_text("")
    with pytest.raises(DataError, match=r"expected a .mcap or .db3 file"):
        find_bags([tmp_path / "x.bag"])


# -- errors --------------------------------------------------------------------------------------

def test_corrupt_jpeg_names_topic_and_time(tmp_path):
    bag = write_bag(tmp_path / "bag", corrupt_frame=6)
    with pytest.raises(DataError) as err:
        convert(bag, write_recipe(tmp_path / "r.toml"))
    t = at_ns(0.005 + 6 / 30) / 1e9
    assert f"/cam/front at t={t:.6f} s: corrupt jpeg image" in str(err.value)


def test_corrupt_frame_not_picked_is_never_decoded(tmp_path):
    bag = write_bag(tmp_path / "bag", corrupt_frame=7)   # 10 fps picks frames 0, 3, 6, 9...
    (ep,), _ = convert(bag, write_recipe(tmp_path / "r.toml"))
    assert ep.length == 10


def test_missing_topic_lists_what_the_bag_has(tmp_path):
    bag = write_bag(tmp_path / "bag", cameras=("/cam/left",), extra_topic=True)
    with pytest.raises(DataError) as err:
        convert(bag, write_recipe(tmp_path / "r.toml"))
    message = str(err.value)
    assert "topic '/cam/front'" in message and "not found" in message
    for have in ("/cam/left (sensor_msgs/msg/CompressedImage)", "/action", "/diagnostics", "/joint_states"):
        assert have in message


def test_wrong_topic_type(tmp_path):
    bag = write_bag(tmp_path / "bag")
    recipe = write_recipe(tmp_path / "r.toml")
    recipe.write_text(recipe.read_text().replace('topic = "/joint_states"', 'topic = "/action"'))
    with pytest.raises(DataError, match="'/action' is std_msgs/msg/Float64MultiArray, expected sensor_msgs/msg/JointState"):
        convert(bag, recipe)


def chunk_ends(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [c.chunk_start_offset + c.chunk_length for c in make_reader(f).get_summary().chunk_indexes]


def test_truncated_bag_needs_salvage(tmp_path):
    bag = write_bag(tmp_path / "bag", duration=2.0, image="rgb8", size=(120, 160))
    ends = chunk_ends(mcap_file(bag))
    assert len(ends) >= 3
    cut = truncate(mcap_file(bag), 0.6)
    recipe = write_recipe(tmp_path / "r.toml")
    with pytest.raises(DataError, match=r"bag.mcap: cut off \(no summary at its end.*\); --salvage converts"):
        convert(bag, recipe)
    (ep,), source = convert(bag, recipe, salvage=True)
    (report,) = source.salvage_reports
    assert report.damaged and report.messages_recovered > 0
    assert report.bytes_dropped == cut - max(e for e in ends if e <= cut)
    # metadata.yaml knows the totals: 60 frames + 401 joint states + 401 actions
    assert report.messages_recovered + report.messages_dropped == 60 + 401 + 401
    assert 0.2 < report.seconds_dropped < 1.9
    assert 0 < ep.length < 20 and ep.actions[-1, 0] < 2.0 - report.seconds_dropped + 0.1
    assert [ordinal_of(g) for g in grey_of(ep.images["image"])][:3] == [0, 3, 6]


def test_truncated_bare_mcap_salvage_unknown_totals(tmp_path):
    bag = write_bag(tmp_path / "bag", duration=2.0, image="rgb8", size=(120, 160))
    path = mcap_file(bag)
    truncate(path, 0.6)
    (ep,), source = convert(path, write_recipe(tmp_path / "r.toml"), salvage=True)
    (report,) = source.salvage_reports
    assert report.messages_dropped is None and report.seconds_dropped is None
    assert "unknown" in report.line() and str(report.bytes_dropped) in report.line()


def test_truncated_before_any_chunk(tmp_path):
    bag = write_bag(tmp_path / "bag", duration=2.0, image="rgb8", size=(120, 160))
    truncate(mcap_file(bag), 0.1)
    with pytest.raises(DataError, match="nothing readable before the damage"):
        convert(bag, write_recipe(tmp_path / "r.toml"), salvage=True)


# -- memory --------------------------------------------------------------------------------------

# The bag libraries' own allocations (metadata parsing, generated deserializers, a chunk, its
# index) vary by a few KB from bag to bag: left out, by the line that made each allocation.
LIBRARIES = [tracemalloc.Filter(False, pattern) for pattern in ("*/ruamel/*", "*/rosbags/*", "<string>", "*/mcap/*")]


def held_bytes(bag, recipe, monkeypatch) -> dict[str, int]:
    """Bytes held for a bag as pass one ends (every time read) and as the first part comes."""
    held = {}
    plan = McapSource._plan

    def traced() -> int:
        gc.collect()  # garbage is not held
        return sum(t.size for t in tracemalloc.take_snapshot().filter_traces(LIBRARIES).traces)

    def at_plan(self, *args):
        held["pass one"] = traced()
        return plan(self, *args)

    with monkeypatch.context() as patch:
        patch.setattr(McapSource, "_plan", at_plan)
        tracemalloc.start()
        episodes = iter(McapSource(find_bags([bag]), recipe))
        try:
            next(episodes)  # the source, paused with its first part out
            held["first part"] = traced()
        finally:
            episodes.close()
            tracemalloc.stop()
    return held


def test_memory_held_grows_by_a_message_time_not_a_python_object(tmp_path, monkeypatch):
    """Between two bag lengths, what the conversion holds grows by about the 8 bytes of each message's
    time, not by a Python object (or a full-rate joint/action row) a message or a tick."""
    monkeypatch.setattr(frame_decoding, "PART_FRAMES", 32)  # a first part of the same size in both bags
    recipe = load_recipe(write_recipe(tmp_path / "r.toml", fps=30))
    kind = dict(image="rgb8", size=(120, 160))  # ~1 MiB chunks: a first part comes out of the same first chunk
    held_bytes(write_bag(tmp_path / "warm", duration=0.5, **kind), recipe, monkeypatch)  # first imports
    short, long = (held_bytes(write_bag(tmp_path / f"b{d}", duration=d, **kind), recipe, monkeypatch)
                   for d in (2.0, 8.0))
    messages = 6.0 * (30 + 200 + 200)   # a camera at 30 Hz, joint states and actions at 200 Hz
    per_message = {k: (long[k] - short[k]) / messages for k in short}
    assert per_message["pass one"] < 12, per_message
    assert per_message["first part"] < 12, per_message
