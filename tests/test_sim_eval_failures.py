"""Failure analysis on constructed simulator states, another task's instruction, and the scripted expert's grasp of
the bowl in the drawer.

Physics only (no cameras): objects are put where a failure would leave them by writing their free joints,
and the class is read back through the episode's own tracker; only the held-bowl and drawer cases step the
simulator (the scripted expert, a few dozen steps).
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_eval.failures import PLACE_RADIUS_M, ObjectTrack, classify
from sim_eval.libero_env import EnvConfig, setup_libero
from sim_eval.perturbations import Condition

BOWL, OTHER, PLATE = "akita_black_bowl_1", "akita_black_bowl_2", "plate_1"  # libero_spatial task 0's goal


@pytest.fixture(scope="module")
def episode():
    setup_libero(render=False)
    from sim_eval.episode import LiberoEpisode

    ep = LiberoEpisode(EnvConfig("libero_spatial", 0, render=False))
    yield ep
    ep.close()


def _start(ep, trial: int = 0) -> dict:
    obs = ep.reset(trial, Condition(()))
    assert ep.tracker is not None and ep.tracker.goal_object == BOWL and ep.tracker.peers == [OTHER]
    return obs["privileged"]


def _put(ep, name: str, xyz) -> None:
    """Write the object's free joint (position; orientation and velocity kept / zeroed) and observe it."""
    inner = ep.env.env
    start, _ = inner.sim.model.get_joint_qpos_addr(inner.objects_dict[name].joints[-1])
    inner.sim.data.qpos[start : start + 3] = xyz
    vstart, _ = inner.sim.model.get_joint_qvel_addr(inner.objects_dict[name].joints[-1])
    inner.sim.data.qvel[vstart : vstart + 6] = 0.0
    inner.sim.forward()
    ep.tracker.update(ep._policy_obs(inner._get_observations(force_update=True))["privileged"])


def _settle(ep, steps: int = 25) -> None:
    """A few physics steps with the hand still and open (objects come to rest where they were put)."""
    for _ in range(steps):
        ep.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))


def test_classes_follow_their_order():
    still, lifted = ObjectTrack(np.zeros(3)), ObjectTrack(np.zeros(3), max_rise=0.1, max_shift=0.3)
    assert classify(lifted, 0.0, True, ["b"], "policy raised") == "error"
    assert classify(lifted, 0.0, True, ["b"], None) == "timed_out"
    assert classify(lifted, PLACE_RADIUS_M - 0.01, False, ["b"], None) == "placed_off_target"
    assert classify(lifted, PLACE_RADIUS_M + 0.01, False, ["b"], None) == "dropped"
    assert classify(still, 0.5, False, ["b"], None) == "moved_other"
    assert classify(still, 0.5, False, [], None) == "grasped_nothing"


def test_the_other_bowl_on_the_plate_is_the_language_class(episode):
    priv = _start(episode)
    plate = np.asarray(priv[f"{PLATE}_pos"])
    _put(episode, OTHER, plate + [0.0, 0.0, 0.03])
    _settle(episode)
    out = episode.outcome(success=False, error=None)
    assert out["failure"] == "moved_other"
    assert out["other_moved"] == [OTHER] and out["other_on_target"] == [OTHER]
    assert not out["object_lifted"] and not out["held_at_end"]
    # the same state is a success of the other bowl's instruction only: the scene's own goal is not met
    assert not episode.env.env._check_success()


def test_untouched_scene_is_grasped_nothing(episode):
    _start(episode)
    _settle(episode, 5)
    out = episode.outcome(success=False, error=None)
    assert out["failure"] == "grasped_nothing" and out["other_moved"] == []
    assert episode.outcome(success=True, error=None)["failure"] is None
    assert episode.outcome(success=False, error="policy output contains NaN or inf")["failure"] == "error"


@pytest.mark.parametrize(
    ("shift", "expected"), [((0.125, 0.0), "placed_off_target"), ((0.0, -0.25), "dropped")]
)
def test_a_lifted_bowl_resting_beside_or_far_from_the_plate(episode, shift, expected):
    priv = _start(episode)
    bowl, plate = np.asarray(priv[f"{BOWL}_pos"]), np.asarray(priv[f"{PLATE}_pos"])
    _put(episode, BOWL, bowl + [0.0, 0.0, 0.12])  # carried up ...
    _put(episode, BOWL, [plate[0] + shift[0], plate[1] + shift[1], bowl[2] + 0.005])  # ... and set down
    _settle(episode)
    out = episode.outcome(success=False, error=None)
    assert out["object_lifted"] and out["object_max_rise"] > 0.1
    assert out["failure"] == expected, out
    assert not episode.env.env._check_success()


def test_a_bowl_still_in_the_hand_at_the_step_limit_timed_out(episode):
    from sim_eval.policies import ScriptedPickPlace

    obs = episode.reset(0, Condition(()))
    expert = ScriptedPickPlace()
    while expert.PHASES[expert.phase] not in ("carry", "lower") and episode.steps < 120:
        obs, _ = episode.step(expert.predict_action_chunk(obs)[0])
    out = episode.outcome(success=False, error=None)
    assert out["held_at_end"] and out["failure"] == "timed_out"


