"""`arpctl convert` end to end: convert, read back with ChunkDataset, exit codes, atomic output."""

import json

import numpy as np
import pytest

from arpctl.cli import main
from arpctl.data.reader import ChunkDataset
from arpctl.sources.libero import read_libero
from arpctl.sources.mcap import McapSource, find_bags
from arpctl.sources.recipe import load_recipe
from cli_checks import leftovers
from fixtures import (STOVE, grey_of, mcap_file, ordinal_of, truncate, write_bag, write_libero,
                      write_recipe)

DRAWER = "open_the_drawer_demo.hdf5"


def test_libero_round_trip(tmp_path, capsys):
    a = write_libero(tmp_path / STOVE, "turn on the stove", demos=2, steps=5, size=32)
    b = write_libero(tmp_path / DRAWER, "open the drawer", demos=1, steps=4, size=32)
    out = tmp_path / "ds"
    assert main(["convert", "libero", str(a), str(b), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 3 and summary["frames"] == 14 and summary["fps"] == 20
    ds = ChunkDataset(out, horizon=4, cache_dir=tmp_path / "cache")
    assert ds.tasks == ["turn on the stove", "open the drawer"]
    assert ds.cameras == ["image", "wrist_image"] and ds.image_shape == (32, 32)
    assert ds.state_dim == 9 and ds.action_dim == 7 and ds.fps == 20
    batch = ds.batch(ds.sample_ids([2]))
    source = list(read_libero([b]))[0]
    np.testing.assert_allclose(batch["actions"][:, 0], source.actions, rtol=1e-6)
    np.testing.assert_allclose(batch["states"][:, 0], source.states, rtol=1e-6)
    assert batch["task_index"].tolist() == [1] * 4
    # upright after the video round trip: red top-left, grey bottom-right
    image = batch["images"]["image"][:, 0].astype(int)
    assert np.all(image[:, 1:6, 1:6, 0] > 180) and np.all(image[:, 1:6, 1:6, 1] < 90)
    assert np.all(np.abs(image[:, -6:, -6:, 0] - image[:, -6:, -6:, 1]) < 30)
    provenance = json.loads((out / "meta" / "arpctl_provenance.json").read_text())
    assert str(a) in json.dumps(provenance) and "libero" in json.dumps(provenance)


def test_mcap_round_trip(tmp_path, capsys):
    bag = write_bag(tmp_path / "bag", duration=1.5, cameras=("/cam/front", "/cam/wrist"))
    recipe = write_recipe(tmp_path / "r.toml")
    recipe.write_text(recipe.read_text() + '\n[cameras.wrist]\ntopic = "/cam/wrist"\nresize = [24, 32]\n')
    out = tmp_path / "ds"
    assert main(["convert", "mcap", str(bag), "--recipe", str(recipe), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 1 and summary["frames"] == 15 and summary["salvaged"] == []
    assert summary["bags"][0]["messages"]["state"] == 301
    ds = ChunkDataset(out, horizon=3, cache_dir=tmp_path / "cache")
    assert ds.cameras == ["image", "wrist"] and ds.tasks == ["pick up the cube"] and ds.fps == 10
    (episode,) = McapSource(find_bags([bag]), load_recipe(recipe))
    batch = ds.batch(np.arange(len(ds)))
    np.testing.assert_allclose(batch["actions"][:, 0], episode.actions, rtol=1e-6)
    np.testing.assert_allclose(batch["states"][:, 0], episode.states, rtol=1e-6)
    assert [ordinal_of(g) for g in grey_of(batch["images"]["image"][:, 0])] == [k % 35 for k in range(0, 45, 3)]
    provenance = json.loads((out / "meta" / "arpctl_provenance.json").read_text())
    assert provenance["recipe"] == recipe.read_text() and provenance["arpctl_version"]


def test_existing_output_needs_force(tmp_path, capsys):
    path = write_libero(tmp_path / STOVE, "turn on the stove", demos=1, steps=3)
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["convert", "libero", str(path), "--out", str(out)]) == 1
    assert "already exists (use --force" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"
    # --force replaces only what arpctl wrote: a folder of the user's is kept
    assert main(["convert", "libero", str(path), "--out", str(out), "--force"]) == 1
    assert "not an arpctl dataset" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"
    (out / "keep.txt").unlink()  # an empty folder is free
    assert main(["convert", "libero", str(path), "--out", str(out)]) == 0
    assert "wrote 1 episodes, 3 frames" in capsys.readouterr().out
    (out / "meta" / "mine.txt").write_text("added by hand")
    assert main(["convert", "libero", str(path), "--out", str(out), "--force"]) == 0
    assert not (out / "meta" / "mine.txt").exists() and (out / "meta" / "info.json").is_file()
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("kwargs, name, needle", [
    ({"nan_at": (1, 2)}, STOVE, "data/demo_1/actions: contains NaN at step 2"),
    ({}, "KITCHEN_SCENE3_turn_off_the_stove_demo.hdf5", "does not match the file name's"),
])
def test_bad_libero_exits_1_and_leaves_nothing(tmp_path, capsys, kwargs, name, needle):
    path = write_libero(tmp_path / "in" / name, "turn on the stove", demos=2, steps=4, **kwargs)
    out = tmp_path / "ds"
    assert main(["convert", "libero", str(path), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert needle in err and err.splitlines()[-1].startswith("arpctl: error: ")
    assert not out.exists() and leftovers(tmp_path) == []


def test_truncated_bag_exit_codes_and_salvage(tmp_path, capsys):
    bag = write_bag(tmp_path / "bag", duration=2.0, image="rgb8", size=(120, 160))
    truncate(mcap_file(bag), 0.6)
    recipe = write_recipe(tmp_path / "r.toml")
    out = tmp_path / "ds"
    args = ["convert", "mcap", str(bag), "--recipe", str(recipe), "--out", str(out), "--json"]
    assert main(args) == 1
    assert "--salvage" in capsys.readouterr().err
    assert not out.exists() and leftovers(tmp_path) == []
    assert main(args + ["--salvage"]) == 0
    captured = capsys.readouterr()
    assert "arpctl: salvage: " in captured.err and "bytes" in captured.err
    (report,) = json.loads(captured.out)["salvaged"]
    assert report["damaged"] and report["bytes_dropped"] > 0 and report["messages_dropped"] > 0
    assert ChunkDataset(out, horizon=2, cache_dir=tmp_path / "cache").num_episodes == 1


def test_bad_recipe_and_corrupt_frame_exit_1(tmp_path, capsys):
    bag = write_bag(tmp_path / "bag", corrupt_frame=3)
    bad = write_recipe(tmp_path / "bad.toml", extra="fsp = 10")
    out = tmp_path / "ds"
    assert main(["convert", "mcap", str(bag), "--recipe", str(bad), "--out", str(out)]) == 1
    assert "bad.toml: fsp: unknown key" in capsys.readouterr().err
    good = write_recipe(tmp_path / "good.toml")
    assert main(["convert", "mcap", str(bag), "--recipe", str(good), "--out", str(out)]) == 1
    assert "/cam/front at t=" in capsys.readouterr().err
    assert not out.exists() and leftovers(tmp_path) == []


def test_usage_errors_exit_2(tmp_path):
    with pytest.raises(SystemExit) as err:
        main(["convert", "mcap", str(tmp_path), "--out", str(tmp_path / "o")])  # no --recipe
    assert err.value.code == 2


def test_human_summary_mentions_left_out_ticks(tmp_path, capsys):
    bag = write_bag(tmp_path / "bag", camera_outage=(0.4, 0.75))
    recipe = write_recipe(tmp_path / "r.toml", extra="max_age = 0.15")
    assert main(["convert", "mcap", str(bag), "--recipe", str(recipe), "--out", str(tmp_path / "ds"), "-v"]) == 0
    out = capsys.readouterr().out
    assert "wrote 1 episodes, 8 frames (10 fps)" in out and "2 ticks had no fresh message" in out
