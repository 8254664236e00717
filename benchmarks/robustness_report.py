"""The docs/benchmarks.md section of a bench_robustness result file (benchmarks/robustness_results.py): every
planned cell is listed, the ones without results as pending; the three claims are judged from what is there."""

from __future__ import annotations

from typing import Any

from benchmarks.harness import md_table
from benchmarks.robustness_results import (
    CLEAN,
    ENCODERS,
    PolicySpec,
    compare,
    condition_label,
    count,
    fmt_ratio,
    fmt_success,
    outcomes,
    plan_policies,
    pooled,
    pooled_robustness,
    robustness,
)
from sim_eval.perturbations import DIMENSIONS

TITLE = "Robustness at toy scale: encoder x lambda, clean and under LIBERO-Plus perturbations"
ENCODER_TEXT = {
    "random-init": "the embedded VGGT-Omega, random init (`pipeline cache-vggt --encoder embedded`)",
    "geometry-trained": "the VGGT-Omega of `--encoder-checkpoint` (train/pretrain_encoder.py's embedded-size "
    "encoder trained on simulator geometry)",
}


def _records(result: dict[str, Any], specs: list[PolicySpec]) -> list[dict[str, Any]]:
    return [result["policies"][s.name] for s in specs if s.name in result["policies"]]


def _cell_specs(specs: list[PolicySpec], encoder: str, lam: float) -> list[PolicySpec]:
    return [s for s in specs if s.encoder == encoder and s.lam == lam]


def policy_rows(result: dict[str, Any], specs: list[PolicySpec], labels: list[str]) -> list[list[str]]:
    paired = result["plan"]["perturb_trials"]
    rows = []
    for spec in specs:
        record = result["policies"].get(spec.name)
        clean = outcomes(record, CLEAN)
        row = [spec.encoder, f"{spec.lam:g}", str(spec.seed), fmt_success(*count(clean))]
        row.append(fmt_success(*count(clean, paired)))
        for label in labels:
            perturbed = outcomes(record, label)
            if perturbed:
                k, n = count(perturbed)
                row.append(f"{k}/{n} (ρ {fmt_ratio(robustness(perturbed, clean), True)})")
            else:
                row.append("pending")
        rows.append(row)
    return rows


def cell_rows(result: dict[str, Any], specs: list[PolicySpec], labels: list[str]) -> list[list[str]]:
    plan = result["plan"]
    rows = []
    for encoder in ENCODERS:
        for lam in plan["lambdas"]:
            cell = _cell_specs(specs, encoder, lam)
            if not cell:
                continue
            records = _records(result, cell)
            done = sum(1 for r in records if outcomes(r, CLEAN))
            row = [encoder, f"{lam:g}", f"{done}/{len(cell)}"]
            row.append(fmt_success(*pooled(records, CLEAN)))
            row.append(fmt_success(*pooled(records, CLEAN, plan["perturb_trials"])))
            for label in labels:
                k, n = pooled(records, label)
                ratio = pooled_robustness(records, label) if n else None
                row.append(fmt_success(k, n) + (f"; ρ {fmt_ratio(ratio, True)}" if n else ""))
            rows.append(row)
    return rows


def probe_rows(result: dict[str, Any], specs: list[PolicySpec]) -> list[list[str]]:
    rows = []
    for spec in specs:
        if spec.lam <= 0:
            continue  # the world model is not trained at lambda 0
        probe = result["policies"].get(spec.name, {}).get("probe")
        if not probe:
            rows.append([spec.name, "pending", "pending", "pending", "pending"])
            continue
        o = probe["overall"]
        rows.append(
            [
                spec.name,
                *[f"{o[n]['abs_rel']:.3f} / {o[n]['delta_1.25']:.3f}" for n in ("real", "pred", "copy")],
                f"{o['pred']['abs_rel'] - o['copy']['abs_rel']:+.3f}",
            ]
        )
    return rows


