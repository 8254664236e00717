"""The LeRobot policy plugin (plugins/lerobot_policy_gwm_vla): discovery, the exported folder, predictions
through LeRobot's processors against model.gwm_vla, the processor files, and bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from _training import train_tiny

SIZE = 32  # fixture image size (training resolution)
# the dataset's state layout (ingest --state-keys gripper_states,ee_pos): another order than LeRobot's LIBERO
# env state [ee_x, ee_y, ee_z, ee_axis_angle_x..z, gripper_finger_left, gripper_finger_right]
STATE_KEYS = "gripper_states,ee_pos"
FROM_LEROBOT_LIBERO = [
    6,
    7,
    0,
    1,
    2,
]  # the dataset's state names picked from LeRobot's LIBERO layout, by hand


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from libero_fixtures import write_libero_file

    from pipeline.cli import main as pipeline_main
    from train.export import main as export_main

    root = tmp_path_factory.mktemp("plugin")
    write_libero_file(root / "src" / "a_demo.hdf5", num_demos=2, lengths=[6, 7], size=SIZE)
    ds = root / "ds"
    args = [
        "ingest",
        "libero",
        str(root / "src"),
        "--out",
        str(ds),
        "--no-progress",
        "--state-keys",
        STATE_KEYS,
    ]
    assert pipeline_main(args) == 0
    train_tiny(ds, root / "run")
    ckpt = str(root / "run" / "checkpoints")
    libero, native = root / "policy_libero", root / "policy_native"
    assert (
        export_main(
            [
                ckpt,
                "--out",
                str(libero),
                "--format",
                "lerobot",
                "--lerobot-inputs",
                "libero",
                "--n-action-steps",
                "3",
                "--seed",
                "5",
            ]
        )
        == 0
    )
    assert export_main([ckpt, "--out", str(native)]) == 0
    return {"root": root, "ds": ds, "libero": libero, "native": native}


def lerobot_libero_observation(rng, batch=1, size=SIZE):
    """What LeRobot's LIBERO env + LiberoProcessorStep hand the policy: float [B, 3, H, W] in [0, 1] (uint8 / 255,
    rotated 180 degrees), state [B, 8], task list."""
    images = {k: rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8) for k in ("image", "image2")}
    obs = {
        f"observation.images.{k}": torch.from_numpy(v).permute(0, 3, 1, 2).float() / 255
        for k, v in images.items()
    }
    obs["observation.state"] = torch.from_numpy(rng.normal(size=(batch, 8)).astype(np.float32))
    obs["task"] = ["put the bowl on the plate"] * batch
    return obs, images


def test_plugin_is_discovered_in_a_fresh_process(trained):
    """LeRobot finds the installed plugin by its distribution name: nothing imported by hand."""
    code = f"""
import sys
from lerobot.utils.import_utils import register_third_party_plugins
assert "lerobot_policy_gwm_vla" not in sys.modules
register_third_party_plugins()
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
assert "gwm_vla" in PreTrainedConfig.get_known_choices(), PreTrainedConfig.get_known_choices()
cfg = PreTrainedConfig.from_pretrained({str(trained["libero"])!r})
policy = get_policy_class(cfg.type).from_pretrained({str(trained["libero"])!r})
pre, post = make_pre_post_processors(cfg, pretrained_path={str(trained["libero"])!r})
print(type(cfg).__name__, type(policy).__name__, [type(s).__name__ for s in pre.steps])
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    line = out.stdout.strip().splitlines()[-1]
    assert line.startswith("GwmVlaConfig GwmVlaPolicy"), line
    assert (
        "GwmVlaInputsStep" in line and "GwmVlaObservationStep" in line and "NormalizerProcessorStep" in line
    )


def _lerobot(policy_dir):
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot_policy_gwm_vla.modeling_gwm_vla import GwmVlaPolicy

    policy = GwmVlaPolicy.from_pretrained(str(policy_dir))
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(policy_dir))
    return policy, pre, post


