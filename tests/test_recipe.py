from pathlib import Path

import pytest

from arpctl.util.errors import DataError
from arpctl.sources.recipe import load_recipe

DATASETS = Path(__file__).resolve().parent.parent / "datasets"

MINIMAL = """
fps = 20
task = "stack"
[cameras.image]
topic = "/cam"
[state]
topic = "/joints"
[action]
topic = "/act"
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "r.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("name", sorted(p.name for p in DATASETS.glob("*.toml")))
def test_example_recipes_load(name):
    recipe = load_recipe(DATASETS / name)
    assert recipe.fps > 0 and recipe.task and recipe.cameras
    assert recipe.text.startswith("# Recipe:")
    assert len(recipe.topics) == len(recipe.cameras) + 2


def test_two_camera_example_values():
    recipe = load_recipe(DATASETS / "two_camera_arm_jpeg.toml")
    assert list(recipe.cameras) == ["image", "wrist_image"]
    assert recipe.time_base == "header" and recipe.split_gap == 2.0
    assert recipe.state.fields == ("position", "velocity")
    assert recipe.state.joints[0] == "shoulder_pan_joint"
    assert recipe.age_limit(recipe.cameras["image"]) == 0.07
    assert recipe.age_limit(recipe.cameras["wrist_image"]) == 0.1


def test_defaults(tmp_path):
    recipe = load_recipe(write(tmp_path, MINIMAL))
    assert recipe.time_base == "log" and recipe.on_stale == "drop" and recipe.split_gap is None
    assert recipe.cameras["image"].resize == (128, 128)
    assert recipe.age_limit(recipe.state) == pytest.approx(2 / 20)
    assert recipe.state.fields == ("position",) and recipe.state.joints is None
    assert recipe.topics == ["/cam", "/joints", "/act"]


@pytest.mark.parametrize("text, needle", [
    (MINIMAL + "colour = 1\n", "colour: unknown key"),
    ("bogus = 1\n" + MINIMAL, "bogus: unknown key"),
    (MINIMAL.replace('topic = "/cam"', 'topic = "/cam"\nrezise = [1, 2]'), "cameras.image.rezise: unknown key"),
    (MINIMAL.replace('topic = "/joints"', 'topic = "/joints"\njoint = ["a"]'), "state.joint: unknown key"),
])
def test_unknown_keys_are_rejected_naming_key_and_file(tmp_path, text, needle):
    path = write(tmp_path, text)
    with pytest.raises(DataError) as err:
        load_recipe(path)
    assert needle in str(err.value) and str(path) in str(err.value)


@pytest.mark.parametrize("edit, needle", [
    (("fps = 20", 'fps = "fast"'), "fps: expected an integer or a number"),
    (("fps = 20", "fps = true"), "fps: expected"),
    (("fps = 20", "fps = -5"), "fps: expected a positive finite number"),
    (("fps = 20", "fps = nan"), "fps: expected a positive finite number, got nan"),
    (("fps = 20", "fps = inf"), "fps: expected a positive finite number, got inf"),
    (("fps = 20", "fps = 20\nmax_age = -inf"), "max_age: expected a positive finite number"),
    (("fps = 20", 'fps = 20\non_corrupt = "ignore"'), "on_corrupt: expected one of 'stop', 'skip'"),
    (('topic = "/cam"', 'topic = "/joints"'), "cameras.image.topic: '/joints' is also the state topic"),
    (('topic = "/cam"', 'topic = "/act"'), "cameras.image.topic: '/act' is also the action topic"),
    (("fps = 20", 'fps = 20\ntime_base = "gps"'), "time_base: expected one of 'log', 'header'"),
    (("fps = 20", 'fps = 20\non_stale = "ignore"'), "on_stale: expected one of"),
    (('topic = "/cam"', 'topic = "/cam"\nresize = [64]'), "cameras.image.resize: expected [height, width]"),
    (('topic = "/cam"', 'topic = "/cam"\nresize = [63, 64]'), "cameras.image.resize: expected even numbers"),
    (('topic = "/joints"', 'topic = "/joints"\nfields = ["torque"]'), "'torque' is not one of"),
    (('topic = "/joints"', 'topic = "/joints"\njoints = ["a", "a"]'), "state.joints: has duplicates"),
    (('[action]\ntopic = "/act"', ""), "action: missing"),
    (('task = "stack"', ""), "task: missing"),
    (('[cameras.image]\ntopic = "/cam"', "cameras = {}"), "cameras: expected at least one"),
])
def test_bad_values_name_the_field(tmp_path, edit, needle):
    text = MINIMAL.replace(*edit)
    with pytest.raises(DataError) as err:
        load_recipe(write(tmp_path, text))
    assert needle in str(err.value)


def test_cameras_of_different_sizes(tmp_path):
    text = MINIMAL.replace("[state]", '[cameras.wrist]\ntopic = "/w"\nresize = [64, 48]\n[state]')
    recipe = load_recipe(write(tmp_path, text))
    assert {n: c.resize for n, c in recipe.cameras.items()} == {"image": (128, 128), "wrist": (64, 48)}
    assert recipe.on_corrupt == "stop"


def test_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(DataError, match="not valid TOML"):
        load_recipe(write(tmp_path, "fps = = 3"))
    with pytest.raises(DataError, match="cannot read recipe"):
        load_recipe(tmp_path / "absent.toml")