def claims(result: dict[str, Any], specs: list[PolicySpec], labels: list[str]) -> list[str]:
    """The three claims, each judged on what the file holds (pending where it holds nothing)."""
    plan = result["plan"]
    lines = []
    # (a) the world model's predictions decode depth better than copy-last
    for encoder in ENCODERS:
        probes = [
            result["policies"][s.name]["probe"]["overall"]
            for s in specs
            if s.encoder == encoder and s.lam > 0 and result["policies"].get(s.name, {}).get("probe")
        ]
        if not probes:
            lines.append(f"- (a) {encoder}: pending (no probe yet)")
            continue
        better = sum(p["pred"]["abs_rel"] < p["copy"]["abs_rel"] for p in probes)
        pred = sum(p["pred"]["abs_rel"] for p in probes) / len(probes)
        copy = sum(p["copy"]["abs_rel"] for p in probes) / len(probes)
        verdict = "holds" if better == len(probes) else ("fails" if better == 0 else "mixed")
        lines.append(
            f"- (a) {encoder}: world-model predictions AbsRel {pred:.3f} vs copy-last {copy:.3f} (mean of "
            f"{len(probes)} policies; lower is better), better than copy-last in {better}/{len(probes)}: "
            f"**{verdict}**"
        )
    # (b) lambda 0.1 beats 0, most of all under camera perturbations
    lam_hi, lam_lo = max(plan["lambdas"]), min(plan["lambdas"])
    camera = next((lab for lab in labels if lab.startswith("camera=")), None)
    for encoder in ENCODERS if lam_hi != lam_lo else ():
        hi = _records(result, _cell_specs(specs, encoder, lam_hi))
        lo = _records(result, _cell_specs(specs, encoder, lam_lo))
        k1, n1 = pooled(hi, CLEAN)
        k0, n0 = pooled(lo, CLEAN)
        text = (
            f"- (b) {encoder}: clean lambda {lam_hi:g} {fmt_success(k1, n1)} vs {lam_lo:g} "
            f"{fmt_success(k0, n0)}: **{compare(k1, n1, k0, n0)}**"
        )
        gains = {}
        for label in labels:
            (a, na), (b, nb) = pooled(hi, label), pooled(lo, label)
            if na and nb:
                gains[label] = a / na - b / nb
        if gains:
            best = max(gains, key=lambda lab: gains[lab])
            text += "; gain in perturbed success by dimension: " + ", ".join(
                f"{lab.split('=')[0]} {100 * g:+.0f} pp" for lab, g in gains.items()
            )
            if camera in gains:
                (a, na), (b, nb) = pooled(hi, camera), pooled(lo, camera)
                text += (
                    f"; camera {fmt_success(a, na)} vs {fmt_success(b, nb)}: **{compare(a, na, b, nb)}**, "
                    + (
                        "the largest gain of all dimensions"
                        if best == camera
                        else f"not the largest gain (that is {best.split('=')[0]})"
                    )
                )
        lines.append(text)
    if lam_hi == lam_lo:
        lines.append(f"- (b) not tested: one lambda ({lam_hi:g}) in this run")
    # (c) the geometry-trained encoder beats random-init
    trained = _records(result, [s for s in specs if s.encoder == "geometry-trained"])
    random = _records(result, [s for s in specs if s.encoder == "random-init"])
    for label in [CLEAN, *labels]:
        k1, n1 = pooled(trained, label)
        k0, n0 = pooled(random, label)
        name = "clean" if label == CLEAN else label
        lines.append(
            f"- (c) {name}: geometry-trained {fmt_success(k1, n1)} vs random-init {fmt_success(k0, n0)} "
            f"(pooled over lambda and seeds): **{compare(k1, n1, k0, n0)}**"
        )
    return lines


def timing_lines(result: dict[str, Any]) -> list[str]:
    seconds = result["stage_seconds"]
    chunks = [c for r in result["policies"].values() for c in r["chunks"].values()]
    trains = [r["train"]["seconds"] for r in result["policies"].values() if r.get("train", {}).get("seconds")]
    lines = [f"- stage wall time in all: {sum(seconds.values()) / 3600:.2f} h"]
    data = {k: seconds[k] for k in ("collect", "ingest", "verify", "cache", "cache trained") if k in seconds}
    if data:
        lines.append("- data stages (s): " + ", ".join(f"{k} {v:.0f}" for k, v in data.items()))
    if trains:
        lines.append(
            f"- training: {sum(trains) / len(trains) / 60:.1f} min per policy ({len(trains)} policies)"
        )
    episodes = sum(len(c["outcomes"]) for c in chunks)
    if episodes:
        steps = sum(c["policy_steps"] for c in chunks)
        per_worker = sum(c["episode_seconds"] for c in chunks)
        wall = sum(c["seconds"] or 0.0 for c in chunks)
        lines.append(
            f"- evaluation: {episodes} episodes, {steps / episodes:.0f} policy steps each on average; "
            f"{per_worker / episodes:.1f} s per episode per env worker ({1000 * per_worker / max(1, steps):.0f} ms "
            f"per step), {wall / episodes:.1f} s of stage wall time per episode with "
            f"{max(c['workers'] for c in chunks)} workers"
        )
    probes = [r["probe"]["seconds"] for r in result["policies"].values() if r.get("probe")]
    if probes:
        lines.append(f"- geometry probe: {sum(probes) / len(probes):.0f} s per policy")
    return lines


