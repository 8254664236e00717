"""Mutation check of the wiring: apply one-line mis-wirings to `model/` (and the loader's sampler in
`pipeline/loader.py`), run the tests that cover each, list survivors.

    bash scripts/mutants.sh                       # every mutation below, report on stdout
    bash scripts/mutants.sh --only wm_target_p_t  # some of them
    bash scripts/mutants.sh --report docs/mutants.md

Each mutation replaces one exact line fragment (it must occur exactly once in its file, or the list is stale
and the run stops) and names the test files run against it (the model tests by default). The mutated tree is
a temporary copy of the repository (tracked + untracked-not-ignored files), never the working tree; the
copy's `model/` and `pipeline/` are imported first (PYTHONPATH), which the script checks. A mutation is KILLED
when its tests fail (pytest exit 1) and SURVIVES when they pass; an unmutated baseline of every test file the
chosen mutations name must pass first. Exit status 1 when any mutation survives.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.exitcodes import BAD_INPUT  # noqa: E402
from common.typed_cli import parse  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TESTS = (  # the composed-model wiring tests first: most mutants die there within seconds
    "tests/test_model_wiring.py",
    "tests/test_model_gwm_vla.py",
    "tests/test_model_regularisers.py",
    "tests/test_model_world_model.py",
    "tests/test_model_action_head.py",
    "tests/test_model_vlm.py",
)


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str
    old: str
    new: str
    what: str
    tests: tuple[str, ...] = TESTS  # the test files run against it


MUTATIONS = (
    # --- the composition (model/gwm_vla.py) ---
    Mutation(
        "wm_target_p_t",
        "model/gwm_vla.py",
        "world_model_loss(pred, patches[:, 1:],",
        "world_model_loss(pred, patches[:, :steps],",
        "world-model target is p_t instead of p_{t+1}",
    ),
    Mutation(
        "wm_input_p_t_plus_1",
        "model/gwm_vla.py",
        "self.world_model(latent, registers, patches[:, :steps])",
        "self.world_model(latent, registers, patches[:, 1:])",
        "p_{t+1} fed to the world model (it sees its own target)",
    ),
    Mutation(
        "latent_groups_reversed",
        "model/gwm_vla.py",
        "        return latent, cond\n",
        "        return latent.flip(1), cond\n",
        "latent-action groups reversed relative to p_t",
    ),
    Mutation(
        "head_sees_A0_only",
        "model/gwm_vla.py",
        "cond = hidden[:, :num_latent] if",
        "cond = hidden[:, : cfg.queries_per_step] if",
        "the action head is conditioned on A_0 only",
    ),
    Mutation(
        "head_ignores_state_train",
        "model/gwm_vla.py",
        "self.action_head.loss(actions, is_pad, cond, state)",
        "self.action_head.loss(actions, is_pad, cond, torch.zeros_like(state))",
        "the head's training loss ignores s_0",
    ),
    Mutation(
        "head_ignores_state_predict",
        "model/gwm_vla.py",
        "return self.action_head.sample(cond, state,",
        "return self.action_head.sample(cond, 0 * state,",
        "predict_action_chunk ignores s_0",
    ),
    Mutation(
        "lambda_hard_coded",
        "model/gwm_vla.py",
        "loss = loss + cfg.wm_loss_weight * loss_wm",
        "loss = loss + 0.1 * loss_wm",
        "lambda hard-coded: the config value is ignored",
    ),
    Mutation(
        "lambda_one_in_loss",
        "model/gwm_vla.py",
        "loss = loss + cfg.wm_loss_weight * loss_wm",
        "loss = loss + loss_wm",
        "lambda = 1 in the loss",
    ),
    Mutation(
        "wm_is_pad_ignored",
        "model/gwm_vla.py",
        'valid_steps(wm["is_pad"].bool())',
        'valid_steps(torch.zeros_like(wm["is_pad"]).bool())',
        "wm.is_pad ignored",
    ),
    Mutation(
        "state_dropout_at_eval",
        "model/gwm_vla.py",
        "if self.training and cfg.state_dropout > 0:",
        "if cfg.state_dropout > 0:",
        "state dropout also at deployment",
    ),
    Mutation(
        "image_shift_at_eval",
        "model/gwm_vla.py",
        "if self.training and cfg.image_shift > 0:",
        "if cfg.image_shift > 0:",
        "image shift also at deployment",
    ),
    Mutation(
        "predict_not_unnormalised",
        "model/gwm_vla.py",
        "return self.normalizer.unnormalize_action(chunk)[0]",
        "return chunk[0]",
        "predict_action_chunk returns normalised actions",
    ),
    Mutation(
        "mixed_prob_inverted",
        "model/gwm_vla.py",
        "< self.cfg.mixed_wrist_prob",
        "> self.cfg.mixed_wrist_prob",
        "mixed target view: the wrist probability inverted",
    ),
    Mutation(
        "lambda_zero_still_trains_wm",
        "model/gwm_vla.py",
        "if cfg.wm_loss_weight > 0:\n                loss_wm",
        "if True:\n                loss_wm",
        "lambda = 0 still back-propagates L_wm",
    ),
    # --- the processor (model/processor.py) ---
    Mutation(
        "actions_not_normalised",
        "model/processor.py",
        "return self.normalizer.normalize_action(action), is_pad",
        "return action.float(), is_pad",
        "training actions not normalised (predict still un-normalises)",
    ),
    Mutation(
        "state_not_normalised",
        "model/processor.py",
        "return self.normalizer.normalize_state(torch.as_tensor(batch[STATE_KEY]).to(device))",
        "return torch.as_tensor(batch[STATE_KEY]).to(device).float()",
        "state not normalised",
    ),
    Mutation(
        "lambda_default_one",
        "model/configs.py",
        "wm_loss_weight: float = 0.1",
        "wm_loss_weight: float = 1.0",
        "the default lambda changed to 1.0",
    ),
    # --- the world model (model/world_model.py) ---
    Mutation(
        "per_token_causal_mask",
        "model/world_model.py",
        "step = torch.arange(num_steps * tokens_per_step, device=device) // tokens_per_step",
        "step = torch.arange(num_steps * tokens_per_step, device=device)",
        "per-token causal mask instead of block-causal",
    ),
    Mutation(
        "anti_causal_mask",
        "model/world_model.py",
        "return step[:, None] >= step[None, :]",
        "return step[:, None] <= step[None, :]",
        "steps see the future, not the past",
    ),
    Mutation(
        "wm_reads_wrong_positions",
        "model/world_model.py",
        "patch_out = x[:, :, self.tokens_per_step - num_patches :]",
        "patch_out = x[:, :, :num_patches]",
        "predictions read at the A/r positions",
    ),
    Mutation(
        "wm_no_step_embedding",
        "model/world_model.py",
        "+ self.step_pos[None, :steps, None]",
        "+ 0 * self.step_pos[None, :steps, None]",
        "no step embedding",
    ),
    Mutation(
        "wm_loss_sum_not_mean",
        "model/world_model.py",
        ".abs().mean(dim=(2, 3))",
        ".abs().sum(dim=(2, 3))",
        "L_wm summed over tokens instead of the mean",
    ),
    Mutation(
        "valid_steps_one_sided",
        "model/world_model.py",
        "return ~(is_pad[:, :-1] | is_pad[:, 1:])",
        "return ~is_pad[:, :-1]",
        "a step whose target is padding counts",
    ),
    Mutation(
        "wm_actions_dropped",
        "model/world_model.py",
        "self.action_proj(actions.to(dtype)),",
        "0 * self.action_proj(actions.to(dtype)),",
        "the world model ignores A",
    ),
    # --- the action head (model/action_head.py) ---
    Mutation(
        "interpolation_openpi_direction",
        "model/action_head.py",
        "return (1.0 - g) * noise + g * actions",
        "return g * noise + (1.0 - g) * actions",
        "u_gamma in openpi's direction",
    ),
    Mutation(
        "velocity_sign",
        "model/action_head.py",
        "return actions - noise  # [B, T, Da]",
        "return noise - actions  # [B, T, Da]",
        "target velocity sign flipped",
    ),
    Mutation(
        "euler_backwards",
        "model/action_head.py",
        "u = u + dt * velocity(u, gamma)",
        "u = u - dt * velocity(u, gamma)",
        "Euler integrates the wrong way",
    ),
    Mutation(
        "action_pad_ignored",
        "model/action_head.py",
        "valid = (~action_is_pad).float()[..., None]",
        "valid = torch.ones_like(action_is_pad).float()[..., None]",
        "padded action steps count in L_action",
    ),
    Mutation(
        "head_no_cross_attention",
        "model/action_head.py",
        "x = x + self.cross_attn(self.norm_cross(x), cond, cond, need_weights=False)[0]",
        "x = x + 0 * self.cross_attn(self.norm_cross(x), cond, cond, need_weights=False)[0]",
        "the head never reads the conditioning",
    ),
    Mutation(
        "inference_noise_scale_ignored",
        "model/action_head.py",
        "noise = noise * self.cfg.inference_noise_scale",
        "noise = noise",
        "the sampler ignores inference_noise_scale",
    ),
    Mutation(
        "beta_not_flipped",
        "model/action_head.py",
        "        return 1.0 - s  # [B]",
        "        return s  # [B]",
        "beta time sampling puts its mass at the data end",
    ),
    # --- the second set (views, statistics, cache tokens, sampler) ---
    Mutation(
        "vlm_views_reversed",
        "model/processor.py",
        "return self.builder(views, list(tasks))",
        "return self.builder(views[::-1], list(tasks))",
        "the views reversed on their way into the VLM",
    ),
    Mutation(
        "state_with_action_stats",
        "model/processor.py",
        "return (state.float() - self.state_offset.float()) / self.state_scale.float()",
        "return (state.float() - self.action_offset.float()) / self.action_scale.float()",
        "the state normalised with the action statistics",
    ),
    Mutation(
        "cache_registers_of_last_view",
        "model/vggt_omega/encode.py",
        "registers.append(view[:, :start])",
        "registers.append(tokens[:, -1, :start])",
        "the cache's camera/register tokens taken from the last view, not the target view",
        ("tests/test_vggt_omega.py",),
    ),
    Mutation(
        "sampler_epoch_not_restored",
        "pipeline/loader.py",
        'self.seed, self.epoch = state["seed"], state["epoch"]',
        'self.seed = state["seed"]',
        "WindowSampler.load_state_dict does not restore the epoch",
        ("tests/test_sampler.py",),
    ),
)


def tree_copy(dest: Path) -> None:
    """Tracked and untracked-not-ignored files of the repository into `dest`."""
    files = (
        subprocess.run(
            ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True, capture_output=True
        )
        .stdout.decode()
        .split("\0")
    )
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def run_tests(copy: Path, tests: tuple[str, ...], timeout: float) -> tuple[int, float, str]:
    """pytest -x in the copy -> (exit code, seconds, the failing test id or pytest's last line); exit -1 on
    timeout."""
    env = {**os.environ, "PYTHONPATH": str(copy), "PYTHONDONTWRITEBYTECODE": "1"}
    start = time.perf_counter()
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "pytest", "-x", "-q", "-rfE", "-p", "no:cacheprovider", *tests],
            cwd=copy,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return -1, time.perf_counter() - start, "timeout"
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    failed = [line.split()[1] for line in lines if line.startswith(("FAILED ", "ERROR "))]
    return proc.returncode, time.perf_counter() - start, failed[0] if failed else (lines[-1] if lines else "")


@dataclasses.dataclass
class MutantsOptions:
    """Break one line of the code on purpose, run the tests, see them fail (the mutations are listed in this
    script; --list prints them)."""

    only: tuple[str, ...] | None = None
    """mutation names (default: all)"""
    tests: tuple[str, ...] | None = None
    """test files run against every mutant (default: each mutation's own, the model tests for most)"""
    timeout: float = 900.0
    """seconds per mutant run"""
    report: str | None = None
    """also write the table as markdown here"""
    list: bool = False
    """list the mutations and exit"""


def main(argv: list[str] | None = None) -> int:
    args = parse(MutantsOptions, sys.argv[1:] if argv is None else argv, prog="scripts/mutants.py")
    names = {m.name for m in MUTATIONS}
    if args.list:
        for m in MUTATIONS:
            print(f"{m.name:32s} {m.path:28s} {m.what}")
        return 0
    unknown = sorted(set(args.only or []) - names)
    if unknown:
        print(f"error: unknown mutation(s) {unknown}; see --list", file=sys.stderr)
        return BAD_INPUT
    chosen = [m for m in MUTATIONS if args.only is None or m.name in args.only]
    if args.tests is not None:
        chosen = [dataclasses.replace(m, tests=tuple(args.tests)) for m in chosen]
    baseline = tuple(dict.fromkeys(t for m in chosen for t in m.tests))  # every file, in first-use order
    with tempfile.TemporaryDirectory(prefix="gwm-mutants-") as tmp:
        copy = Path(tmp)
        tree_copy(copy)
        for m in chosen:  # a stale list is an error before any test runs
            count = (copy / m.path).read_text().count(m.old)
            if count != 1:
                raise SystemExit(
                    f"mutation {m.name}: {m.old!r} occurs {count} times in {m.path} (expected 1)"
                )
        probe = subprocess.run(
            [sys.executable, "-c", "import model, pipeline; print(model.__file__); print(pipeline.__file__)"],
            cwd=copy,
            env={**os.environ, "PYTHONPATH": str(copy)},
            capture_output=True,
            text=True,
        )
        imported = probe.stdout.split()
        if len(imported) != 2 or not all(path.startswith(str(copy)) for path in imported):
            raise SystemExit(f"the copy's model/ and pipeline/ are not the ones imported ({imported!r})")
        code, seconds, tail = run_tests(copy, baseline, args.timeout)
        print(f"baseline (unmutated): exit {code} in {seconds:.0f} s: {tail}", flush=True)
        if code != 0:
            raise SystemExit("the unmutated tests do not pass; nothing to measure")
        rows = []
        for i, m in enumerate(chosen, 1):
            path = copy / m.path
            original = path.read_text()
            path.write_text(original.replace(m.old, m.new))
            try:
                code, seconds, tail = run_tests(copy, m.tests, args.timeout)
            finally:
                path.write_text(original)
            status = "killed" if code == 1 else "SURVIVED" if code == 0 else f"error (exit {code})"
            rows.append((m, status, seconds, tail))
            print(f"[{i}/{len(chosen)}] {m.name}: {status} in {seconds:.0f} s  {tail}", flush=True)
    survivors = [r for r in rows if r[1] != "killed"]
    lines = ["| mutation | file | what | result | killed by |", "|---|---|---|---|---|"]
    lines += [f"| {m.name} | {m.path} | {m.what} | {status} | {by} |" for m, status, _s, by in rows]
    lines.append(
        f"\n{len(rows) - len(survivors)} of {len(rows)} killed; survivors: "
        f"{', '.join(r[0].name for r in survivors) or 'none'}"
    )
    table = "\n".join(lines)
    print(table)
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(table + "\n")
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