def test_predictions_through_lerobot_equal_the_model_bitwise(trained):
    """Same observation, same seed: LeRobot's pre -> select_action -> post gives exactly model.gwm_vla's chunk,
    executed n_action_steps at a time."""
    from model.gwm_vla import load_policy

    policy, pre, post = _lerobot(trained["libero"])
    assert policy.config.n_action_steps == 3 and policy.config.seed == 5
    rng = np.random.default_rng(0)
    obs, images = lerobot_libero_observation(rng)

    model = load_policy(trained["native"])
    model.reset(5)
    ours = {
        # the training frames are upright: LeRobot's 180-degree frames flipped left-right
        "observation.images.agentview": np.ascontiguousarray(images["image"][0, :, ::-1]),
        "observation.images.wrist": np.ascontiguousarray(images["image2"][0, :, ::-1]),
        "observation.state": obs["observation.state"][0, FROM_LEROBOT_LIBERO].numpy(),
        "task": obs["task"][0],
    }
    expected = torch.from_numpy(model.predict_action_chunk(ours))  # [T, Da], robot units

    policy.reset()
    got = [post(policy.select_action(pre(dict(obs))))[0] for _ in range(3)]
    assert torch.equal(torch.stack(got), expected[:3]), (torch.stack(got) - expected[:3]).abs().max()
    # the queue is empty after n_action_steps: the 4th action comes from a new chunk (new noise)
    calls = []
    inner = policy.predict_action_chunk
    policy.predict_action_chunk = lambda batch, **kw: calls.append(1) or inner(batch)
    post(policy.select_action(pre(dict(obs))))
    assert calls == [1]


def test_view_names_follow_the_dataset(trained):
    spec = json.loads((trained["native"] / "config.json").read_text())["dataset"]
    views = {v["name"]: v["role"] for v in spec["views"]}
    cfg = json.loads((trained["libero"] / "config.json").read_text())
    assert cfg["type"] == "gwm_vla"
    role_key = {"third_person": "image", "wrist": "image2"}
    assert cfg["image_inputs"] == {name: role_key[role] for name, role in views.items()}
    assert cfg["state_input_names"] == [
        "ee_x",
        "ee_y",
        "ee_z",
        "ee_axis_angle_x",
        "ee_axis_angle_y",
        "ee_axis_angle_z",
        "gripper_finger_left",
        "gripper_finger_right",
    ]
    assert cfg["dataset"]["state_names"] == [
        "gripper_finger_left",
        "gripper_finger_right",
        "ee_x",
        "ee_y",
        "ee_z",
    ]


