"""The paper's robustness claims at toy scale: encoder {random-init, geometry-trained} x lambda {0.1, 0} x seeds,
same demos and steps, every policy on the official init states of LIBERO-Spatial task 0, clean and under each
LIBERO-Plus dimension of `sim_eval --perturb`, plus the geometry probe of each encoder's world model.

    uv run python benchmarks/bench_robustness.py [--encoder-checkpoint CKPT] [--episodes 40 --steps 1500
        --lambdas 0.1,0 --seeds 0,1 --trained-seeds 0,1,2 --severity 2 --clean-trials 50
        --perturb-trials 0,5,10,15,20,25,30,35,40,45 --workers 2 --out outputs/bench_robustness]

Claims under test: (a) with geometry in the tokens, the world model's predictions decode depth better than
copy-last; (b) lambda 0.1 beats 0, most of all under camera perturbations; (c) the geometry-trained encoder
beats random-init. The stages are the main job's own commands (scripts/main_job.py: collect on new initial
states -> ingest -> verify -> `pipeline cache-vggt` -> torchrun train/pretrain.py --config main_job -> export
-> sim_eval/run.py with env workers), the probe is benchmarks/bench_geometry_probe.py. The demos are collected
once and every cell trains on them; the random-init cells cache the embedded encoder's tokens, the
geometry-trained ones the tokens of `--encoder-checkpoint` (a checkpoint in the official VGGT-Omega key layout,
as `torchrun train/pretrain_encoder.py` writes it). Without `--encoder-checkpoint` the geometry-trained cells
stay pending; a later rerun with it fills them in.

Resumable at the granularity of (cell, seed, evaluation chunk): the result file
(docs/bench_robustness/<id>-robustness.json; benchmarks/robustness_results.py) records every finished training
and chunk with its stage time and is never rerun; rerun the same command after an interruption. A rerun whose
demos, steps, recipe or protocol differ from the file's is refused (exit 2). Every save re-renders the run's
dated section of docs/benchmarks.md, pending cells included; `--no-doc` keeps the result file in --out and
writes no docs.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

import main_job  # noqa: E402  (scripts/main_job.py)

from benchmarks.harness import REPO, load_average, machine_lines, write_section  # noqa: E402
from benchmarks.robustness_report import TITLE, render  # noqa: E402
from benchmarks.robustness_results import (  # noqa: E402
    CLEAN,
    Chunk,
    PolicySpec,
    check_policy_sha,
    chunk_record,
    load_result,
    merge_fingerprint,
    new_result,
    plan_chunks,
    plan_policies,
    policy_record,
    save_result,
    set_encoder_checkpoint,
    trials_argument,
)
from common.exitcodes import BadInput, run_entry  # noqa: E402
from common.typed_cli import NON_NEGATIVE_INT, POSITIVE_FLOAT, POSITIVE_INT, check_ranges, parse, ranged  # noqa: E402
from pipeline.fsutil import LOCK_FILE, OutputLock, sha256_file  # noqa: E402
from sim_eval.run import parse_trials  # noqa: E402

RESULTS_DIR = REPO / "docs" / "bench_robustness"
DIMENSIONS = "camera,light,background,noise,layout,robot,language"  # the LIBERO-Plus dimensions of sim_eval
PERTURB_TRIALS = ",".join(str(t) for t in range(0, 50, 5))  # every 5th official init state: 10 of the 50


@dataclasses.dataclass
class RobustnessBenchOptions:
    """Encoder (random-init / geometry-trained) x lambda x seeds on LIBERO-Spatial, clean and under each
    LIBERO-Plus perturbation, with the geometry probe of each world model (resumable; see the module doc)."""

    out: str = "outputs/bench_robustness"
    """work folder of every stage (resumable)"""
    encoder_checkpoint: str | None = None
    """geometry-trained encoder (official VGGT-Omega key layout, as train/pretrain_encoder.py exports it);
    without it the geometry-trained cells stay pending"""
    encoder_config: str | None = None
    """passed to `pipeline cache-vggt --config` (and to the probe's cache) for a reduced-size checkpoint that
    cache-vggt does not size by itself"""
    task: NON_NEGATIVE_INT = 0
    """libero_spatial task trained and evaluated"""
    episodes: POSITIVE_INT = main_job.DEFAULT_EPISODES
    """demos collected once on new initial states, shared by every cell"""
    steps: POSITIVE_INT = main_job.DEFAULT_STEPS
    """training steps of every policy"""
    lambdas: str = "0.1,0"
    """world-model loss weights, comma list"""
    seeds: str = "0,1"
    """training seeds of the random-init cells, comma list"""
    trained_seeds: str = "0,1,2"
    """training seeds of the geometry-trained cells, comma list"""
    severity: POSITIVE_FLOAT = 2.0
    """severity of every perturbation"""
    dimensions: str = DIMENSIONS
    """sim_eval perturbations evaluated, one condition each, comma list"""
    clean_trials: str = "50"
    """official init states of the clean evaluation, in sim_eval's --trials forms: N (the first N), A-B, a
    comma list"""
    perturb_trials: str = PERTURB_TRIALS
    """official init states of every perturbed condition (a subset of --clean-trials; one state A: A-A)"""
    chunk: POSITIVE_INT = 10
    """episodes per evaluation chunk (the unit that resumes)"""
    max_steps: ranged(int, 1, optional=True) = None
    """policy steps per evaluation episode; default: the suite's protocol"""
    probe_episodes: NON_NEGATIVE_INT = 8
    """demos re-rendered with depth for the geometry probe (0 = no probe)"""
    probe_held_out: POSITIVE_INT = 2
    """the last N of them: the probe's depth decoder never sees them"""
    probe_every: POSITIVE_INT = 2
    """probe every N-th window of a held-out demo"""
    probe_decoder_steps: POSITIVE_INT = 3000
    """training steps of the probe's depth decoder"""
    workers: POSITIVE_INT = 2
    """env workers of collection and evaluation"""
    nproc: POSITIVE_INT = 2
    """training processes"""
    note: str | None = None
    """free text shown in the section (e.g. why a run was resumed)"""
    no_doc: bool = False
    """keep the result file in --out; do not write docs/bench_robustness or docs/benchmarks.md"""
    render_only: bool = False
    """rewrite this run's docs/benchmarks.md section from its result file (after a change of the report
    code) and exit; runs no stage"""
    lambda_values: list[float] = dataclasses.field(init=False, repr=False)
    seed_values: dict[str, list[int]] = dataclasses.field(init=False, repr=False)
    dimension_names: list[str] = dataclasses.field(init=False, repr=False)
    clean_ids: list[int] = dataclasses.field(init=False, repr=False)
    perturb_ids: list[int] = dataclasses.field(init=False, repr=False)
    paired: list[Chunk] = dataclasses.field(init=False, repr=False)
    rest: list[Chunk] = dataclasses.field(init=False, repr=False)

    def __post_init__(self) -> None:
        check_ranges(self)
        self.lambda_values = [float(x) for x in self.lambdas.split(",") if x.strip()]
        self.seed_values = {
            "random-init": [int(x) for x in self.seeds.split(",") if x.strip()],
            "geometry-trained": [int(x) for x in self.trained_seeds.split(",") if x.strip()],
        }
        self.dimension_names = [d.strip() for d in self.dimensions.split(",") if d.strip()]
        self.clean_ids = _trials("--clean-trials", self.clean_trials)
        self.perturb_ids = _trials("--perturb-trials", self.perturb_trials)
        self.paired, self.rest = plan_chunks(
            self.clean_ids, self.perturb_ids, self.dimension_names, self.severity, self.chunk
        )
        if self.probe_episodes and self.probe_held_out >= self.probe_episodes:
            raise ValueError(f"--probe-held-out {self.probe_held_out} must be < --probe-episodes")


def _trials(option: str, text: str) -> list[int]:
    try:
        return parse_trials(text)
    except ValueError as e:
        raise ValueError(f"{option}: {e}") from None


def parse_args(argv: list[str] | None = None) -> RobustnessBenchOptions:
    return parse(
        RobustnessBenchOptions, sys.argv[1:] if argv is None else argv, prog="benchmarks/bench_robustness.py"
    )


def job_args(args: RobustnessBenchOptions, lam: float = 0.1, seed: int = 0) -> main_job.MainJobOptions:
    """The main job's options of one policy (its data stages are the same for every policy)."""
    return main_job.parse_args(
        [
            *("--tasks", str(args.task), "--episodes", str(args.episodes), "--steps", str(args.steps)),
            *("--workers", str(args.workers), "--nproc", str(args.nproc)),
            *("--wm-loss-weight", str(lam), "--seed", str(seed)),
            *(["--max-steps", str(args.max_steps)] if args.max_steps else []),
        ]
    )


def recipe_sha256(job: main_job.MainJobOptions) -> str:
    """sha256 of the trainer's resolved config (`--print-config`) for this job, paths aside: a changed recipe
    changes it."""
    cmd = main_job.py(
        "train/pretrain.py",
        "--config",
        "main_job",
        f"--steps={job.steps}",
        f"--data.batch_size={job.batch_size}",
        *job.train_arg,
        "--print-config",
    )
    printed = subprocess.run(cmd, cwd=REPO, check=True, capture_output=True, text=True).stdout
    config = json.loads(printed)
    config.pop("out_dir", None)
    for key in ("roots", "caches"):
        config.get("data", {}).pop(key, None)
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def static_fingerprint(args: RobustnessBenchOptions, job: main_job.MainJobOptions) -> dict[str, Any]:
    """What makes results comparable and is known before any stage runs."""
    return {
        "suite": job.suite,
        "task": args.task,
        "episodes": job.episodes,
        "collect_seed": job.collect_seed,
        "resolution": job.resolution,
        "render_quality": job.render_quality,
        "state_keys": job.state_keys,
        "expert_gain": job.expert_gain,
        "action_noise": job.action_noise,
        "cache_resolution": job.cache_resolution,
        "recipe": "main_job",
        "recipe_sha256": recipe_sha256(job),
        "steps": job.steps,
        "batch_size": job.batch_size,
        "nproc": job.nproc,
        "severity": args.severity,
        "dimensions": args.dimension_names,
        "clean_trials": args.clean_ids,
        "perturb_trials": args.perturb_ids,
        "chunk": args.chunk,
        "max_steps": args.max_steps,
        "probe": [args.probe_episodes, args.probe_held_out, args.probe_every, args.probe_decoder_steps],
    }


def command_line(args: RobustnessBenchOptions) -> str:
    """The command with every option that differs from its default; paths by their last part (no machine
    paths in the docs)."""
    parts = []
    for f in dataclasses.fields(args):
        value = getattr(args, f.name)
        if not f.init or value == f.default or f.name in ("note", "render_only"):
            continue
        if f.name in ("out", "encoder_checkpoint", "encoder_config"):
            value = Path(value).name
        flag = "--" + f.name.replace("_", "-")
        parts += [flag] if value is True else [flag, shlex.quote(str(value))]
    return " ".join(["uv run python benchmarks/bench_robustness.py", *parts])


class Bench:
    """One invocation: the result file, the stages and the per-policy work."""

    def __init__(self, args: RobustnessBenchOptions):
        self.args, self.out = args, Path(args.out)
        self.stages = main_job.Stages(self.out)
        id_file = self.out / "bench_id.txt"
        if not id_file.exists():
            id_file.write_text(datetime.datetime.now().strftime("%Y-%m-%dT%H%M") + "\n")
        self.bench_id = id_file.read_text().strip()
        self.path = (
            self.out / "result.json" if args.no_doc else RESULTS_DIR / f"{self.bench_id}-robustness.json"
        )
        self.result = load_result(self.path) or new_result(self.bench_id)
        if args.render_only:
            if not self.result["invocations"]:
                raise BadInput(f"{self.path}: no result file of --out {self.out} to render")
            return
        self.result["plan"] = {
            "command": command_line(args),
            "lambdas": args.lambda_values,
            "seeds": args.seed_values,
            "dimensions": args.dimension_names,
            "severity": args.severity,
            "clean_trials": args.clean_ids,
            "perturb_trials": args.perturb_ids,
            **({"note": args.note} if args.note else {}),
        }
        now = _now()
        self.invocation: dict[str, Any] = {
            "started": now,
            "load_start": load_average(),
            "saved": now,
            "load_end": load_average(),
            "machine": machine_lines(),
        }
        self.result["invocations"].append(self.invocation)

    def save(self, finished: bool = False) -> None:
        self.invocation.update(saved=_now(), load_end=load_average(), finished=finished)
        self.result["stage_seconds"] = main_job.stage_totals(self.out / "stages.jsonl")
        save_result(self.result, self.path)
        self.write_docs()

    def write_docs(self) -> None:
        if not self.args.no_doc:
            started = self.result["invocations"][0]["started"]
            write_section(f"robustness_{self.bench_id}", f"{TITLE} ({started})", render(self.result))

    def policy_dir(self, spec: PolicySpec) -> Path:
        return self.out / "policies" / spec.name

    def ensure_policy(self, spec: PolicySpec, dataset: Path, cache: Path) -> Path:
        """Train (resumes) and export the policy unless the result file and its export say it is done."""
        root = self.policy_dir(spec)
        policy = root / "policy"
        record = policy_record(self.result, spec)
        if record.get("train") and (policy / "config.json").exists():
            return policy
        job = job_args(self.args, spec.lam, spec.seed)
        main_job.train_policy(job, dataset, cache, root / "train", self.stages, name=f"train {spec.name}")
        metrics = [json.loads(x) for x in (root / "train" / "metrics.jsonl").read_text().splitlines() if x]
        last = [m for m in metrics if "loss_action" in m][-1]
        record["train"] = {
            "seconds": main_job.stage_totals(self.out / "stages.jsonl").get(f"train {spec.name}"),
            "final_loss_action": last["loss_action"],
            "final_loss_wm": last.get("loss_wm"),
        }
        self.stages.run(
            f"export {spec.name}",
            main_job.py("-m", "train.export", str(root / "train" / "checkpoints"), "--out", str(policy)),
        )
        self.save()
        return policy

    def run_chunk(self, spec: PolicySpec, chunk: Chunk, dataset: Path, cache: Path) -> None:
        record = policy_record(self.result, spec)
        if chunk.key in record["chunks"]:
            return
        policy = self.ensure_policy(spec, dataset, cache)
        eval_dir = self.policy_dir(spec) / "eval"
        name = f"eval {spec.name} {chunk.key}"
        cmd = main_job.py(
            "sim_eval/run.py",
            *("--policy", f"checkpoint:{policy}", "--suite", main_job.SUITE, "--tasks", str(self.args.task)),
            *("--workers", str(self.args.workers), "--trials", trials_argument(chunk.trials)),
            *("--out", str(eval_dir)),
            *(["--perturb", chunk.condition] if chunk.condition != CLEAN else []),
            *(["--max-steps", str(self.args.max_steps)] if self.args.max_steps else []),
        )
        self.stages.run(name, cmd)
        from sim_eval.report import RESULTS_FILE, read_results

        settings = json.loads((eval_dir / "settings.json").read_text())
        check_policy_sha(self.result, self.path, spec, settings["checkpoint_sha256"])
        episodes = [
            e
            for e in read_results(eval_dir / RESULTS_FILE)
            if e["suite"] == main_job.SUITE and int(e["task_id"]) == self.args.task
        ]
        try:
            record["chunks"][chunk.key] = chunk_record(
                chunk, episodes, main_job.stage_totals(self.out / "stages.jsonl").get(name), self.args.workers
            )
        except ValueError as e:
            raise SystemExit(f"{eval_dir / RESULTS_FILE}: {e}") from None
        self.save()

    def run_probe(self, spec: PolicySpec, dataset: Path, cache: Path) -> None:
        record = policy_record(self.result, spec)
        if record.get("probe") or not self.args.probe_episodes or spec.lam <= 0:
            return
        policy = self.ensure_policy(spec, dataset, cache)
        out_json = self.policy_dir(spec) / "probe.json"
        name = f"probe {spec.name}"
        cmd = main_job.py(
            "benchmarks/bench_geometry_probe.py",
            *("--collected", str(self.out / "data" / "collected"), "--policy", str(policy)),
            *("--out", str(self.out / "probe"), "--episodes", str(self.args.probe_episodes)),
            *("--held-out", str(self.args.probe_held_out), "--every", str(self.args.probe_every)),
            *(
                "--decoder-steps",
                str(self.args.probe_decoder_steps),
                "--no-doc",
                "--result-json",
                str(out_json),
            ),
        )
        if spec.encoder == "geometry-trained":
            cmd += ["--checkpoint", str(self.args.encoder_checkpoint)]
            cmd += ["--config", self.args.encoder_config] if self.args.encoder_config else []
        self.stages.run(name, cmd)
        probe = json.loads(out_json.read_text())
        record["probe"] = {
            "overall": probe["overall"],
            "train_fit": probe["train_fit"],
            "encoder": probe["encoder"],
            "seconds": main_job.stage_totals(self.out / "stages.jsonl").get(name),
        }
        self.save()

    def trained_cache(self, job: main_job.MainJobOptions, dataset: Path, sha256: str) -> Path:
        """`pipeline cache-vggt --checkpoint` with the main job's cache options; the cache whose descriptor
        names this checkpoint."""
        cmd = main_job.py(
            *("-m", "pipeline.cli", "cache-vggt", str(dataset), "--target-view", "wrist"),
            *("--resolution", str(job.cache_resolution), "--dtype", "bf16"),
            *("--checkpoint", str(self.args.encoder_checkpoint)),
            *(["--config", self.args.encoder_config] if self.args.encoder_config else []),
        )
        self.stages.run("cache trained", cmd)
        for path in sorted((dataset / "caches").iterdir()):
            descriptor = path / "cache.json"
            if descriptor.exists():
                d = json.loads(descriptor.read_text())
                if d.get("checkpoint_sha256") == sha256 and d.get("resolution") == job.cache_resolution:
                    return path
        raise SystemExit(f"{dataset / 'caches'}: no cache of checkpoint sha256 {sha256} after cache-vggt")

    def run(self) -> dict[str, Any]:
        args = self.args
        job = job_args(args)
        merge_fingerprint(self.result, self.path, static_fingerprint(args, job))
        checkpoint_sha = None
        if args.encoder_checkpoint:
            if not Path(args.encoder_checkpoint).is_file():
                raise BadInput(f"--encoder-checkpoint {args.encoder_checkpoint}: no such file")
            checkpoint_sha = sha256_file(args.encoder_checkpoint)
        set_encoder_checkpoint(self.result, self.path, checkpoint_sha)
        self.save()  # the section appears at once, every cell pending
        dataset, random_cache = main_job.prepare_data(job, self.out / "data", self.stages)
        caches = {"random-init": random_cache}
        if checkpoint_sha:
            caches["geometry-trained"] = self.trained_cache(job, dataset, checkpoint_sha)
        for encoder, cache in caches.items():
            descriptor = json.loads((cache / "cache.json").read_text())
            merge_fingerprint(self.result, self.path, {"demos": descriptor["dataset_fingerprint"]})
            self.result["encoders"][encoder] = {
                "cache": cache.name,
                "weights_sha256": descriptor["checkpoint_sha256"],
                "note": descriptor.get("encoder_note"),
            }
        self.save()
        specs = [s for s in plan_policies(args.lambda_values, args.seed_values) if s.encoder in caches]
        # 1. every training; 2. the paired chunks (clean + every dimension on the same init states); 3. the
        # probes; 4. the rest of the clean states: an interrupted run has the comparisons first
        for spec in specs:
            self.ensure_policy(spec, dataset, caches[spec.encoder])
        for spec in specs:
            for chunk in args.paired:
                self.run_chunk(spec, chunk, dataset, caches[spec.encoder])
        for spec in specs:
            self.run_probe(spec, dataset, caches[spec.encoder])
        for spec in specs:
            for chunk in args.rest:
                self.run_chunk(spec, chunk, dataset, caches[spec.encoder])
        self.save(finished=True)
        return self.result


def _now() -> str:
    return datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    out = Path(args.out)
    if args.render_only and not (out / "bench_id.txt").exists():
        raise BadInput(f"--render-only: {out} holds no benchmark run (no bench_id.txt)")
    out.mkdir(parents=True, exist_ok=True)
    with OutputLock(out / LOCK_FILE, f"benchmark output {out}", "choose another --out"):
        bench = Bench(args)
        if args.render_only:
            bench.write_docs()
            return bench.result
        result = bench.run()
    print(f"result file: {bench.path}")
    return result


if __name__ == "__main__":
    sys.exit(run_entry(main))
