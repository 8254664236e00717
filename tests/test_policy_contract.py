"""The policy contract end to end: the training dataset's layout (views, orientation, resolution, state names)
travels train -> checkpoint meta -> export config.json["dataset"] -> sim_eval's observation of the policy.

A tiny LIBERO fixture is ingested with `pipeline ingest libero`, the `debug` recipe trains 2 steps on it, the
export is run through `sim_eval/run.py --policy checkpoint:` for one 3-step libero_spatial episode, and the
observation adapter is checked on a real LIBERO env observation against robosuite's own transforms and the
robosuite-replay source's state vector.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from _training import train_tiny

SIZE = 32  # fixture image size (training resolution)


def _ingest(root, name, *options):
    from libero_fixtures import write_libero_file

    from pipeline.cli import main

    src = root / "src"
    if not src.exists():
        write_libero_file(src / "a_demo.hdf5", num_demos=2, lengths=[6, 7], size=SIZE)
    out = root / name
    assert main(["ingest", "libero", str(src), "--out", str(out), "--no-progress", *options]) == 0
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from train.export import export_policy

    root = tmp_path_factory.mktemp("contract")
    ds = _ingest(root, "ds")
    train_tiny(ds, root / "run")
    policy = export_policy(root / "run" / "checkpoints", root / "policy")
    return {"root": root, "ds": ds, "policy": policy}


def test_checkpoint_and_export_carry_the_dataset_spec(trained, tmp_path):
    from sim_eval.obs_adapter import PROTOCOL_OBSERVATION, load_obs_adapter
    from sim_eval.policies import make_policy_factory
    from train.checkpoint import read_meta
    from train.export import resolve_checkpoint

    spec = json.loads((trained["ds"] / "dataset.json").read_text())["spec"]
    assert [v["name"] for v in spec["views"]] == ["agentview", "eye_in_hand"]
    assert spec["notes"]["orientation"] == "upright" and len(spec["state_names"]) == 15
    meta = read_meta(resolve_checkpoint(trained["root"] / "run" / "checkpoints"))
    assert meta["dataset"] == spec
    config = json.loads((trained["policy"] / "config.json").read_text())
    assert config["dataset"] == spec and config["step"] == 2 and config["recipe"] == "debug"

    adapter = load_obs_adapter(trained["policy"])
    assert adapter is not None and adapter.describe()["state"] == spec["state_names"]
    assert make_policy_factory(f"checkpoint:{trained['policy']}").observation["layout"] == "dataset"
    old = tmp_path / "old_export"  # an export from before the spec was recorded: the protocol observation
    shutil.copytree(trained["policy"], old)
    (old / "config.json").write_text(json.dumps({k: v for k, v in config.items() if k != "dataset"}))
    assert load_obs_adapter(old) is None
    assert make_policy_factory(f"checkpoint:{old}").observation == PROTOCOL_OBSERVATION
    assert make_policy_factory("noop").observation == PROTOCOL_OBSERVATION


def test_mixture_of_orientations_is_refused(trained):
    from model.configs import tiny_config
    from train.data import DataError, build_data
    from train.recipes import DataConfig

    flipped = _ingest(trained["root"], "ds_rot", "--orientation", "rotate180")
    model_cfg = tiny_config()
    model_cfg.state_dim = 15
    with pytest.raises(DataError, match="rotate180"):
        build_data(DataConfig(roots=(str(trained["ds"]), str(flipped))), model_cfg, 0, 1)


@pytest.fixture(scope="module")
def env_obs():
    """A real libero_spatial observation (32 px) refreshed at the current sim state, plus the env."""
    from sim_eval.libero_env import setup_libero

    setup_libero()
    from sim_eval.episode import LiberoEpisode
    from sim_eval.libero_env import EnvConfig, to_policy_obs
    from sim_eval.perturbations import parse_condition

    ep = LiberoEpisode(EnvConfig("libero_spatial", 0, resolution=32, settle_steps=2, max_steps=3))
    ep.reset(0, parse_condition("none"))
    raw = ep.env.env._get_observations(force_update=True)
    yield ep, raw, to_policy_obs(raw, ep.instruction, ep.goal)
    ep.close()


def _spec(orientation, views, state_names):
    return {
        "views": [{"name": n, "role": r, "height": h, "width": w} for n, r, h, w in views],
        "state_names": list(state_names),
        "notes": {"orientation": orientation} if orientation else {},
    }


def test_adapter_builds_the_training_layout_from_a_real_observation(env_obs, trained):
    import cv2
    import robosuite.utils.transform_utils as T

    from sim_eval.obs_adapter import ObsAdapter, ObservationError

    _, raw, protocol = env_obs
    libero_spec = json.loads((trained["ds"] / "dataset.json").read_text())["spec"]
    obs = ObsAdapter(libero_spec, "test").from_protocol(protocol)
    assert sorted(obs) == [
        "observation.images.agentview",
        "observation.images.eye_in_hand",
        "observation.state",
        "task",
    ]
    # upright = raw[::-1] (LIBERO ingest's default), exactly, from the harness's rotated images
    assert np.array_equal(obs["observation.images.agentview"], raw["agentview_image"][::-1])
    assert np.array_equal(obs["observation.images.eye_in_hand"], raw["robot0_eye_in_hand_image"][::-1])
    expected = np.concatenate(
        [
            raw["robot0_eef_pos"],
            T.quat2axisangle(raw["robot0_eef_quat"]),
            raw["robot0_gripper_qpos"],
            raw["robot0_joint_pos"],
        ]
    ).astype(np.float32)
    assert obs["observation.state"].dtype == np.float32 and obs["observation.state"].shape == (15,)
    np.testing.assert_allclose(obs["observation.state"], expected, rtol=0, atol=1e-6)
    assert obs["task"] == protocol["task"] and "privileged" not in obs

    rot = ObsAdapter(
        _spec(
            "rotate180",
            [("front", "third_person", 24, 20), ("hand", "wrist", 32, 32)],
            ["gripper_finger_right", "ee_z"],
        ),
        "test",
    )
    out = rot.from_protocol(protocol)
    assert out["observation.images.front"].shape == (24, 20, 3)  # resized to the training resolution
    ref = cv2.resize(
        np.ascontiguousarray(raw["agentview_image"][::-1, ::-1]), (20, 24), interpolation=cv2.INTER_AREA
    )
    assert np.array_equal(out["observation.images.front"], ref)
    assert np.array_equal(out["observation.images.hand"], raw["robot0_eye_in_hand_image"][::-1, ::-1])
    np.testing.assert_allclose(
        out["observation.state"], [raw["robot0_gripper_qpos"][1], raw["robot0_eef_pos"][2]], atol=1e-6
    )
    assert np.array_equal(
        rot.from_raw(raw, protocol["task"])["observation.images.hand"], out["observation.images.hand"]
    )

    with pytest.raises(ObservationError, match="'robot_states_3'"):
        ObsAdapter(_spec(None, [("a", "wrist", 8, 8)], ["ee_x", "robot_states_3"]), "test")
    with pytest.raises(ObservationError, match="orientation='sideways'"):
        ObsAdapter(_spec("sideways", [("a", "wrist", 8, 8)], []), "test")
    no_cam = {k: v for k, v in protocol.items() if not k.startswith("observation.images.")}
    with pytest.raises(ObservationError, match="agentview render"):
        ObsAdapter(libero_spec, "test").from_protocol(no_cam)


def test_adapter_matches_the_robosuite_replay_state_vector(env_obs):
    from pipeline.sources.robosuite import replay as rr
    from sim_eval.obs_adapter import ObsAdapter

    ep, raw, protocol = env_obs
    inner = ep.env.env
    names = rr.state_names(inner)  # what `pipeline ingest robosuite` names its state
    adapter = ObsAdapter(_spec(None, [("agentview", "third_person", 32, 32)], names), "test")
    assert adapter.orientation == "upright"  # robosuite-replay datasets record no orientation: upright
    np.testing.assert_allclose(adapter.state_vector(raw), rr.state_vector(inner), rtol=0, atol=1e-6)
    assert np.array_equal(
        adapter.from_protocol(protocol)["observation.images.agentview"],
        rr.render_upright(inner, "agentview", 32, 32),
    )


def test_sim_eval_runs_the_exported_checkpoint_in_its_training_layout(trained, tmp_path, monkeypatch, capsys):
    from model.gwm_vla import GWMVLA
    from sim_eval.run import main

    seen = []
    original = GWMVLA.predict_action_chunk

    def recording(self, observation):
        seen.append(
            {k: (np.asarray(v).shape, np.asarray(v).dtype) for k, v in observation.items() if k != "task"}
        )
        return original(self, observation)

    monkeypatch.setattr(GWMVLA, "predict_action_chunk", recording)
    policy = f"checkpoint:{trained['policy']}"
    argv = [
        "--policy",
        policy,
        "--suite",
        "libero_spatial",
        "--tasks",
        "0",
        "--trials",
        "1",
        "--workers",
        "1",
        "--max-steps",
        "3",
        "--settle-steps",
        "1",
        "--resolution",
        "64",
        "--replan-steps",
        "2",
    ]
    summary = main([*argv, "--out", str(tmp_path / "out")])
    (rec,) = [json.loads(x) for x in (tmp_path / "out" / "results.jsonl").read_text().splitlines()]
    assert (
        rec["error"] is None and rec["steps"] == 3 and rec["policy_queries"] == 2 and summary["episodes"] == 1
    )
    assert len(seen) == 2
    for obs in seen:  # 64 px renders arrive at the training 32 px under the training names, 15-d state
        assert obs == {
            "observation.images.agentview": ((SIZE, SIZE, 3), np.uint8),
            "observation.images.eye_in_hand": ((SIZE, SIZE, 3), np.uint8),
            "observation.state": ((15,), np.float32),
        }
    settings = json.loads((tmp_path / "out" / "settings.json").read_text())
    assert settings["observation"]["orientation"] == "upright" and settings["rotate_180"] is False
    assert "policy observation (dataset): orientation upright" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="drop --no-render"):
        main([*argv, "--no-render", "--out", str(tmp_path / "norender")])
