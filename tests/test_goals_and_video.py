"""Goal photos from a user's folder, and rollout videos."""

import numpy as np
import pytest
from PIL import Image

from envs.goals import GoalImageError, load_goal_images
from envs.video import write_video


def _photo(height: int, width: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


@pytest.fixture
def goal_folder(tmp_path):
    Image.fromarray(_photo(120, 160)).save(tmp_path / "a_success.png")
    Image.fromarray(_photo(200, 150, seed=1)).save(tmp_path / "b_success.JPG")
    (tmp_path / ".DS_Store").write_bytes(b"\0")
    return tmp_path


def test_goal_photos_are_cropped_resized_and_stacked(goal_folder):
    images = load_goal_images(goal_folder, size=32)
    assert images.shape == (2, 32, 32, 3) and images.dtype == np.uint8
    flat_grey = np.full((64, 96, 3), 128, np.uint8)
    Image.fromarray(flat_grey).save(goal_folder / "c_grey.png")
    assert np.all(load_goal_images(goal_folder, size=16)[-1] == 128)


@pytest.mark.parametrize(
    "name, write",
    [
        ("broken.png", lambda path: path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)),
        ("notes.txt", lambda path: path.write_text("not an image")),
        ("grey.png", lambda path: Image.fromarray(_photo(40, 40)[..., 0]).save(path)),
        ("alpha.png", lambda path: Image.fromarray(np.dstack([_photo(40, 40)] * 2)[..., :4]).save(path)),
    ],
)
def test_a_bad_file_gives_one_error_naming_it(goal_folder, name, write):
    write(goal_folder / name)
    with pytest.raises(GoalImageError, match=name) as error:
        load_goal_images(goal_folder)
    assert "a_success" not in str(error.value)


def test_missing_or_empty_folder_is_refused(tmp_path):
    with pytest.raises(GoalImageError, match="no goal images"):
        load_goal_images(tmp_path)
    with pytest.raises(GoalImageError, match="not a folder"):
        load_goal_images(tmp_path / "absent")


def test_gif_holds_every_frame_upscaled(tmp_path):
    frames = np.stack([_photo(8, 8, seed=i) for i in range(3)])
    path = write_video(frames, tmp_path / "rollout.gif", fps=5, scale=4)
    with Image.open(path) as gif:
        assert gif.n_frames == 3 and gif.size == (32, 32)


