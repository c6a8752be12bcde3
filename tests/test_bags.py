"""rosbag2 bags as real recorders leave them: SQLite3 and MCAP, zstd, split files, service events,
definitions rosbags cannot use, wrong metadata counts, damage in the middle, cut-off ends.

Every bag is written with the rosbags writers in rosbag2's layout (tests/fixtures.py).
"""

import json
import random
import re
import sqlite3
import time

import numpy as np
import pytest

from arpctl.cli import main
from arpctl.data.reader import ChunkDataset
from arpctl.sources import frame_decoding, ros_messages
from arpctl.sources.mcap import McapSource, find_bags
from arpctl.sources.recipe import load_recipe
from arpctl.util.errors import DataError
from fixtures import (SERVICE_TOPIC, at_ns, bag_files, grey_of, mcap_file, ordinal_of, truncate, write_bag,
                      write_recipe)


def convert(bag, recipe, salvage=False):
    source = McapSource(find_bags([bag]), load_recipe(recipe), salvage=salvage)
    return list(source), source


def joined(episodes):
    return np.concatenate([e.actions for e in episodes]), np.concatenate([e.images["image"] for e in episodes])


@pytest.fixture
def recipe(tmp_path):
    return write_recipe(tmp_path / "r.toml")


@pytest.fixture
def skip_recipe(tmp_path):
    return write_recipe(tmp_path / "skip.toml", extra='on_corrupt = "skip"')


@pytest.mark.parametrize("kind", [dict(storage="sqlite3"), dict(storage="sqlite3", compression="message"),
                                  dict(compression="file"), dict(compression="message"),
                                  dict(compression="storage"), dict(split_at=0.5)])
def test_storages_compressions_and_split_bags_give_the_same_episode(tmp_path, recipe, kind):
    (plain,), _ = convert(write_bag(tmp_path / "plain"), recipe)
    episodes, _ = convert(write_bag(tmp_path / "bag", **kind), recipe)
    actions, images = joined(episodes)
    np.testing.assert_array_equal(actions, plain.actions)
    np.testing.assert_array_equal(images, plain.images["image"])


def test_sqlite3_definition_with_an_empty_encoding(tmp_path, recipe):
    """rosbag2 records an empty encoding where it had no definition; rosbags then raises KeyError ''."""
    bag = write_bag(tmp_path / "bag", storage="sqlite3")
    with sqlite3.connect(bag_files(bag)[0]) as db:
        db.execute("UPDATE message_definitions SET encoding = '', encoded_message_definition = ''")
    from rosbags.highlevel import AnyReader
    with pytest.raises(KeyError):
        AnyReader([bag]).open()
    (episode,), _ = convert(bag, recipe)   # the types of ROS 2 Humble (the bag names no distro)
    assert episode.length == 10 and episode.state_names == ["j0.position", "j1.position", "j2.position"]


def test_service_events_are_skipped_and_counted(tmp_path, recipe, capsys):
    bag = write_bag(tmp_path / "bag", service_events=True)
    from rosbags.highlevel import AnyReader, AnyReaderError
    with pytest.raises(AnyReaderError):   # its .srv-style definition does not parse in rosbags
        AnyReader([bag]).open()
    out = tmp_path / "ds"
    assert main(["convert", "mcap", str(bag), "--recipe", str(recipe), "--out", str(out)]) == 0
    assert f"skipped 1 service-event topic(s): {SERVICE_TOPIC}" in capsys.readouterr().out
    (_, source) = convert(bag, recipe)
    assert source.stats[0]["service_event_topics_skipped"] == [SERVICE_TOPIC]
    recipe.write_text(recipe.read_text().replace('topic = "/action"', f'topic = "{SERVICE_TOPIC}"'))
    with pytest.raises(DataError, match="records service events"):
        convert(bag, recipe)


def test_message_counts_come_from_the_files(tmp_path, recipe):
    bag = write_bag(tmp_path / "bag")
    meta = bag / "metadata.yaml"
    meta.write_text(re.sub(r"message_count: \d+", "message_count: 0", meta.read_text()))
    (episode,), source = convert(bag, recipe)
    assert episode.length == 10 and source.stats[0]["messages"]["state"] == 201


