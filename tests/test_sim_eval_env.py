"""LIBERO env construction, the eval protocol (settle steps, 180° rotation, max steps) and perturbations.

Rendering costs ~0.3 s per step on this CPU, so images are 32 px and episodes only a few steps long.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from sim_eval.libero_env import (
    AGENTVIEW,
    IMAGE_KEYS,
    MAX_STEPS,
    SETTLE_ACTION,
    SUITES,
    EnvConfig,
    load_init_states,
    make_env,
    policy_image,
    read_init_states,
    setup_libero,
    task_info,
)

RES = 32
AGENT_KEY = IMAGE_KEYS[AGENTVIEW]
WRIST_KEY = IMAGE_KEYS["robot0_eye_in_hand"]


@pytest.fixture(scope="module")
def libero_settings():
    return setup_libero()


@pytest.fixture(scope="module")
def base(episode):
    return _reset(episode)


@pytest.fixture(scope="module")
def episode(libero_settings):
    from sim_eval.episode import LiberoEpisode

    ep = LiberoEpisode(
        EnvConfig("libero_spatial", 0, resolution=RES, settle_steps=0, max_steps=3), record=True
    )
    yield ep
    ep.close()


def _reset(ep, text="none", trial=0, paraphrases=None):
    from sim_eval.perturbations import parse_condition

    obs = ep.reset(trial, parse_condition(text, paraphrases))
    inner = ep.env.env
    model = inner.sim.model._model
    return {
        "obs": obs,
        "qpos": inner.sim.data.qpos.copy(),
        "cam_pos": model.cam_pos.copy(),
        "cam_quat": model.cam_quat.copy(),
        "light_diffuse": model.light_diffuse.copy(),
        "light_dir": model.light_dir.copy(),
        "mat_rgba": model.mat_rgba.copy(),
        "applied": dict(ep.perturber.applied),
    }


def _diff(a, b):
    return float(np.abs(a.astype(np.float32) - b.astype(np.float32)).mean())


def test_config_written_offline(libero_settings):
    import libero.libero as libero_pkg
    import yaml

    with open(libero_settings["config_file"]) as f:
        config = yaml.safe_load(f)
    assert os.environ["LIBERO_CONFIG_PATH"] == os.path.dirname(libero_settings["config_file"])
    assert libero_pkg._assets_path_cache == config["assets"]
    assert os.path.isdir(os.path.join(config["assets"], "scenes"))
    assert os.environ["MUJOCO_GL"] in ("egl", "osmesa")


def test_init_state_files_load_without_unpickling_code(libero_settings, tmp_path):
    """Every init-state file the libero package installs reads with weights_only=True (and only numpy's
    array globals allowed) to the array torch's unrestricted unpickler gives; a planted pickle is refused."""
    import torch
    from libero.libero import get_libero_path

    files = sorted(Path(get_libero_path("init_states")).rglob("*.pruned_init"))
    assert len(files) == 130  # 90 + 4 x 10 tasks
    for path in files:
        reference = torch.load(path, weights_only=False)  # a file of the installed package: trusted here
        states = read_init_states(path)
        assert states.dtype == np.float64 and states.shape == reference.shape
        np.testing.assert_array_equal(states, reference)

    marker = tmp_path / "marker"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    crafted = tmp_path / "crafted.pruned_init"
    torch.save(Payload(), crafted)
    with pytest.raises(ValueError, match=r"crafted\.pruned_init.*posix\.system"):
        read_init_states(crafted)
    assert not marker.exists()


@pytest.mark.parametrize("suite", SUITES)
def test_env_builds_for_one_task_per_suite(libero_settings, suite):
    info = task_info(suite, 0)
    init = load_init_states(suite, 0)
    env = make_env(EnvConfig(suite, 0, render=False))
    try:
        env.reset()
        obs = env.set_init_state(init[0])
        np.testing.assert_allclose(env.get_sim_state()[1:], init[0][1:], atol=1e-9)
        obs, _, done, _ = env.step(np.asarray(SETTLE_ACTION))
        assert "robot0_eef_pos" in obs and not done
        assert init.ndim == 2 and init.shape[0] == 50
        assert env.language_instruction and info.language
    finally:
        env.close()
    with pytest.raises(ValueError, match="has tasks 0.."):
        task_info(suite, 999)