def render(result: dict[str, Any]) -> str:
    """The section body (markdown) of one result file."""
    plan, fp = result["plan"], result["fingerprint"]
    specs = plan_policies(plan["lambdas"], plan["seeds"])
    labels = [condition_label(d, plan["severity"]) for d in plan["dimensions"]]
    columns = [f"{DIMENSIONS[d]} ({d}={plan['severity']:g})" for d in plan["dimensions"]]
    checkpoint = result.get("encoder_checkpoint_sha256")
    invocations = [
        f"- invocation {i + 1}: started {inv['started']}, load average {inv['load_start']}; "
        f"{'finished' if inv.get('finished') else 'last saved'} {inv['saved']}, load average {inv['load_end']}"
        for i, inv in enumerate(result["invocations"])
    ]
    n_paired = len(plan["perturb_trials"])
    body = [
        f"Script: `{plan['command']}`",
        "",
        *([f"**Note**: {plan['note']}", ""] if plan.get("note") else []),
        *(result["invocations"][0]["machine"] if result["invocations"] else []),
        *invocations,
        f"- demos: {fp.get('episodes')} scripted demos of {fp.get('suite')} task {fp.get('task')} on NEW initial "
        f"states (collection seed {fp.get('collect_seed')}; never the official ones), collected once and shared "
        f"by every cell (dataset fingerprint `{str(fp.get('demos', 'pending'))[:16]}`)",
        f"- training: recipe `{fp.get('recipe')}` (resolved config sha256 `{str(fp.get('recipe_sha256'))[:16]}`), "
        f"{fp.get('steps')} steps, {fp.get('nproc')} processes x batch {fp.get('batch_size')}, lambda "
        f"{', '.join(f'{x:g}' for x in plan['lambdas'])}; seeds "
        + "; ".join(f"{e} {plan['seeds'].get(e, [])}" for e in ENCODERS),
        f"- evaluation: sim_eval on the official init states of the task: clean on {len(plan['clean_trials'])} "
        f"states; each dimension at severity {plan['severity']:g} on the {n_paired} states "
        f"{plan['perturb_trials']} (the same for every policy); ρ = perturbed / clean success on those "
        f"{n_paired} states; brackets: Wilson 95 % intervals"
        + (f"; at most {fp['max_steps']} policy steps per episode" if fp.get("max_steps") else ""),
        f"- encoders: random-init = {ENCODER_TEXT['random-init']}; geometry-trained = "
        + (
            f"{ENCODER_TEXT['geometry-trained']}, checkpoint sha256 `{checkpoint}`"
            if checkpoint
            else "**pending: no --encoder-checkpoint given yet**"
        ),
        "",
        "Per policy:",
        "",
        md_table(
            ["encoder", "lambda", "seed", "clean (all states)", f"clean ({n_paired} states)", *columns],
            policy_rows(result, specs, labels),
        ),
        "",
        "Per cell, pooled over seeds (success; ρ):",
        "",
        md_table(
            ["encoder", "lambda", "seeds done", "clean (all states)", f"clean ({n_paired} states)", *columns],
            cell_rows(result, specs, labels),
        ),
        "",
        "Geometry probe (benchmarks/bench_geometry_probe.py: frozen per-patch depth decoder on each encoder's "
        "tokens; AbsRel / δ<1.25 against the simulator's depth of t+1 on held-out demos; lower AbsRel is better):",
        "",
        md_table(
            ["policy", "real p_{t+1}", "world model p̂_{t+1}", "copy last p_t", "world model − copy (AbsRel)"],
            probe_rows(result, specs),
        ),
        "",
        "Claims:",
        "",
        *claims(result, specs, labels),
        "",
        "Stage times:",
        "",
        *timing_lines(result),
    ]
    return "\n".join(body)
