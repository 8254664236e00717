"""Raw LIBERO demos in `pipeline ingest robosuite`: the env is a LIBERO problem built from a BDDL file.

LIBERO's collect script (and `sim_eval --record`) write robosuite's raw demo layout plus `data` attrs
`bddl_file_name` (the task's BDDL path on the recording machine), `bddl_file_content` (its text, newer
files), `problem_info` (JSON with `language_instruction`) and `env_info` whose `env_name` is the LIBERO
problem class (e.g. `LIBERO_Tabletop_Manipulation`). As LIBERO's `scripts/create_dataset.py` does, the env
is rebuilt from the BDDL file and each demo's `model_file` is reloaded with its asset paths rewritten onto
this machine; then states are forced exactly as for robosuite demos (replay.py).

BDDL source, first that exists: the stored `bddl_file_content` (written to a temporary file for LIBERO's
parser), else `bddl_file_name` resolved inside the installed libero package (the part after its last
`bddl_files/` component), else `bddl_file_name` as written. LIBERO is set up offline first
(common/libero_offline.py).
"""

from __future__ import annotations

import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py

# robosuite_replay first: it sets MUJOCO_GL before robosuite is imported
from pipeline.sources.robosuite.replay import Camera, ReplayError, control_freq


@dataclass(frozen=True)
class LiberoProblem:
    """The BDDL attrs of a raw LIBERO demo file."""

    bddl_file_name: str | None  # data.attrs.bddl_file_name (path on the recording machine)
    bddl_content: str | None  # data.attrs.bddl_file_content (the BDDL text), when stored

    def cache_key(self) -> str:
        return f"{self.bddl_file_name}\n{self.bddl_content}"


def _attr_text(attrs: h5py.AttributeManager, key: str) -> str | None:
    value = attrs.get(key)
    if value is None:
        return None
    return value.decode() if isinstance(value, bytes) else str(value)


def read_problem(attrs: h5py.AttributeManager, env_info: dict[str, Any]) -> LiberoProblem | None:
    """The file's LIBERO problem, or None for a plain robosuite demo (no BDDL attr anywhere)."""
    name = _attr_text(attrs, "bddl_file_name") or env_info.get("bddl_file")
    content = _attr_text(attrs, "bddl_file_content")
    if name is None and content is None:
        return None
    return LiberoProblem(bddl_file_name=None if name is None else str(name), bddl_content=content)


def resolve_bddl(problem: LiberoProblem, bddl_root: Path) -> Path | None:
    """The BDDL file of `problem` on this machine (None when only the stored content is usable)."""
    if problem.bddl_file_name is None:
        return None
    parts = Path(problem.bddl_file_name).parts
    if "bddl_files" in parts:
        last = max(i for i, p in enumerate(parts) if p == "bddl_files")
        candidate = bddl_root.joinpath(*parts[last + 1 :])
        if candidate.is_file():
            return candidate
    given = Path(problem.bddl_file_name)
    if given.is_file():
        return given
    # a bare file name (LIBERO's processed files, sim_eval/collect.py): the one task file of that name
    matches = sorted(bddl_root.rglob(given.name)) if len(parts) == 1 else []
    return matches[0] if len(matches) == 1 else None


def edit_model_xml(xml: str, assets_dir: Path | None = None) -> str:
    """Rewrite a recorded model's mesh/texture paths onto this machine.

    Paths with a `robosuite` component go after the installed robosuite package (robosuite's playback
    rule, as LIBERO's `postprocess_model_xml`); other paths with an `assets` component (LIBERO's scene,
    object and texture files) go after the installed LIBERO assets folder. Any other path is left as
    recorded, so a file that is missing here makes MuJoCo's load fail (reported on `model_file`).
    `assets_dir` defaults to the installed assets packages' folder (common/libero_offline.py).
    """
    import robosuite

    from common.libero_offline import assets_path

    assets_dir = assets_dir or assets_path()
    robosuite_dir = Path(robosuite.__file__).parent
    root = ET.fromstring(xml)
    asset = root.find("asset")
    elements = [] if asset is None else asset.findall("mesh") + asset.findall("texture")
    for elem in elements:
        old = elem.get("file")
        if old is None:
            continue
        parts = old.split("/")
        if "robosuite" in parts:
            last = max(i for i, p in enumerate(parts) if p == "robosuite")
            elem.set("file", str(robosuite_dir.joinpath(*parts[last + 1 :])))
        elif "assets" in parts:
            last = max(i for i, p in enumerate(parts) if p == "assets")
            elem.set("file", str(assets_dir.joinpath(*parts[last + 1 :])))
    return ET.tostring(root, encoding="utf8").decode("utf8")


def make_env(
    env_info: dict[str, Any], problem: LiberoProblem, cameras: tuple[Camera, ...], height: int, width: int
):
    """The LIBERO problem env (the robosuite env inside LIBERO's OffScreenRenderEnv) of a demo file."""
    from common.libero_offline import libero_benchmark_root, setup_libero

    try:
        setup_libero(render=True)
    except RuntimeError as e:
        raise ReplayError("env_info.env_name", f"LIBERO cannot be set up offline: {e}") from e
    from libero.libero.envs import OffScreenRenderEnv, bddl_utils

    with tempfile.TemporaryDirectory(prefix="gwm_bddl_") as tmp:
        if problem.bddl_content is not None:
            name = Path(problem.bddl_file_name or "task.bddl").name
            bddl, key = Path(tmp) / name, "data.attrs.bddl_file_content"
            bddl.write_text(problem.bddl_content)
        else:
            bddl, key = (
                resolve_bddl(problem, libero_benchmark_root() / "bddl_files"),
                "data.attrs.bddl_file_name",
            )
            if bddl is None:
                raise ReplayError(
                    key,
                    f"BDDL file {problem.bddl_file_name!r} is neither stored in the demo file "
                    "(bddl_file_content) nor found in the installed libero package",
                )
        try:
            problem_name = bddl_utils.get_problem_info(str(bddl))["problem_name"]
        except Exception as e:  # LIBERO's tokenizer raises bare Exceptions on malformed text
            raise ReplayError(key, f"BDDL does not parse: {type(e).__name__}: {e}") from e
        env_name = str(env_info.get("env_name"))
        if problem_name.lower() != env_name.lower():
            raise ReplayError("env_info.env_name", f"{env_name!r} is not the BDDL's problem {problem_name!r}")
        controller = (env_info.get("controller_configs") or {}).get("type", "OSC_POSE")
        robots = env_info.get("robots", ["Panda"])
        try:
            wrapper = OffScreenRenderEnv(
                bddl_file_name=str(bddl),
                robots=robots if isinstance(robots, list) else [robots],
                controller=controller,
                control_freq=control_freq(env_info),
                camera_names=[c.camera for c in cameras],
                camera_heights=height,
                camera_widths=width,
                ignore_done=True,
                hard_reset=False,  # every demo reloads its own model XML anyway
            )
        except Exception as e:  # LIBERO/robosuite raise many types for a bad problem; name the source
            raise ReplayError(
                key, f"LIBERO problem {problem_name!r} does not build: {type(e).__name__}: {e}"
            ) from e
    return wrapper.env
