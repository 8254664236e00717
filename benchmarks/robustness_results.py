"""The result file of benchmarks/bench_robustness.py and everything computed from it (no stage is run here).

One JSON file per benchmark run (docs/bench_robustness/<id>-robustness.json). It holds:

- `fingerprint`: what makes two results comparable (the demos' dataset fingerprint, training steps, the
  recipe's resolved config hash, the evaluation protocol: trials, severity, dimensions, chunk size, ...). A
  resumed run whose fingerprint differs in any key is refused (`merge_fingerprint`): results from other demos,
  steps or recipes never mix into one file;
- `encoder_checkpoint_sha256`: the geometry-trained encoder's checkpoint; set once, a different one is refused;
- `policies`: one record per (encoder, lambda, seed): its training (seconds, final losses), the sha256 of the
  exported policy that sim_eval evaluated, one record per finished evaluation chunk (condition, trials, the
  outcome of every trial, episode seconds) and its geometry probe. A chunk in the file is never rerun;
- `invocations` (machine, load average at start and at the last save) and `stage_seconds`.

Success is reported with Wilson score intervals (95 %); robustness of a dimension is perturbed success / clean
success on the same official init states (the perturbed trials are a subset of the clean ones).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from common.exitcodes import BadInput
from pipeline.fsutil import atomic_write_bytes
from sim_eval.perturbations import Perturbation

SCHEMA = "bench_robustness/1"
ENCODERS = ("random-init", "geometry-trained")
CLEAN = "none"  # sim_eval's label of the standard protocol
Z_95 = 1.959963984540054  # two-sided 95 % normal quantile


def wilson(successes: int, episodes: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (Wilson 1927); (0, 1) for no episodes."""
    if episodes <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= episodes:
        raise ValueError(f"wilson: {successes} successes out of {episodes} episodes")
    p = successes / episodes
    denom = 1.0 + z * z / episodes
    centre = (p + z * z / (2 * episodes)) / denom
    half = z * math.sqrt(p * (1 - p) / episodes + z * z / (4 * episodes * episodes)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def condition_label(dimension: str, severity: float) -> str:
    """sim_eval's label of a one-dimension condition (`camera=2`); the dimension must be one it knows."""
    return f"{Perturbation(dimension, severity).name}={severity:g}"


def compact(trials: Iterable[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2,5,7-8' (the chunk's name)."""
    ids = sorted(set(trials))
    parts, i = [], 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        parts.append(str(ids[i]) if i == j else f"{ids[i]}-{ids[j]}")
        i = j + 1
    return ",".join(parts)


def trials_argument(trials: Sequence[int]) -> str:
    """The `sim_eval/run.py --trials` value that selects exactly `trials` (a single trial as 'A-A': a bare
    'N' there means the first N)."""
    ids = sorted(set(trials))
    if not ids:
        raise ValueError("an evaluation chunk needs at least one trial")
    return f"{ids[0]}-{ids[0]}" if len(ids) == 1 else ",".join(map(str, ids))


@dataclasses.dataclass(frozen=True)
class Chunk:
    """One resumable unit of evaluation: one condition on a set of official init states."""

    condition: str
    trials: tuple[int, ...]

    @property
    def key(self) -> str:
        return f"{self.condition}@{compact(self.trials)}"


def _split(trials: Sequence[int], size: int) -> list[tuple[int, ...]]:
    return [tuple(trials[i : i + size]) for i in range(0, len(trials), size)]


def plan_chunks(
    clean_trials: Sequence[int],
    perturb_trials: Sequence[int],
    dimensions: Sequence[str],
    severity: float,
    size: int,
) -> tuple[list[Chunk], list[Chunk]]:
    """(paired, rest): `paired` = the clean protocol and every dimension on the perturbed init states (what
    robustness needs, run first), `rest` = the clean protocol on the other init states, `size` trials a chunk."""
    missing = sorted(set(perturb_trials) - set(clean_trials))
    if missing:
        raise ValueError(
            f"perturbed init states {missing} are not among the clean ones: robustness compares each "
            "perturbed episode with the clean episode of the same init state"
        )
    paired_trials = sorted(set(perturb_trials))
    conditions = [CLEAN] + [condition_label(d, severity) for d in dimensions]
    paired = [Chunk(c, t) for c in conditions for t in _split(paired_trials, size)]
    rest = [Chunk(CLEAN, t) for t in _split(sorted(set(clean_trials) - set(paired_trials)), size)]
    return paired, rest


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """One trained policy of the benchmark: a cell (encoder, lambda) and a seed."""

    encoder: str
    lam: float
    seed: int

    @property
    def name(self) -> str:
        return f"{self.encoder}_lambda{self.lam:g}_seed{self.seed}"


def plan_policies(lambdas: Sequence[float], seeds: Mapping[str, Sequence[int]]) -> list[PolicySpec]:
    """Seed-major (every cell's first seed, then every cell's second, ...): an interrupted run compares the
    cells on as many seeds as it reached."""
    out = []
    for i in range(max((len(s) for s in seeds.values()), default=0)):
        for encoder in ENCODERS:
            if i < len(seeds.get(encoder, ())):
                out += [PolicySpec(encoder, lam, seeds[encoder][i]) for lam in lambdas]
    return out


# ---------------------------------------------------------------------------------------------- the file
def new_result(bench_id: str) -> dict[str, Any]:
    return {
        "schema": SCHEMA,
        "bench_id": bench_id,
        "fingerprint": {},
        "encoder_checkpoint_sha256": None,
        "plan": {},
        "encoders": {},
        "policies": {},
        "invocations": [],
        "stage_seconds": {},
    }


def load_result(path: Path) -> dict[str, Any] | None:
    """The stored result file, or None when there is none; a file that is not one stops with its name."""
    if not path.exists():
        return None
    try:
        result = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise BadInput(f"{path}: not a readable result file ({e})") from None
    if not isinstance(result, dict) or result.get("schema") != SCHEMA:
        found = result.get("schema") if isinstance(result, dict) else type(result).__name__
        raise BadInput(f"{path}: key 'schema' is {found!r}, expected {SCHEMA!r}")
    for key in ("fingerprint", "policies", "invocations", "stage_seconds"):
        if not isinstance(result.get(key), dict | list):
            raise BadInput(f"{path}: key {key!r} is missing or not a JSON object/list")
    return result


def save_result(result: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(result, indent=1, sort_keys=True) + "\n").encode())


def merge_fingerprint(result: dict[str, Any], path: Path, values: dict[str, Any]) -> None:
    """Add `values` to the file's fingerprint; a key it already holds with another value stops the run (the
    stored results came from other demos / steps / recipe / protocol)."""
    stored = result["fingerprint"]
    values = json.loads(json.dumps(values))  # the form the file stores (tuples -> lists)
    differ = [
        f"{k!r} is {stored[k]!r} there, {v!r} in this run" for k, v in values.items() if stored.get(k, v) != v
    ]
    if differ:
        raise BadInput(
            f"{path}: fingerprint key {'; key '.join(differ)}: its results came from other demos, steps, recipe "
            "or protocol and cannot be mixed; use another --out"
        )
    stored.update(values)


def set_encoder_checkpoint(result: dict[str, Any], path: Path, sha256: str | None) -> None:
    """Record the geometry-trained checkpoint; another checkpoint than the stored one stops the run."""
    stored = result.get("encoder_checkpoint_sha256")
    if sha256 is None:
        return
    if stored is not None and stored != sha256:
        raise BadInput(
            f"{path}: key 'encoder_checkpoint_sha256' is {stored} there, this run's --encoder-checkpoint is "
            f"{sha256}: the geometry-trained cells would mix two encoders; use another --out"
        )
    result["encoder_checkpoint_sha256"] = sha256


def policy_record(result: dict[str, Any], spec: PolicySpec) -> dict[str, Any]:
    return result["policies"].setdefault(
        spec.name, {"encoder": spec.encoder, "lambda": spec.lam, "seed": spec.seed, "chunks": {}}
    )


def check_policy_sha(result: dict[str, Any], path: Path, spec: PolicySpec, sha256: str) -> None:
    """Every chunk of a policy must come from the same exported weights (a retrained policy is refused)."""
    record = policy_record(result, spec)
    stored = record.get("policy_sha256")
    if stored is not None and stored != sha256:
        raise BadInput(
            f"{path}: policies.{spec.name}.policy_sha256 is {stored}, the policy evaluated now is {sha256} "
            "(retrained?): its chunks would mix two policies; use another --out"
        )
    record["policy_sha256"] = sha256


def chunk_record(
    chunk: Chunk, episodes: Sequence[dict[str, Any]], seconds: float | None, workers: int
) -> dict[str, Any]:
    """A finished chunk from sim_eval's episode records (results.jsonl lines); every trial must be there."""
    by_trial = {int(e["trial"]): e for e in episodes if e["condition"] == chunk.condition}
    missing = sorted(set(chunk.trials) - set(by_trial))
    if missing:
        raise ValueError(f"chunk {chunk.key}: sim_eval has no episode for trials {missing}")
    chosen = [by_trial[t] for t in chunk.trials]
    return {
        "condition": chunk.condition,
        "trials": list(chunk.trials),
        "outcomes": {str(e["trial"]): bool(e["success"]) for e in chosen},
        "errors": sum(1 for e in chosen if e.get("error")),
        "policy_steps": sum(int(e.get("steps", 0)) for e in chosen),
        "episode_seconds": round(sum(float(e.get("episode_seconds", 0.0)) for e in chosen), 1),
        "seconds": seconds,
        "workers": workers,
    }


# ---------------------------------------------------------------------------------------------- results
def outcomes(record: dict[str, Any] | None, condition: str) -> dict[int, bool]:
    """trial -> success of one policy under one condition, over all its chunks."""
    out: dict[int, bool] = {}
    for chunk in (record or {}).get("chunks", {}).values():
        if chunk["condition"] == condition:
            out.update({int(t): bool(s) for t, s in chunk["outcomes"].items()})
    return out


def count(results: dict[int, bool], trials: Iterable[int] | None = None) -> tuple[int, int]:
    """(successes, episodes), over `trials` only when given."""
    keep = set(results) if trials is None else set(results) & set(trials)
    return sum(results[t] for t in keep), len(keep)


def robustness(perturbed: dict[int, bool], clean: dict[int, bool]) -> float | None:
    """Perturbed / clean success on the init states both have; None when clean never succeeds there."""
    common = set(perturbed) & set(clean)
    clean_successes = sum(clean[t] for t in common)
    return sum(perturbed[t] for t in common) / clean_successes if clean_successes else None


def pooled(records: Iterable[dict[str, Any]], condition: str, trials: Iterable[int] | None = None):
    """(successes, episodes) summed over policies (seeds) under one condition."""
    chosen = None if trials is None else list(trials)
    totals = [count(outcomes(r, condition), chosen) for r in records]
    return sum(s for s, _ in totals), sum(n for _, n in totals)


def pooled_robustness(records: Sequence[dict[str, Any]], condition: str) -> float | None:
    """Pooled over seeds: perturbed successes / clean successes, each seed on the init states it has both."""
    perturbed = clean = 0
    for r in records:
        p, c = outcomes(r, condition), outcomes(r, CLEAN)
        common = set(p) & set(c)
        perturbed += sum(p[t] for t in common)
        clean += sum(c[t] for t in common)
    return perturbed / clean if clean else None


def compare(k1: int, n1: int, k0: int, n0: int) -> str:
    """How success k1/n1 stands against k0/n0 (the claim: the first is higher)."""
    if not n1 or not n0:
        return "pending"
    lo1, hi1 = wilson(k1, n1)
    lo0, hi0 = wilson(k0, n0)
    if lo1 > hi0:
        return "holds (95 % intervals disjoint)"
    if hi1 < lo0:
        return "fails: the other way round, intervals disjoint"
    r1, r0 = k1 / n1, k0 / n0
    if r1 > r0:
        return "points the claimed way, intervals overlap (not resolved)"
    if r1 < r0:
        return "points the other way, intervals overlap (not resolved)"
    return "tie"


def fmt_success(k: int, n: int) -> str:
    if not n:
        return "pending"
    lo, hi = wilson(k, n)
    return f"{k}/{n} = {100 * k / n:.0f} % [{100 * lo:.0f}-{100 * hi:.0f}]"


def fmt_ratio(x: float | None, have: bool) -> str:
    if not have:
        return "pending"
    return "– (clean 0)" if x is None else f"{x:.2f}"