def test_split_bag_with_a_missing_file(tmp_path, recipe):
    bag = write_bag(tmp_path / "bag", duration=1.0, split_at=0.5)
    bag_files(bag)[1].unlink()
    with pytest.raises(DataError, match=r"bag: bag_1.mcap \(listed in metadata.yaml\) is missing; --salvage"):
        convert(bag, recipe)
    (episode,), source = convert(bag, recipe, salvage=True)
    (report,) = source.salvage_reports
    assert report.damaged and report.error == "file missing" and 0.4 < report.seconds_dropped < 0.6
    assert episode.length == 5 and episode.actions[-1, 0] < 0.5
    first_missing = write_bag(tmp_path / "other", duration=1.0, split_at=0.5)
    bag_files(first_missing)[0].unlink()
    with pytest.raises(DataError) as err:                 # nothing before it: salvage cannot help
        convert(first_missing, recipe)
    assert "other_0.mcap (listed in metadata.yaml) is missing" in str(err.value)
    assert "--salvage" not in str(err.value)


def test_cut_off_sqlite3_bag_is_salvaged(tmp_path, recipe):
    bag = write_bag(tmp_path / "bag", storage="sqlite3", duration=2.0, image="rgb8", size=(120, 160))
    truncate(bag_files(bag)[0], 0.6)
    with pytest.raises(DataError, match=r"bag.db3: cut off .*; --salvage converts what precedes the damage"):
        convert(bag, recipe)
    (episode,), source = convert(bag, recipe, salvage=True)
    (report,) = source.salvage_reports
    assert report.damaged and "malformed" in report.error and report.bytes_dropped > 0
    assert report.messages_recovered + report.messages_dropped == 60 + 401 + 401
    assert 0 < episode.length < 20 and episode.actions[-1, 0] < 2.0 - report.seconds_dropped + 0.1
    assert [ordinal_of(g) for g in grey_of(episode.images["image"])][:3] == [0, 3, 6]   # an exact prefix


def test_salvage_is_offered_only_where_it_helps(tmp_path, recipe):
    bag = write_bag(tmp_path / "bag")
    (bag / "metadata.yaml").write_text((bag / "metadata.yaml").read_text().replace(
        "storage_identifier: mcap", "storage_identifier: rosbag_v1"))
    with pytest.raises(DataError) as err:
        convert(bag, recipe)
    assert "storage_identifier 'rosbag_v1'" in str(err.value) and "--salvage" not in str(err.value)