def test_protocol_constants():
    assert MAX_STEPS == {
        "libero_spatial": 220,
        "libero_object": 280,
        "libero_goal": 300,
        "libero_10": 520,
        "libero_90": 400,
    }
    assert EnvConfig("libero_10", 0).steps == 520 and EnvConfig("libero_10", 0, max_steps=7).steps == 7
    with pytest.raises(ValueError, match="unknown suite"):
        EnvConfig("libero_100", 0)


def test_settle_rotation_and_max_steps(libero_settings):
    import mujoco

    from sim_eval.episode import LiberoEpisode
    from sim_eval.perturbations import Condition

    ep = LiberoEpisode(EnvConfig("libero_spatial", 0, resolution=RES, max_steps=3), record=True)
    try:
        obs = ep.reset(0, Condition())
        # 10 settle steps with the settle action, before any policy step, from the official init state
        assert len(ep.trace.actions) == 10 and ep.steps == 0
        np.testing.assert_array_equal(np.stack(ep.trace.actions), np.tile(SETTLE_ACTION, (10, 1)))
        np.testing.assert_allclose(ep.trace.states[0][1:], ep.init_states[0][1:], atol=1e-9)
        raw = ep.last_raw
        np.testing.assert_array_equal(obs[AGENT_KEY], raw["agentview_image"][::-1, ::-1])
        np.testing.assert_array_equal(obs[WRIST_KEY], raw["robot0_eye_in_hand_image"][::-1, ::-1])
        # an independent upright render (mujoco.Renderer, row 0 = top) equals the policy image mirrored back
        model, data = ep.env.env.sim.model._model, ep.env.env.sim.data._data
        renderer = mujoco.Renderer(model, RES, RES)
        renderer.update_scene(data, camera="agentview")
        upright = renderer.render()
        renderer.close()
        img = obs[AGENT_KEY]
        # of the four flips of the policy image, undoing the left-right mirror of the 180° rotation matches best
        flips = {"as is": img, "vertical": img[::-1], "mirror": img[:, ::-1], "both": img[::-1, ::-1]}
        dists = {name: _diff(f, upright) for name, f in flips.items()}
        assert min(dists, key=dists.get) == "mirror", dists
        steps = 0
        while not ep.out_of_steps:
            ep.step(np.asarray(SETTLE_ACTION))
            steps += 1
        assert steps == 3 == ep.steps
        with pytest.raises(ValueError, match="shape"):
            ep.step(np.zeros(6))
    finally:
        ep.close()
    assert policy_image(np.arange(12).reshape(2, 2, 3))[0, 0].tolist() == [9, 10, 11]


def test_camera_moves_agentview_only(episode, base):
    cam = _reset(episode, "camera=2")
    agent = [episode.env.env.sim.model._model.camera(i).name for i in range(len(base["cam_pos"]))].index(
        "agentview"
    )
    moved = np.abs(cam["cam_pos"] - base["cam_pos"]).max(axis=1)
    assert moved[agent] > 0.02 and np.delete(moved, agent).max() == 0.0
    # llvmpipe renders are not bit-exact between resets: the camera move must change the agentview well
    # beyond the difference between two unperturbed resets of the same state
    np.testing.assert_array_equal(cam["qpos"], base["qpos"])
    # severity scales the move: distance between camera positions grows with severity
    cam4 = _reset(episode, "camera=4")
    assert np.linalg.norm(cam4["cam_pos"][agent] - base["cam_pos"][agent]) > moved[agent]
    again = _reset(episode)
    noise = _diff(again["obs"][AGENT_KEY], base["obs"][AGENT_KEY])
    assert _diff(cam4["obs"][AGENT_KEY], base["obs"][AGENT_KEY]) > max(1.0, 3 * noise)
    assert _diff(cam4["obs"][AGENT_KEY], base["obs"][AGENT_KEY]) > _diff(
        cam["obs"][AGENT_KEY], base["obs"][AGENT_KEY]
    )