def test_video_refuses_float_frames(tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        write_video(np.zeros((2, 8, 8, 3), np.float32), tmp_path / "x.gif")


@pytest.mark.parametrize("task", ["valve", "beads", "free_object"])
def test_goal_examples_satisfy_the_success_test(task, tmp_path):
    import jax

    import envs
    from envs import dclaw, goals

    env = envs.load(task, physics="c", image_size=None)
    states = goals.goal_states(env, jax.random.key(0), n=12)
    assert np.all(np.asarray(states.metrics["success"]))
    claw = np.asarray(states.physics.qpos[:, : dclaw.NUM_JOINTS])
    assert np.ptp(claw, axis=0).max() > 0.1, "the fingers should vary between examples"

    examples = goals.observation_batch(states, envs.load(task, physics="c", image_size=16, supersample=1))
    assert examples["pixels"].shape == (12, 16, 16, 3) and examples["pixels"].dtype == np.uint8
    path = goals.save_examples(tmp_path / "goals.npz", examples)
    loaded = goals.load_examples(path, task, image_size=16)
    for name, value in examples.items():
        np.testing.assert_array_equal(loaded[name], value)
    with pytest.raises(GoalImageError, match="pixels is uint8\\[12, 16, 16, 3\\], expected uint8\\[n, 32, 32, 3\\]"):
        goals.load_examples(path, task, image_size=32)


def test_random_state_images_cover_the_start_distribution():
    import jax

    from envs import goals

    batch = goals.make_random_state_images(
        "valve", jax.random.key(0), n=16, per_rollout=1, physics="c", image_size=16, supersample=1
    )
    assert batch["pixels"].shape == (16, 16, 16, 3)
    angle = np.arctan2(batch["state_obs"][:, -1], batch["state_obs"][:, -2])
    assert np.ptp(angle) > 2.0


def test_random_states_keep_distinct_decisions_of_each_rollout():
    import jax

    import envs
    from envs import dclaw, goals

    env = envs.load("valve", physics="c", image_size=None)
    n = goals.DECISIONS + 3
    states = goals.random_states(env, jax.random.key(0), n, per_rollout=goals.DECISIONS)
    claw = np.asarray(states.physics.qpos)[:, : dclaw.NUM_JOINTS]
    assert claw.shape[0] == n
    assert len(np.unique(claw.round(6), axis=0)) == n  # the fingers move between decisions
    with pytest.raises(ValueError, match="per_rollout must be in"):
        goals.random_states(env, jax.random.key(0), n, per_rollout=goals.DECISIONS + 1)


def test_corrupt_example_file_is_refused(tmp_path):
    from envs import goals

    path = tmp_path / "broken.npz"
    path.write_bytes(b"not a zip")
    with pytest.raises(GoalImageError, match="not a readable .npz"):
        goals.load_examples(path, "valve")


@pytest.mark.parametrize("task_name", ["valve", "beads", "free_object"])
def test_measures_are_measures_toward_the_goal_and_reset_goals_succeed(task_name):
    import jax
    import jax.numpy as jnp

    import envs

    task = envs.TASKS[task_name]
    assert task.reset_goals.ndim == 2 and task.reset_goals.shape[1] == task.object_state_size
    qpos = jax.vmap(task.object_qpos)(jnp.asarray(np.concatenate([task.eval_starts, task.reset_goals])))
    at_goal = jax.vmap(task.measures)(qpos)
    toward_goal = jax.vmap(task.measures_toward, in_axes=(0, None))(qpos, task.goal)
    assert at_goal.keys() == toward_goal.keys()
    for name in at_goal:
        np.testing.assert_array_equal(at_goal[name], toward_goal[name], err_msg=name)
    for reset_goal in task.reset_goals:
        at_reset = task.measures_toward(task.object_qpos(jnp.asarray(reset_goal)), reset_goal)
        assert bool(at_reset["success"]) and float(at_reset["eval_measure"]) < 1e-5
        assert not bool(task.measures(task.object_qpos(jnp.asarray(reset_goal)))["success"])


def test_valve_examples_toward_the_reset_goal():
    import jax

    from envs import goals, valve

    reset_goal = valve.TASK.reset_goals[0]
    np.testing.assert_allclose(reset_goal, [np.pi / 2])
    batch = goals.make_goal_examples(
        "valve", jax.random.key(0), 8, reset_goal, physics="c", image_size=16, supersample=1
    )
    assert batch["pixels"].shape == (8, 16, 16, 3)
    angle = np.arctan2(batch["state_obs"][:, -1], batch["state_obs"][:, -2])
    assert np.all(np.abs(angle - np.pi / 2) < 0.15)


def test_bead_examples_toward_the_middle():
    import jax

    import envs
    from envs import dclaw, goals

    env = envs.load("beads", physics="c", image_size=None)
    states = goals.goal_states(env, jax.random.key(0), 8, goal=env.task.reset_goals[0])
    offsets = np.asarray(states.physics.qpos[:, dclaw.NUM_JOINTS :])
    assert np.all(np.abs(offsets) < 0.015)
    with pytest.raises(ValueError, match="object state of shape \\(4,\\)"):
        goals.goal_states(env, jax.random.key(0), 8, goal=np.zeros(3))


def test_rollouts_in_calls_of_a_few_decisions_are_the_single_call_bitwise():
    import jax
    import jax.numpy as jnp

    import envs
    from envs import goals

    env = envs.load("valve", physics="c", image_size=None)
    key, starts, done = jax.random.key(0), jnp.zeros((2, 1)), []
    in_calls = goals._random_claw_rollouts(env)(key, starts, done.append)
    assert done == [2 * goals.DECISIONS_PER_CALL] * (goals.DECISIONS // goals.DECISIONS_PER_CALL)
    whole = goals._random_claw_rollouts(env, goals.DECISIONS)(key, starts)
    assert in_calls.physics.qpos.shape[:2] == (2, goals.DECISIONS)

    def arrays(states):  # all but the keys
        return jax.tree.leaves((states.physics, states.obs, states.metrics))

    for a, b in zip(arrays(in_calls), arrays(whole)):
        np.testing.assert_array_equal(a, b)