def corrupt_chunk(path, which: int):
    """Invert 64 bytes in the middle of one chunk's (zstd) data; returns that chunk's index record."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    chunk = chunks[which]
    with open(path, "r+b") as f:
        at = chunk.chunk_start_offset + chunk.chunk_length // 2
        f.seek(at)
        data = bytes(b ^ 0xFF for b in f.read(64))
        f.seek(at)
        f.write(data)
    return chunk, len(chunks)


def test_corrupt_chunk_stops_or_is_skipped_with_the_frames_it_affects(tmp_path, recipe, skip_recipe):
    kind = dict(duration=3.0, image="rgb8", size=(120, 160), compression="storage")
    (whole,), _ = convert(write_bag(tmp_path / "whole", **kind), recipe)
    bag = write_bag(tmp_path / "bag", **kind)
    chunk, count = corrupt_chunk(mcap_file(bag), 1)
    assert count >= 3
    with pytest.raises(DataError, match=r"bag.mcap: chunk at byte \d+ .* is corrupt .*on_corrupt = \"skip\""):
        convert(bag, recipe)
    episodes, source = convert(bag, skip_recipe)
    stat = source.stats[0]
    assert len(stat["damage"]) == 1 and stat["ticks_dropped_damage"] > 0
    actions, images = joined(episodes)
    # inside the span no message is fresh (stale); around it a pick may have been lost (damage)
    assert len(actions) + stat["ticks_dropped_damage"] + stat["stale_ticks_dropped"] == whole.length
    # the ticks kept are the undamaged conversion's, value for value; none picks from before the span
    kept = np.isin(whole.actions[:, 1], actions[:, 1])
    np.testing.assert_array_equal(whole.actions[kept], actions)
    np.testing.assert_array_equal(whole.images["image"][kept], images)
    start, end = (chunk.message_start_time - at_ns(0)) / 1e9, (chunk.message_end_time - at_ns(0)) / 1e9
    lost = whole.actions[~kept, 0]
    assert lost.min() >= start - 0.11 and lost.max() <= end + 0.11


@pytest.mark.parametrize("topic", ["/joint_states", "/cam/front"])
def test_messages_that_do_not_deserialize_are_skipped_and_each_tick_takes_the_latest_good_one(tmp_path, topic):
    # 10 fps from the first frame (5 ms): the tick at 105 ms would take joint state 21 or frame 3.
    # The picks are found again in pass two by their place in the topic, past the skipped ones.
    bad = {"/joint_states": (3, 21, 50, 181), "/cam/front": (3, 10, 22)}[topic]
    bag = write_bag(tmp_path / "bag", undecodable={topic: bad})
    recipe = write_recipe(tmp_path / "r.toml", time_base="header", extra='on_corrupt = "skip"')
    with pytest.raises(DataError, match=f"{topic}: a message does not deserialize"):
        convert(bag, write_recipe(tmp_path / "stop.toml", time_base="header"))
    (ep,), source = convert(bag, recipe)
    assert source.stats[0]["corrupt_messages"] == len(bad)
    ticks = at_ns(0.005) + np.round(np.arange(ep.length) * 1e8).astype(np.int64)
    hz, first = (200, 0.0) if topic == "/joint_states" else (30, 0.005)
    good = np.array([i for i in range(int(1.0 * hz) + 1) if i not in bad and first + i / hz <= 1.0])
    latest = good[np.searchsorted([at_ns(first + i / hz) for i in good], ticks, side="right") - 1]
    if topic == "/joint_states":  # joint j0's position is its message's time
        np.testing.assert_array_equal(ep.states[:, 0], (latest / hz).astype(np.float32))
    else:
        assert [ordinal_of(g) for g in grey_of(ep.images["image"])] == latest.tolist()
    np.testing.assert_array_equal(ep.actions[:, 1], np.floor((ticks - at_ns(0) - 1_000) / 5e6))


def test_flipped_bytes_in_a_jpeg_stop_or_drop_that_frame(tmp_path, recipe, skip_recipe, capsys):
    bag = write_bag(tmp_path / "bag", size=(96, 128), flipped_frame=6)   # 10 fps picks frames 0, 3, 6...
    with pytest.raises(DataError) as err:
        convert(bag, recipe)
    t = at_ns(0.005 + 6 / 30) / 1e9
    assert f"/cam/front at t={t:.6f} s: corrupt jpeg image" in str(err.value)
    (episode,), source = convert(bag, skip_recipe)
    assert source.stats[0]["corrupt_images"] == 1 and source.stats[0]["frames_dropped_corrupt"] == 1
    assert episode.length == 9 and 2 not in [ordinal_of(g) // 3 for g in grey_of(episode.images["image"])]
    out = tmp_path / "ds"
    assert main(["convert", "mcap", str(bag), "--recipe", str(skip_recipe), "--out", str(out)]) == 0
    assert "1 corrupt image(s) skipped: 1 frames dropped" in capsys.readouterr().out


def test_a_topic_that_ends_early_shows_with_the_frames_lost(tmp_path, recipe, capsys):
    bag = write_bag(tmp_path / "bag", duration=2.0, action_until=0.5)
    (episode,), source = convert(bag, recipe)
    assert episode.length == 5
    assert source.stats[0]["ended_early"] == {"action": {"topic": "/action", "seconds": 1.499999,
                                                         "frames_lost": 15}}
    assert main(["convert", "mcap", str(bag), "--recipe", str(recipe), "--out", str(tmp_path / "ds")]) == 0
    assert "/action (action) ended 1.50 s before the other topics: 15 frames lost" in capsys.readouterr().out


@pytest.mark.parametrize("line, needle", [
    ("fps = nan", "fps: expected a positive finite number, got nan"),
    ("fps = inf", "fps: expected a positive finite number, got inf"),
])
def test_bad_recipe_numbers_are_one_line_exit_1(tmp_path, capsys, line, needle):
    bag = write_bag(tmp_path / "bag")
    recipe = write_recipe(tmp_path / "r.toml")
    recipe.write_text(recipe.read_text().replace("fps = 10", line))
    assert main(["convert", "mcap", str(bag), "--recipe", str(recipe), "--out", str(tmp_path / "ds")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and not (tmp_path / "ds").exists()


def test_camera_topic_that_is_the_joint_state_topic_is_one_line_exit_1(tmp_path, recipe, capsys):
    bag = write_bag(tmp_path / "bag")
    recipe.write_text(recipe.read_text().replace('topic = "/cam/front"', 'topic = "/joint_states"'))
    assert main(["convert", "mcap", str(bag), "--recipe", str(recipe), "--out", str(tmp_path / "ds")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'/joint_states' is also the state topic" in err[0]


def test_cameras_of_different_sizes_convert(tmp_path, recipe):
    bag = write_bag(tmp_path / "bag", cameras=("/cam/front", "/cam/wrist"), size=(96, 128))
    recipe.write_text(recipe.read_text() + '\n[cameras.wrist]\ntopic = "/cam/wrist"\nresize = [16, 16]\n')
    out = tmp_path / "ds"
    assert main(["convert", "mcap", str(bag), "--recipe", str(recipe), "--out", str(out)]) == 0
    ds = ChunkDataset(out, horizon=2)
    assert ds.image_shapes == {"image": (24, 32), "wrist": (16, 16)}


# -- deterministic conversion ---------------------------------------------------------------------

def convert_to(tmp_path, name, bag, recipe, monkeypatch, jitter: bool, threads: int):
    """Convert with frames decoded by `threads` threads, each decode delayed at random when `jitter`."""
    rng = random.Random(name)  # a different jitter per run
    decode = ros_messages.Frame.__call__

    def late(self, msg, t_ns):
        if jitter:
            time.sleep(rng.random() * 0.004)
        return decode(self, msg, t_ns)

    monkeypatch.setattr(ros_messages.Frame, "__call__", late)
    monkeypatch.setattr(frame_decoding, "DECODE_THREADS", threads)
    out = tmp_path / name
    assert main(["convert", "mcap", str(bag), "--recipe", str(recipe), "--out", str(out)]) == 0
    monkeypatch.undo()
    return out


def test_same_bag_gives_byte_identical_data_and_the_same_frames(tmp_path, recipe, monkeypatch):
    # textured 480x640 JPEGs into 40x56 frames. Formerly the first frames decoded at full size or at
    # a reduced one depending on which decode thread finished first: with this jitter, two of three
    # runs of that code gave other pixels than a one-thread run
    bag = write_bag(tmp_path / "bag", size=(480, 640), duration=1.0, texture=True)
    recipe.write_text(recipe.read_text().replace("resize = [24, 32]", "resize = [40, 56]"))
    runs = [convert_to(tmp_path, f"ds{i}", bag, recipe, monkeypatch, jitter, threads)
            for i, (jitter, threads) in enumerate([(False, 1)] + [(True, 4)] * 4)]
    parquet = [(r / "data/chunk-000/file-000.parquet").read_bytes() for r in runs]
    assert all(p == parquet[0] for p in parquet)
    frames = [ChunkDataset(r, horizon=1).batch(np.arange(10))["images"]["image"] for r in runs]
    for other in frames[1:]:
        np.testing.assert_array_equal(frames[0], other)


def test_long_episodes_come_in_parts_and_give_the_same_dataset(tmp_path, recipe, monkeypatch):
    bag = write_bag(tmp_path / "bag", duration=2.0)
    whole = convert_to(tmp_path, "whole", bag, recipe, monkeypatch, False, 2)
    monkeypatch.setattr(frame_decoding, "PART_FRAMES", 3)
    parts = list(McapSource(find_bags([bag]), load_recipe(recipe)))
    assert [p.length for p in parts] == [3] * 6 + [2] and [p.continued for p in parts] == [True] * 6 + [False]
    main(["convert", "mcap", str(bag), "--recipe", str(recipe), "--out", str(tmp_path / "parts")])
    monkeypatch.undo()
    for name in ("data/chunk-000/file-000.parquet", "meta/stats.json"):
        assert (whole / name).read_bytes() == (tmp_path / "parts" / name).read_bytes()
    info = [json.loads((r / "meta/info.json").read_text()) for r in (whole, tmp_path / "parts")]
    assert info[0] == info[1] and info[0]["total_episodes"] == 1
