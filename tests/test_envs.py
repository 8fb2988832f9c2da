"""The embedded tabletop suite: contract, success rule, experts, projection, determinism, bad input."""

import numpy as np
import pytest

from veritas_core.envs import ACTION_DIM, STATE_DIM, Env, InvalidActionError, make_env, task_names
from veritas_core.envs.base import EpisodeOverError
from veritas_core.envs.expert_episodes import expert_success_job, run_expert_episode
from veritas_core.envs.tabletop.env import MAX_TRANSLATION, TabletopEnv
from veritas_core.envs.tabletop.layouts import LAYOUT_CLEARANCE, fixed_layout, random_layout
from veritas_core.envs.tabletop.scene import OBJECTS
from veritas_core.envs.tabletop.tasks import TASKS

TASK_NAMES = task_names()
OPEN_AND_STILL = np.array([0, 0, 0, 0, 0, 0, 1.0])


@pytest.fixture(scope="module")
def envs():
    built = {task: make_env(task) for task in TASK_NAMES}
    yield built
    for env in built.values():
        env.close()


def test_the_suite_has_simplerenvs_four_bridge_tasks():
    assert {t.instruction for t in TASKS.values()} == {
        "put the spoon on the towel",
        "put carrot on plate",
        "stack the green block on the yellow block",
        "put eggplant into yellow basket",
    }
    assert {t.name: t.max_steps for t in TASKS.values()} == {
        "spoon_on_towel": 60, "carrot_on_plate": 60, "stack_cube": 60, "eggplant_in_basket": 120,
    }  # fmt: skip
    assert all(t.n_fixed_layouts == 24 for t in TASKS.values())


@pytest.mark.parametrize("task", TASK_NAMES)
def test_contract_reset_render_step_without_nans(envs, task):
    env = envs[task]
    assert isinstance(env, Env)
    obs = env.reset(layout=0)
    assert obs.t == 0 and obs.state.shape == (STATE_DIM,)
    assert obs.rgb.shape == (128, 128, 3) and obs.rgb.dtype == np.uint8 and obs.rgb.std() > 10
    assert set(obs.object_poses) == set(OBJECTS)  # the other tasks' objects are on the table as distractors
    result = env.step(OPEN_AND_STILL)
    assert result.observation.t == 1 and not result.done
    assert np.all(np.isfinite(result.observation.state))
    assert result.info["success"] is False  # nothing placed yet
    assert result.info["first_success_step"] is None


@pytest.mark.parametrize("task", TASK_NAMES)
def test_success_is_false_at_reset_on_every_fixed_layout(task):
    env = TabletopEnv(task, render=False)
    for layout in range(TASKS[task].n_fixed_layouts):
        obs = env.reset(layout=layout)
        assert env.success.update(obs)["success"] is False, layout


@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_solves_its_task(task):
    env = TabletopEnv(task, render=False)
    for kwargs in ({"layout": 0}, {"layout": 13}, {"layout": 23}, {"seed": 5}):
        episode = run_expert_episode(env, **kwargs)
        assert episode.success, (kwargs, episode.failure_reason, episode.final_info)
        assert episode.length == TASKS[task].max_steps  # SimplerEnv runs to the limit and scores the final step
        assert episode.first_success_step is not None and episode.first_success_step < episode.length
        assert episode.final_info["consecutive_grasp"] and episode.final_info["moved_correct_obj"]


def test_placing_the_source_by_hand_counts_as_success():
    env = TabletopEnv("carrot_on_plate", render=False)
    env.reset(layout=3)
    d, m = env.data, env.model
    plate = d.xpos[m.body("plate").id].copy()
    adr = m.jnt_qposadr[m.joint("carrot_free").id]
    d.qpos[adr : adr + 3] = [plate[0], plate[1], plate[2] + 0.006 + OBJECTS["carrot"].rest_z + 0.002]
    d.qvel[:] = 0
    result = env.step(OPEN_AND_STILL)
    assert result.info["success"] is True and result.info["first_success_step"] == 1
    assert result.info["grasped"] is False