def test_processor_files_round_trip_with_the_training_statistics(trained):
    """The processor JSON + safetensors reload into the same steps, under the names lerobot-train's overrides
    address; normalisation is x -> (x - mean) / max(std, 1e-6) with the dataset's stats.json, written out here by
    hand (LeRobot's steps with eps 1e-14, which adds nothing to a float32 scale >= 1e-6)."""
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot_policy_gwm_vla.processor_gwm_vla import LEROBOT_EPS

    d = trained["libero"]
    pre_json = json.loads((d / "policy_preprocessor.json").read_text())
    names = [s.get("registry_name") for s in pre_json["steps"]]
    assert names == [
        "rename_observations_processor",
        "gwm_vla_inputs",
        "normalizer_processor",
        "gwm_vla_observation",
        "device_processor",
    ]
    post_json = json.loads((d / "policy_postprocessor.json").read_text())
    assert [s.get("registry_name") for s in post_json["steps"]] == [
        "unnormalizer_processor",
        "device_processor",
    ]
    scales = torch.cat([torch.tensor([1e-6, 5e-7]), torch.logspace(-6, 4, 2001)]).float()
    assert torch.equal(scales + LEROBOT_EPS, scales)

    stats = json.loads((trained["ds"] / "stats.json").read_text())
    mean = np.asarray(stats["observation.state"]["mean"], np.float32)
    std = np.maximum(np.asarray(stats["observation.state"]["std"], np.float32), 1e-6)
    a_mean = np.asarray(stats["action"]["mean"], np.float32)
    a_std = np.maximum(np.asarray(stats["action"]["std"], np.float32), 1e-6)

    _, pre, post = _lerobot(d)
    obs, _ = lerobot_libero_observation(np.random.default_rng(1), batch=2)
    out = pre(dict(obs))
    state = obs["observation.state"].numpy()[:, FROM_LEROBOT_LIBERO]
    np.testing.assert_allclose(out["observation.state"].numpy(), (state - mean) / std, rtol=1e-5, atol=1e-5)
    assert out["observation.images.agentview"].dtype == torch.uint8
    assert tuple(out["observation.images.agentview"].shape) == (2, SIZE, SIZE, 3)
    chunk = torch.zeros(2, 7)
    np.testing.assert_allclose(post(chunk).numpy(), np.broadcast_to(a_mean, (2, 7)), rtol=1e-6)
    np.testing.assert_allclose(
        post(torch.ones(2, 7)).numpy(), np.broadcast_to(a_mean + a_std, (2, 7)), rtol=1e-5
    )

    # a second save of the loaded pipelines writes the same JSON and the same state tensors
    again = trained["root"] / "resaved"
    pre.save_pretrained(again)
    assert json.loads((again / "policy_preprocessor.json").read_text()) == pre_json
    reloaded = PolicyProcessorPipeline.from_pretrained(str(again), config_filename="policy_preprocessor.json")
    for a, b in zip(pre.steps, reloaded.steps, strict=True):
        for key, value in a.state_dict().items():
            assert torch.equal(value, b.state_dict()[key])