def test_expert_reaches_into_the_drawer_across_it_and_lifts_the_bowl():
    """libero_spatial task 4: the bowl in the cabinet's open top drawer. The expert's rim axis is across the
    drawer (perpendicular to the drawer's slide joint, read from the simulator), the hand turns to it, descends
    to the rim without being blocked and lifts the bowl on its first attempt."""
    setup_libero(render=False)
    from sim_eval.episode import LiberoEpisode
    from sim_eval.policies import ScriptedPickPlace

    ep = LiberoEpisode(EnvConfig("libero_spatial", 4, render=False))
    try:
        obs = ep.reset(0, Condition(()))
        sim = ep.env.env.sim
        slide = sim.data.xaxis[sim.model.joint_name2id("wooden_cabinet_1_top_level")][:2]
        slide = slide / np.linalg.norm(slide)
        expert = ScriptedPickPlace()
        z0 = float(obs["privileged"][f"{BOWL}_pos"][2])
        while expert.PHASES[expert.phase] != "carry" and ep.steps < 110:
            obs, _ = ep.step(expert.predict_action_chunk(obs)[0])
            if expert.PHASES[expert.phase] == "close":
                grasp_eef = np.asarray(obs["privileged"]["robot0_eef_pos"])
        assert expert.turn and abs(float(expert.rim_axis @ slide)) < 0.1  # within 6 degrees
        assert abs(expert._yaw_error(obs["privileged"])) < 0.1  # the fingers close across the drawer
        assert expert.attempt == 0 and expert.PHASES[expert.phase] == "carry", (expert.phase, ep.steps)
        bowl = np.asarray(obs["privileged"][f"{BOWL}_pos"])
        assert grasp_eef[2] - z0 < 0.035  # down at the rim, not stopped on the walls (~0.074 above)
        assert bowl[2] - z0 > 0.1  # lifted out of the drawer
    finally:
        ep.close()


def test_another_tasks_instruction_keeps_the_scene_and_goal(episode):
    from common.exitcodes import BadInput
    from sim_eval.libero_env import task_info
    from sim_eval.run import instruction_sources

    assert instruction_sources([0, 1, 2], 1) == {0: 1, 1: 2, 2: 0}
    assert instruction_sources([0, 4], 1) == {0: 4, 4: 0} and instruction_sources([0, 4], 0) is None
    with pytest.raises(BadInput, match="gives every task its own instruction"):
        instruction_sources([3], 1)
    own = episode.reset(0, Condition(()))
    told = episode.reset(0, Condition(()), instruction_task=4)
    assert told["task"] == task_info("libero_spatial", 4).language != own["task"]
    assert told["privileged"]["goal_state"] == own["privileged"]["goal_state"] == [["on", BOWL, PLATE]]
    np.testing.assert_array_equal(told["privileged"][f"{BOWL}_pos"], own["privileged"][f"{BOWL}_pos"])


def test_expert_turns_away_from_footprints_in_the_way():
    """The rim axis from constructed privileged scenes: world y (grasp at -y) when the hand fits there, +y when
    a footprint is in the way at -y, world x (facing the hand) when both sides are blocked; the support the
    bowl stands on and objects lower than the hand's bottom are no obstacles."""
    from sim_eval.policies import ScriptedPickPlace

    bowl = np.array([0.1, 0.0, 0.9])

    def scene(**footprints):
        return {
            f"{BOWL}_pos": bowl,
            f"{PLATE}_pos": np.array([0.1, 0.3, 0.9]),
            "robot0_eef_pos": np.array([-0.2, 0.0, 1.2]),
            "goal_state": [["on", BOWL, PLATE]],
            "initial_state": [["on", BOWL, "stove_1_cook_region"]],
            "footprints": {BOWL: [0.05, -0.05, 0.9, 0.15, 0.05, 0.95], **footprints},
        }

    def axis(priv):
        expert = ScriptedPickPlace()
        expert._choose_rim_axis(priv)
        return expert.rim_axis.tolist(), expert.turn

    cabinet_at_minus_y = [0.0, -0.4, 0.9, 0.2, -0.13, 1.13]  # the hand at -y reaches y = -0.154
    box_at_plus_y = [0.05, 0.045, 0.9, 0.12, 0.1, 0.98]  # the hand at +y reaches y = +0.154, along x +0.037
    assert axis(scene()) == ([0.0, 1.0], False)  # offset = grasp_offset_y (< 0) * axis: the -y side first
    assert axis(scene(cabinet=cabinet_at_minus_y)) == ([0.0, -1.0], False)
    # both sides of y blocked: world x, the grasp point (offset -0.045 along the axis) on the hand's side (-x)
    assert axis(scene(cabinet=cabinet_at_minus_y, box=box_at_plus_y)) == ([1.0, 0.0], True)
    low = [0.0, -0.4, 0.9, 0.2, -0.13, 0.92]  # below the hand's bottom (0.9 + 0.005 + 0.024)
    assert axis(scene(cabinet=low)) == ([0.0, 1.0], False)
    assert axis(scene(stove_1=cabinet_at_minus_y)) == ([0.0, 1.0], False)  # the bowl's own support