def test_carrot_touching_a_distractor_is_not_a_success():
    """The contact condition alone: same placement, with and without a cube pressed against the carrot."""
    import mujoco

    env = TabletopEnv("carrot_on_plate", render=False)
    env.reset(layout=3)
    d, m = env.data, env.model
    plate = d.xpos[m.body("plate").id].copy()
    carrot = m.jnt_qposadr[m.joint("carrot_free").id]
    cube = m.jnt_qposadr[m.joint("green_cube_free").id]
    d.qpos[carrot : carrot + 7] = [plate[0], plate[1], plate[2] + 0.006 + 0.0129, 1, 0, 0, 0]
    d.qvel[:] = 0
    mujoco.mj_forward(m, d)
    assert env.success.update(env.observe())["success"] is True
    # the green cube on the plate, its side 0.5 mm into the carrot's
    d.qpos[cube : cube + 7] = [plate[0], plate[1] + 0.013 + 0.015 - 0.0005, plate[2] + 0.006 + 0.0149, 1, 0, 0, 0]
    mujoco.mj_forward(m, d)
    metrics = env.success.update(env.observe())
    assert metrics["source_target_xy"] < 0.01
    assert metrics["success"] is False


def test_layouts_are_fixed_distinct_separated_and_seeded():
    for task in TASK_NAMES:
        layouts = [fixed_layout(task, i) for i in range(24)]
        assert fixed_layout(task, 7) == layouts[7]
        sources = {tuple(np.round(lay.poses[TASKS[task].source], 4)) for lay in layouts}
        assert len(sources) == 24
        for lay in [*layouts, random_layout(task, 0), random_layout(task, 99)]:
            names = list(lay.poses)
            for i, a in enumerate(names):
                for b in names[i + 1 :]:
                    gap = np.hypot(*(np.array(lay.poses[a][:2]) - lay.poses[b][:2]))
                    assert gap >= OBJECTS[a].footprint + OBJECTS[b].footprint + LAYOUT_CLEARANCE - 1e-9
        assert random_layout(task, 3) == random_layout(task, 3)
        assert random_layout(task, 3) != random_layout(task, 4)
    with pytest.raises(ValueError, match=r"fixed layouts 0\.\.23"):
        fixed_layout("stack_cube", 24)


@pytest.mark.parametrize("size", [128, 256])
def test_projection_agrees_with_the_renderer_to_a_fraction_of_a_pixel(size):
    from veritas_core.envs.calibration import calibration_report

    report = calibration_report(image_size=size)
    assert report["points"] == 27
    assert report["max_px"] < 1.0 and report["mean_px"] < 0.5, report


def test_camera_round_trips_and_exposes_calibration():
    from veritas_core.envs.camera import PinholeCamera

    camera = TabletopEnv("stack_cube", render=False).camera
    again = PinholeCamera.from_dict(camera.to_dict())
    points = np.random.default_rng(0).uniform([0.2, -0.3, 0], [0.6, 0.3, 0.2], (5, 4, 3))
    uv, depth = camera.project(points)
    assert uv.shape == (5, 4, 2) and depth.shape == (5, 4)
    np.testing.assert_allclose(again.project(points)[0], uv)
    # K [R|t] in OpenCV convention gives the same pixels as project()
    homogeneous = np.concatenate([points, np.ones((5, 4, 1))], axis=-1) @ camera.world_to_camera.T
    pixels = homogeneous[..., :3] @ camera.intrinsics.T
    np.testing.assert_allclose(pixels[..., :2] / pixels[..., 2:], uv, atol=1e-9)


def test_same_seed_and_actions_give_the_same_states_and_images():
    actions = np.random.default_rng(1).uniform(-0.03, 0.03, (15, ACTION_DIM))
    actions[:, 6] = np.linspace(1, 0, 15)
    runs = []
    for _ in range(2):
        env = TabletopEnv("carrot_on_plate")
        obs = env.reset(seed=11)
        states, frames = [obs.state], [obs.rgb]
        for action in actions:
            obs = env.step(action).observation
            states.append(obs.state)
            frames.append(obs.rgb)
        runs.append((np.stack(states), np.stack(frames)))
        env.close()
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 0, 0, 0, 1], [0, 0, np.inf, 0, 0, 0, 1], [0, 0, 0], "fast"])
def test_bad_actions_raise_before_any_physics(bad):
    env = TabletopEnv("stack_cube", render=False)
    env.reset(layout=0)
    before_time, before_qpos = env.data.time, env.data.qpos.copy()
    with pytest.raises(InvalidActionError):
        env.step(bad)
    assert env.data.time == before_time
    np.testing.assert_array_equal(env.data.qpos, before_qpos)


def test_out_of_range_deltas_are_clipped_and_flagged():
    env = TabletopEnv("stack_cube", render=False)
    obs = env.reset(layout=0)
    result = env.step([0.5, 0, 0, 0, 0, 0, 1.7])
    assert result.info["clipped"] and result.info["clipped_dims"] == ["dx", "gripper"]
    moved = result.observation.ee_pos[0] - obs.ee_pos[0]
    assert 0.5 * MAX_TRANSLATION < moved < MAX_TRANSLATION + 0.003
    assert env.step(OPEN_AND_STILL).info["clipped"] is False