def test_export_writes_the_folder_whole_or_not_at_all(trained, tmp_path, capsys):
    """A bad option (--n-action-steps above the horizon) leaves no --out and no temporary sibling, and an
    earlier export there untouched; a re-export replaces an export; a folder with other files is refused."""
    from train.export import main as export_main

    ckpt = str(trained["root"] / "run" / "checkpoints")
    out = tmp_path / "policy"
    bad = [ckpt, "--out", str(out), "--format", "lerobot", "--n-action-steps", "5"]  # horizon 4
    assert export_main(bad) == 2
    assert "n_action_steps=5" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    assert export_main([ckpt, "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert export_main(bad) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before and sorted(tmp_path.iterdir()) == [out]
    good = [ckpt, "--out", str(out), "--format", "lerobot", "--n-action-steps", "4"]
    assert export_main(good) == 0  # replaces the native export
    assert (out / "policy_preprocessor.json").is_file() and sorted(tmp_path.iterdir()) == [out]
    assert (out / "model.safetensors").read_bytes() == before["model.safetensors"]
    (out / "notes.txt").write_text("mine")
    assert export_main([ckpt, "--out", str(out)]) == 2
    assert "notes.txt" in capsys.readouterr().err and (out / "notes.txt").read_text() == "mine"


def test_one_folder_serves_lerobot_and_the_project_loader(trained):
    """The reverse load: load_policy (sim_eval's loader) reads the LeRobot folder, with LeRobot's weights."""
    from model.gwm_vla import load_policy

    policy, _, _ = _lerobot(trained["libero"])
    ours = load_policy(trained["libero"])
    theirs = policy.model.state_dict()
    assert set(ours.state_dict()) == set(theirs)
    assert all(torch.equal(v, theirs[k]) for k, v in ours.state_dict().items())


# --- bad input ---


def test_a_folder_of_another_policy_type_is_refused(trained, tmp_path):
    from lerobot_policy_gwm_vla.modeling_gwm_vla import GwmVlaPolicy

    other = tmp_path / "other"
    shutil.copytree(trained["libero"], other)
    cfg = json.loads((other / "config.json").read_text())
    cfg["type"] = "act"
    (other / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="policy type 'act', not 'gwm_vla'"):
        GwmVlaPolicy.from_pretrained(str(other))


@pytest.mark.parametrize(
    "name", ["policy_preprocessor.json", "policy_postprocessor.json", "model.safetensors"]
)
def test_missing_policy_files_are_named(trained, tmp_path, name):
    from lerobot_policy_gwm_vla.modeling_gwm_vla import GwmVlaPolicy

    broken = tmp_path / "broken"
    shutil.copytree(trained["libero"], broken)
    (broken / name).unlink()
    with pytest.raises(FileNotFoundError, match=name):
        GwmVlaPolicy.from_pretrained(str(broken))


def test_robot_state_names_must_match_in_order(trained):
    from lerobot_policy_gwm_vla.configuration_gwm_vla import GwmVlaConfig

    cfg = GwmVlaConfig.from_pretrained(str(trained["libero"]))
    names = list(cfg.state_input_names)
    cfg.set_dataset_feature_metadata({"observation.state": {"names": names}})  # the same layout passes
    with pytest.raises(ValueError, match="another order"):
        cfg.set_dataset_feature_metadata({"observation.state": {"names": names[::-1]}})
    with pytest.raises(ValueError, match=r"missing: \['ee_x'\]"):
        cfg.set_dataset_feature_metadata({"observation.state": {"names": ["x"] + names[1:]}})


def test_unknown_image_key_and_wrong_state_width_are_named(trained):
    _, pre, _ = _lerobot(trained["libero"])
    obs, _ = lerobot_libero_observation(np.random.default_rng(2))
    extra = dict(obs, **{"observation.images.top": obs["observation.images.image"]})
    with pytest.raises(KeyError, match="observation.images.top"):
        pre(extra)
    missing = {k: v for k, v in obs.items() if k != "observation.images.image2"}
    with pytest.raises(KeyError, match="observation.images.image2"):
        pre(missing)
    narrow = dict(obs, **{"observation.state": obs["observation.state"][:, :7]})
    with pytest.raises(ValueError, match="7 dimensions"):
        pre(narrow)


def test_a_state_the_env_cannot_give_is_refused_at_export():
    """A policy trained with joint positions cannot be fed by LeRobot's LIBERO env (8-D state without joints)."""
    from lerobot_policy_gwm_vla.export import input_layout
    from lerobot_policy_gwm_vla.processor_gwm_vla import GwmVlaObservationStep

    spec = {
        "views": [{"name": "agentview", "role": "third_person", "height": 8, "width": 8}],
        "state_names": ["ee_x", "joint_0"],
    }
    image_inputs, orientation, state_inputs = input_layout(spec, "libero")
    with pytest.raises(ValueError, match=r"\['joint_0'\]"):
        GwmVlaObservationStep(
            views=spec["views"],
            image_inputs=image_inputs,
            image_orientation=orientation,
            state_input_names=state_inputs,
            state_names=spec["state_names"],
        )


@pytest.mark.slow
def test_lerobot_eval_runs_the_policy_in_lerobots_libero_harness(trained, tmp_path):
    """A short `lerobot-eval --env.type=libero` episode, offline, through sim_eval.lerobot_eval (LeRobot's own
    harness; the success-rate cross-check against sim_eval/run.py is a benchmark: docs/benchmarks.md)."""
    import av

    out = tmp_path / "eval"
    steps = 6
    cmd = [
        sys.executable,
        "-m",
        "sim_eval.lerobot_eval",
        f"--policy.path={trained['libero']}",
        "--policy.device=cpu",
        "--env.type=libero",
        "--env.task=libero_spatial",
        "--env.task_ids=[0]",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--env.observation_height=64",
        "--env.observation_width=64",
        f"--env.episode_length={steps}",
        f"--output_dir={out}",
    ]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=500, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    (task,) = info["per_task"]
    assert (task["task_group"], task["task_id"]) == ("libero_spatial", 0)
    with av.open(task["metrics"]["video_paths"][0]) as video:  # one frame per env step the policy drove
        assert sum(1 for _ in video.decode(video=0)) == steps
