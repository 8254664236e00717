import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ARTIFACTS = (
    REPO / "tests" / "artifacts"
)  # reference data kept in the repository (copied from the shared fixtures)
os.environ.setdefault("MUJOCO_GL", "egl")


def artifact(*parts: str) -> Path:
    """A reference file under tests/artifacts; a missing one fails the test (never a skip)."""
    path = ARTIFACTS.joinpath(*parts)
    if not path.exists():
        pytest.fail(f"{path} is absent: the repository's test artifacts are incomplete")
    return path


@pytest.fixture
def run_cli():
    """Run `pipeline ...` in-process; returns (exit code, stdout, stderr)."""
    from pipeline.cli import main

    def _run(*argv: str, capsys=None):
        return main([str(a) for a in argv])

    return _run


def ingest_libero(
    out: Path, lengths: list[int], *, seed: int = 0, name: str = "a_demo", size: int = 32
) -> Path:
    """`pipeline ingest libero` of one LIBERO file of len(lengths) demos (tests/libero_fixtures.py, written to
    `<out>_src/<name>.hdf5`) into `out`; returns `out`."""
    from libero_fixtures import write_libero_file

    from pipeline.cli import main

    src = out.with_name(out.name + "_src")
    write_libero_file(src / f"{name}.hdf5", num_demos=len(lengths), lengths=lengths, size=size, seed=seed)
    assert main(["ingest", "libero", str(src), "--out", str(out), "--no-progress"]) == 0
    return out


def cache_vggt(dataset: Path, *extra: str) -> Path:
    """`pipeline cache-vggt` of `dataset` with the reduced official VGGT-Omega model (parity fixture A) at 64 px,
    plus `extra` options; returns the newest cache folder."""
    from pipeline.cli import main

    fixture = artifact("vggt_omega_parity_a")
    argv = ["cache-vggt", str(dataset), "--checkpoint", str(fixture / "weights.safetensors")]
    argv += ["--config", str(fixture / "config.json"), "--resolution", "64", "--no-progress"]
    assert main([*argv, *extra]) == 0
    return sorted((dataset / "caches").iterdir())[-1]


@pytest.fixture(scope="session")
def fixture_model() -> tuple[Path, Path]:
    """(weights, config) of the reduced official VGGT-Omega model (parity fixture A)."""
    d = artifact("vggt_omega_parity_a")
    return d / "weights.safetensors", d / "config.json"