def test_physics_blow_up_and_lost_objects_end_the_episode_with_a_reason():
    env = TabletopEnv("stack_cube", render=False)
    env.reset(layout=0)
    dof = env.model.jnt_dofadr[env.model.joint("eggplant_free").id]
    env.data.qvel[dof] = 1e4
    result = env.step(OPEN_AND_STILL)
    assert result.terminated and not result.info["success"]
    assert result.info["failure_reason"].startswith(("physics unstable", "eggplant left the table"))
    with pytest.raises(EpisodeOverError):
        env.step(OPEN_AND_STILL)

    env.reset(layout=0)
    adr = env.model.jnt_qposadr[env.model.joint("carrot_free").id]
    env.data.qpos[adr : adr + 3] = [2.0, 2.0, -0.5]
    result = env.step(OPEN_AND_STILL)
    assert result.terminated and result.info["failure_reason"] == "carrot left the table"


def test_reset_needs_exactly_one_of_layout_or_seed():
    env = TabletopEnv("stack_cube", render=False)
    with pytest.raises(ValueError, match="exactly one"):
        env.reset()
    with pytest.raises(ValueError, match="exactly one"):
        env.reset(layout=0, seed=0)
    with pytest.raises(ValueError, match="unknown task"):
        TabletopEnv("fold_laundry")


def test_optional_depth_and_image_size():
    env = TabletopEnv("spoon_on_towel", image_size=64, depth=True)
    obs = env.reset(layout=0)
    assert obs.rgb.shape == (64, 64, 3)
    assert obs.depth.shape == (64, 64) and obs.depth.dtype == np.float32
    assert 0.3 < float(np.median(obs.depth)) < 2.0  # metres to the table


def test_expert_noise_knob_changes_the_demonstration():
    env = TabletopEnv("carrot_on_plate", render=False)
    clean = run_expert_episode(env, layout=2)
    noisy = run_expert_episode(env, layout=2, noise=1.0, expert_seed=4)
    noisy_again = run_expert_episode(env, layout=2, noise=1.0, expert_seed=4)
    assert not np.allclose(clean.actions[:10], noisy.actions[:10])
    np.testing.assert_array_equal(noisy.actions, noisy_again.actions)


def test_spawned_workers_reproduce_in_process_results():
    from veritas_core.envs.workers import map_in_workers

    jobs = [("stack_cube", [1], [], 0.0), ("spoon_on_towel", [], [2], 0.5)]
    assert map_in_workers(expert_success_job, jobs, workers=2) == map_in_workers(expert_success_job, jobs, workers=0)


def test_contact_sheet_is_a_real_png(tmp_path):
    import cv2

    from veritas_core.envs.contact_sheet import contact_sheet

    result = contact_sheet("stack_cube", tmp_path / "sheet.png", tiles=6, columns=3)
    image = cv2.imread(str(tmp_path / "sheet.png"))
    assert result["success"] and image.shape == (28 + 2 * 256, 3 * 256, 3)
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically, no leftovers


@pytest.mark.slow
def test_experts_reach_98_percent_on_fixed_and_100_random_layouts():
    from veritas_core.envs.expert_episodes import expert_success_report

    report = expert_success_report(seeds=100, noise=0.0, workers=2)
    for task, entry in report["tasks"].items():
        assert entry["fixed"]["rate"] >= 0.98, (task, entry["fixed_failures"])
        assert entry["random"]["rate"] >= 0.98, (task, entry["random_failures"])


def test_envs_in_threads_of_one_process_render_at_once():
    """Rollouts of several tasks run in threads of one process (Prefect's thread runner): their renders take
    turns (a process-wide GL lock); concurrent EGL rendering from threads once crashed a CI run."""
    import threading

    from veritas_core.envs.tabletop.env import TabletopEnv

    frames, start = {}, threading.Barrier(4)

    def run(k: int) -> None:
        env = TabletopEnv(("stack_cube", "carrot_on_plate")[k % 2], image_size=64)
        env.reset(layout=k)
        start.wait()
        frames[k] = [env.render() for _ in range(15)]
        env.close()

    threads = [threading.Thread(target=run, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(frames) == [0, 1, 2, 3]
    for shots in frames.values():  # the same scene rendered 15 times: the same picture each time
        assert all(np.array_equal(shots[0], shot) for shot in shots) and shots[0].std() > 0
