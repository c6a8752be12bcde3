import numpy as np
import pytest

from arpctl.util.errors import DataError
from arpctl.sources.libero import (ACTION_NAMES, STATE_NAMES, count_demos, instruction_from_filename,
                                   read_libero)
from fixtures import MARKER, STOVE, frame_grey, write_libero



@pytest.mark.parametrize("name, expected", [
    (STOVE, "turn on the stove"),
    ("LIVING_ROOM_SCENE2_put_both_the_soup_and_the_sauce_in_the_basket_demo.hdf5",
     "put both the soup and the sauce in the basket"),
    ("pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5",
     "pick up the alphabet soup and place it in the basket"),
])
def test_instruction_from_filename(name, expected):
    assert instruction_from_filename(f"/data/libero_90/{name}") == expected


def test_episode_values_state_and_upright_images(tmp_path):
    path = write_libero(tmp_path / STOVE, "turn on the stove", demos=2, steps=5, size=16)
    episodes = list(read_libero([path]))
    assert [e.source for e in episodes] == [f"{path}:demo_0", f"{path}:demo_1"]
    ep = episodes[1]
    assert ep.task == "turn on the stove" and ep.length == 5
    assert ep.state_names == STATE_NAMES and ep.action_names == ACTION_NAMES
    # state = joint_states (7) then gripper_states (2), as written by the fixture
    np.testing.assert_allclose(ep.states[2, :7], 1 + 0.02 + np.arange(7), rtol=1e-6)
    np.testing.assert_allclose(ep.states[2, 7:], [0.002, -0.002], rtol=1e-5)
    np.testing.assert_allclose(ep.actions[3], 100 + 30 + np.arange(7))
    # The fixture stores frames rotated 180 degrees; upright, the red marker is top-left.
    image, wrist = ep.images["image"], ep.images["wrist_image"]
    assert image.shape == (5, 16, 16, 3) and image.dtype == np.uint8 and image.flags.c_contiguous
    assert tuple(image[0, 0, 0]) == MARKER and tuple(image[0, -1, -1]) == (frame_grey(0),) * 3
    assert tuple(wrist[4, 0, 0]) == MARKER and tuple(wrist[4, -1, -1]) == (0, 0, 255)
    assert image[4, -1, -1, 0] == frame_grey(4)


def test_many_files_demos_in_numeric_order(tmp_path):
    a = write_libero(tmp_path / STOVE, "turn on the stove", demos=11, steps=2, size=8)
    b = write_libero(tmp_path / "open_the_drawer_demo.hdf5", "Open the drawer.", demos=1, steps=3, size=8)
    assert count_demos([a, b]) == 12
    episodes = list(read_libero([a, b]))
    assert [e.source.rsplit(":", 1)[1] for e in episodes[:11]] == [f"demo_{i}" for i in range(11)]
    # demo_10 holds actions 1000 + ..., so numeric (not text) order puts it last
    assert episodes[10].actions[0, 0] == 1000
    assert {e.task for e in episodes} == {"turn on the stove", "Open the drawer."}


def test_nan_and_inf_actions(tmp_path):
    path = write_libero(tmp_path / STOVE, "turn on the stove", demos=2, steps=6, nan_at=(1, 4))
    with pytest.raises(DataError) as err:
        list(read_libero([path]))
    assert str(err.value) == f"{path}: data/demo_1/actions: contains NaN at step 4"


def test_instruction_mismatch_names_file_and_both_texts(tmp_path):
    path = write_libero(tmp_path / STOVE, "turn off the stove")
    with pytest.raises(DataError) as err:
        list(read_libero([path]))
    message = str(err.value)
    assert str(path) in message and "'turn off the stove'" in message and "'turn on the stove'" in message


@pytest.mark.parametrize("kwargs, needle", [
    ({"problem_info": False}, "data.attrs[problem_info]: missing"),
    ({"drop_obs": "eye_in_hand_rgb"}, "data/demo_0/obs/eye_in_hand_rgb: missing"),
    ({"drop_obs": "gripper_states"}, "data/demo_0/obs/gripper_states: missing"),
])
def test_not_libero_fields(tmp_path, kwargs, needle):
    path = write_libero(tmp_path / STOVE, "turn on the stove", **kwargs)
    with pytest.raises(DataError) as err:
        list(read_libero([path]))
    assert str(err.value).startswith(f"{path}: ") and needle in str(err.value)


def test_hdf5_without_data_group(tmp_path):
    import h5py

    path = tmp_path / "other_demo.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("weights", data=np.zeros(3))
    with pytest.raises(DataError, match=r"other_demo.hdf5: data: missing \(not a LIBERO"):
        list(read_libero([path]))


def test_truncated_and_non_hdf5_files(tmp_path):
    path = write_libero(tmp_path / STOVE, "turn on the stove", demos=2, steps=6, size=32)
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)
    with pytest.raises(DataError, match="not a readable HDF5 file"):
        list(read_libero([path]))
    text = tmp_path / "notes_demo.hdf5"
    text.write_text("hello")
    with pytest.raises(DataError, match="notes_demo.hdf5: not a readable HDF5 file"):
        list(read_libero([text]))
    with pytest.raises(DataError, match="absent_demo.hdf5: not found"):
        list(read_libero([tmp_path / "absent_demo.hdf5"]))