def test_light_changes_light_values_and_pixel_stats(episode, base):
    lit = _reset(episode, "light=3")
    scale = lit["applied"]["light_scale"]
    np.testing.assert_allclose(lit["light_diffuse"], np.clip(base["light_diffuse"] * scale, 0, 1), atol=1e-6)
    assert np.abs(lit["light_dir"] - base["light_dir"]).max() > 0.05
    assert abs(float(lit["obs"][AGENT_KEY].mean()) - float(base["obs"][AGENT_KEY].mean())) > 2.0
    np.testing.assert_array_equal(lit["qpos"], base["qpos"])
    np.testing.assert_array_equal(lit["cam_pos"], base["cam_pos"])


def test_background_changes_materials_only(episode, base):
    import mujoco

    bg = _reset(episode, "background=3")
    model = episode.env.env.sim.model._model
    changed = np.abs(bg["mat_rgba"] - base["mat_rgba"]).max(axis=1) > 1e-6
    names = {model.mat(i).name for i in np.flatnonzero(changed)}
    assert names and names <= {"floorplane", "walls_mat", "table_mat", "table_legs"}
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "table_mat") in np.flatnonzero(changed)
    assert _diff(bg["obs"][AGENT_KEY], base["obs"][AGENT_KEY]) > 2.0
    np.testing.assert_array_equal(bg["qpos"], base["qpos"])


def test_robot_and_layout_perturb_state(episode, base):
    rob, lay = _reset(episode, "robot=2"), _reset(episode, "layout=2")
    arm = episode.env.env.robots[0]._ref_joint_pos_indexes
    np.testing.assert_allclose(
        rob["qpos"][arm] - base["qpos"][arm], rob["applied"]["joint_offsets"], atol=1e-4
    )
    assert np.abs(np.asarray(rob["applied"]["joint_offsets"])).max() > 0.01
    others = np.setdiff1d(np.arange(len(base["qpos"])), arm)
    np.testing.assert_allclose(rob["qpos"][others], base["qpos"][others], atol=1e-9)
    np.testing.assert_array_equal(lay["qpos"][arm], base["qpos"][arm])
    sim = episode.env.env.sim
    for name, delta in lay["applied"]["layout_offsets"].items():
        start, _ = sim.model.get_joint_qpos_addr(episode.env.env.objects_dict[name].joints[-1])
        np.testing.assert_allclose(
            lay["qpos"][start : start + 2] - base["qpos"][start : start + 2], delta, atol=1e-4
        )
        assert np.linalg.norm(delta) == pytest.approx(0.03, abs=1e-3)  # LAYOUT_M * severity
    assert len(lay["applied"]["layout_offsets"]) >= 2


def test_distractors_crowd_the_goal_object(episode, base):
    dis = _reset(episode, "distractor=2")
    applied = dis["applied"]
    inner = episode.env.env
    goal_objects = {arg for pred in inner.parsed_problem["goal_state"] for arg in pred[1:]}
    assert applied["distractor_target"] in goal_objects and len(applied["distractors"]) == 2
    start, _ = inner.sim.model.get_joint_qpos_addr(
        inner.objects_dict[applied["distractor_target"]].joints[-1]
    )
    centre = dis["qpos"][start : start + 2]
    for name, xy in applied["distractors"].items():
        assert name not in goal_objects
        addr, _ = inner.sim.model.get_joint_qpos_addr(inner.objects_dict[name].joints[-1])
        np.testing.assert_allclose(dis["qpos"][addr : addr + 2], xy, atol=1e-4)
        assert np.linalg.norm(np.asarray(xy) - centre) == pytest.approx(
            0.13, abs=1e-3
        )  # ring radius at severity 2
        before = base["qpos"][addr : addr + 2]
        assert np.linalg.norm(np.asarray(xy) - before) > 0.01  # it really moved
    np.testing.assert_array_equal(dis["qpos"][start : start + 2], base["qpos"][start : start + 2])


