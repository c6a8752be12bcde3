"""MetaWorldEnv: observations, seeding, upright frames, several EGL contexts, done."""

import numpy as np
import pytest

from arpctl.envs.metaworld import MetaWorldEnv
from arpctl.util.errors import UsageError


def not_blank(image):
    return image.mean() > 20 and image.std() > 10


def test_observation_layout_and_seeding():
    with MetaWorldEnv("pick-place-v3", seed=0, image_size=64) as env:
        obs = env.reset(seed=5)
        assert obs["images"]["corner2"].shape == (64, 64, 3)
        assert obs["images"]["corner2"].dtype == np.uint8
        assert obs["raw"].shape == (39,) and obs["state"].dtype == np.float32
        np.testing.assert_allclose(obs["state"], np.r_[obs["raw"][0:4], obs["raw"][18:22]], rtol=1e-6)
        assert not_blank(obs["images"]["corner2"])
        again = env.reset(seed=5)
        np.testing.assert_array_equal(again["raw"], obs["raw"])
        np.testing.assert_array_equal(again["images"]["corner2"], obs["images"]["corner2"])
        other = env.reset(seed=6)
        # Randomised reset: the object (raw[4:7]) and the goal (raw[36:39]) move with the seed.
        assert np.abs(other["raw"][4:7] - obs["raw"][4:7]).max() > 1e-3
        assert np.abs(other["raw"][36:39] - obs["raw"][36:39]).max() > 1e-3
        obs1, _, done, info = env.step(np.array([0.0, 0.0, 1.0, 0.0]))
        # state: previous frame in the second half
        np.testing.assert_allclose(obs1["state"][4:], other["state"][:4], atol=1e-6)
        assert obs1["state"][2] > other["state"][2] and not done and info["success"] is False


def test_frames_are_metaworld_frames_turned_upright():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    with MetaWorldEnv("reach-v3", seed=0, image_size=64) as env:
        ours = env.reset(seed=2)["images"]["corner2"].astype(int)
        # Metaworld's own (default, slow) renderer of the same scene and camera.
        ref_env = ALL_V3_ENVIRONMENTS["reach-v3"](render_mode="rgb_array", camera_name="corner2",
                                                  width=64, height=64)
        ref_env.model.cam_pos[:] = env._env.model.cam_pos
        ref_env.data.qpos[:], ref_env.data.qvel[:] = env._env.data.qpos, env._env.data.qvel
        ref_env.data.mocap_pos[:] = env._env.data.mocap_pos
        import mujoco

        mujoco.mj_forward(ref_env.model, ref_env.data)
        ref = ref_env.render().astype(int)
        ref_env.close()
    assert np.abs(ours - ref[::-1, ::-1]).mean() < 15
    for wrong in (ref, ref[::-1], ref[:, ::-1]):
        assert np.abs(ours - wrong).mean() > 2 * np.abs(ours - ref[::-1, ::-1]).mean()


@pytest.mark.parametrize("task", ["drawer-open-v3", "reach-v3"])
def test_first_frame_and_obs_show_this_layout(task):
    # Meta-World moves the drawer / reach's goal marker in the model after its last mj_forward: the
    # first frame must not show the previous episode's layout.
    import mujoco

    with MetaWorldEnv(task, seed=0, image_size=64) as env:
        env.reset(seed=1)
        first = env.reset(seed=2)
        mujoco.mj_forward(env._env.model, env._env.data)
        settled = env.render()["corner2"]
        np.testing.assert_array_equal(first["images"]["corner2"], settled)
        np.testing.assert_allclose(first["raw"][:18], env._env._get_curr_obs_combined_no_goal())
        np.testing.assert_array_equal(first["raw"][18:36], first["raw"][:18])
        # the layout differs from the previous episode's, or the check above proves nothing
        assert not np.array_equal(env.reset(seed=1)["images"]["corner2"], settled)


def test_two_envs_and_an_env_after_close_render_correctly():
    a = MetaWorldEnv("button-press-topdown-v3", seed=0, image_size=64)
    b = MetaWorldEnv("button-press-topdown-v3", seed=0, image_size=64)
    frame_a = a.reset(seed=3)["images"]["corner2"]
    frame_b = b.reset(seed=3)["images"]["corner2"]
    assert not_blank(frame_a) and not_blank(frame_b)
    np.testing.assert_array_equal(frame_a, frame_b)
    # Interleaved: stepping b must not change what a renders.
    b.step(np.array([1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(a.render()["corner2"], frame_a)
    assert not np.array_equal(b.render()["corner2"], frame_a)
    a.close()
    c = MetaWorldEnv("button-press-topdown-v3", seed=0, image_size=64)
    try:
        frame_c = c.reset(seed=3)["images"]["corner2"]
        assert not_blank(frame_c)
        np.testing.assert_array_equal(frame_c, frame_a)
        assert not_blank(b.render()["corner2"])
    finally:
        b.close()
        c.close()


def test_done_on_success_and_at_max_steps():
    from arpctl.sources.metaworld import expert_policy

    policy = expert_policy("reach-v3")
    with MetaWorldEnv("reach-v3", seed=0, image_size=16, max_steps=200) as env:
        obs, done, steps = env.reset(seed=1), False, 0
        while not done:
            obs, _, done, info = env.step(policy.get_action(obs["raw"]))
            steps += 1
        assert info["success"] and steps < 200
    with MetaWorldEnv("reach-v3", seed=0, image_size=16, max_steps=3) as env:
        env.reset()
        dones = [env.step(np.zeros(4))[2] for _ in range(3)]
        assert dones == [False, False, True]
        with pytest.raises(UsageError, match="reset"):
            env.step(np.zeros(4))


def test_bad_names():
    with pytest.raises(UsageError, match=r"unknown Meta-World task 'pick-place-v2'.*pick-place-v3"):
        MetaWorldEnv("pick-place-v2")
    with pytest.raises(UsageError, match=r"unknown Meta-World camera 'nope'.*corner2"):
        MetaWorldEnv("reach-v3", camera="nope", image_size=16)


def test_step_without_render():
    with MetaWorldEnv("reach-v3", seed=0, image_size=16) as env:
        first = env.reset(seed=0)
        obs, _, _, _ = env.step(np.array([0.0, 0.0, 1.0, 0.0]), render=False)
        assert obs["images"] == {} and obs["state"][2] > first["state"][2]
        assert not_blank(env.render()["corner2"])


def test_black_frames_are_an_error(monkeypatch):
    from arpctl.util.errors import ArpctlError

    with MetaWorldEnv("reach-v3", seed=0, image_size=16) as env:
        monkeypatch.setattr(env._renderer, "render", lambda data, camera: np.zeros((16, 16, 3), np.uint8))
        with pytest.raises(ArpctlError, match="all-black frame"):
            env.reset()