def test_image_noise_is_severity_monotone(episode, base):
    import cv2

    from sim_eval.perturbations import FOG_COLOUR, GAUSSIAN_SIGMA, blur, fog, gaussian_noise

    img = base["obs"][AGENT_KEY]
    img = cv2.resize(img, (128, 128), interpolation=cv2.INTER_NEAREST)  # some texture to blur
    rng = np.random.default_rng(0)
    stds = [float((gaussian_noise(img, s, rng).astype(np.float32) - img).std()) for s in (1, 2, 4)]
    assert stds[0] < stds[1] < stds[2]
    assert stds[0] == pytest.approx(GAUSSIAN_SIGMA, rel=0.35)  # clipping at 0/255 shrinks it a little
    sharp = [float(cv2.Laplacian(blur(img, s), cv2.CV_32F).var()) for s in (0, 1, 2, 4)]
    assert sharp[0] > sharp[1] > sharp[2] > sharp[3]
    haze = [
        _diff(fog(img, s), np.broadcast_to(np.asarray(FOG_COLOUR, np.float32), img.shape))
        for s in (0, 1, 2, 4)
    ]
    assert haze[0] > haze[1] > haze[2] > haze[3]
    np.testing.assert_array_equal(fog(img, 0), img)
    # through the episode: the policy image is noisy, the stored raw render is not
    img_base = base["obs"][AGENT_KEY]
    noisy = _reset(episode, "gaussian=2")["obs"][AGENT_KEY]
    assert 5.0 < float((noisy.astype(np.float32) - img_base).std()) < 20.0


def test_language_changes_instruction(episode, tmp_path):
    from sim_eval.perturbations import EpisodePerturber, parse_condition

    original = episode.info.language

    def para(text, trial=0, file=None):
        return EpisodePerturber(parse_condition(text, file), 7, 0, trial).apply_language(original)

    assert para("language=1") != original and para("language=1") == para("language=1")  # reproducible
    assert all(para("language=3", trial=t) != original for t in range(5))
    assert para("none") == original
    user = tmp_path / "para.json"
    user.write_text(json.dumps({original: ["move the bowl onto the plate"]}))
    assert para("language=1", file=str(user)) == "move the bowl onto the plate"
    # wired into the episode: the policy observation carries the paraphrase, the raw task name is kept
    obs = _reset(episode, "language=2")["obs"]
    assert obs["task"] == para("language=2") != original
    assert episode.info.language == original


def test_trial_scene_does_not_depend_on_earlier_trials(libero_settings):
    """Fixture placements (drawn by LIBERO's reset, absent from init-state files) are a function of the trial,
    not of the trials a worker ran before: a worker that ran trial 0 first sees trial 3 like a fresh one."""
    from sim_eval.episode import LiberoEpisode
    from sim_eval.perturbations import Condition

    cfg = EnvConfig("libero_spatial", 0, render=False, settle_steps=0, max_steps=1)
    busy, fresh = LiberoEpisode(cfg), LiberoEpisode(cfg)
    try:
        busy.reset(0, Condition(()))
        busy.step(np.zeros(7))
        busy.reset(3, Condition(()))
        fresh.reset(3, Condition(()))
        for a, b in (
            (busy.env.env.sim.model.body_pos, fresh.env.env.sim.model.body_pos),
            (busy.env.get_sim_state(), fresh.env.get_sim_state()),
        ):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        other = LiberoEpisode(cfg)
        try:
            other.reset(4, Condition(()))  # another trial: the fixtures move
            assert not np.array_equal(
                np.asarray(other.env.env.sim.model.body_pos), np.asarray(fresh.env.env.sim.model.body_pos)
            )
        finally:
            other.close()
    finally:
        busy.close()
        fresh.close()


def test_fast_render_quality_is_applied_after_every_reset(libero_settings):
    from sim_eval.episode import LiberoEpisode
    from sim_eval.libero_env import FAST_RENDER
    from sim_eval.perturbations import Condition

    frames = {}
    for quality in ("standard", "fast"):
        ep = LiberoEpisode(
            EnvConfig(
                "libero_spatial", 0, resolution=RES, settle_steps=0, max_steps=1, render_quality=quality
            )
        )
        try:
            for trial in (0, 1):  # LIBERO's hard reset builds a new render context each time
                obs = ep.reset(trial, Condition(()))
                vis = ep.env.env.sim.model.vis.quality
                if quality == "fast":
                    assert (vis.offsamples, vis.shadowsize) == (
                        FAST_RENDER["offsamples"],
                        FAST_RENDER["shadowsize"],
                    )
                else:
                    assert vis.shadowsize == 4096  # LIBERO's own setting, untouched
            frames[quality] = obs[AGENT_KEY].astype(np.int16)
        finally:
            ep.close()
    diff = np.abs(frames["fast"] - frames["standard"])
    assert 0 < diff.mean() < 10  # the same scene, rendered with cheaper settings
