"""results.md from a results dict: the paper's tables in form, from what was measured.

`render_markdown(results)` is a pure function; `write_report(results, out_dir)` writes results.md and
the figures (`expres.clients.runner.figures`) next to it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from expres.clients.runner import stats
from expres.clients.runner.config import OOD_DOMAIN, SPLITS, TASK_LABELS, unsteered
from expres.clients.runner.figures import write_figures
from expres.clients.runner.labels import SPLIT_SHORT, label

SPLIT_TITLES = {
    "in_distribution": "In-Distribution Tasks (target domain)",
    "ood": "Out-of-Distribution Tasks (paired OOD domain)",
    "source": "Source domain (forgetting: the pre-training environment)",
}


def _task_row_label(task: str, split: str) -> str:
    names = TASK_LABELS.get(task)
    if names is None:
        return task
    if split == "in_distribution":
        return names[0]
    if split == "ood":
        return names[1]
    return f"{names[0]} (source)"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def _bold_best(cells: list[str], rates: list[float | None]) -> list[str]:
    known = [r for r in rates if r is not None]
    if not known:
        return cells
    best = max(known)
    return [f"**{c}**" if r is not None and r == best else c for c, r in zip(cells, rates, strict=True)]


def counts_table(results: Mapping[str, Any], split: str) -> list[str]:
    """Paper Table 3 in form: per task x/N for every model (summed over seeds), total and rate."""
    rollouts = [r for r in results.get("rollouts", []) if r["split"] == split]
    models = [m for m in stats.models_of(results) if stats.select(rollouts, model=m)]
    if not models:
        return []
    header = ["Task", "Trials", *(label(m) for m in models)]
    rows: list[list[str]] = []
    for task in stats.tasks_of(results):
        per_model = [stats.count(stats.select(rollouts, model=m, task=task)) for m in models]
        if not any(c.trials for c in per_model):
            continue
        trials = max(c.trials for c in per_model)
        cells = _bold_best([c.fraction() for c in per_model], [c.rate for c in per_model])
        rows.append([_task_row_label(task, split), str(trials), *cells])
    totals = [stats.count(stats.select(rollouts, model=m)) for m in models]
    rates = [c.rate for c in totals]
    rows.append(
        ["**Total**", str(max(c.trials for c in totals)), *_bold_best([c.fraction() for c in totals], rates)]
    )
    rate_cells = ["—" if r is None else f"{100 * r:.1f}%" for r in rates]
    rows.append(["**Success rate**", "", *_bold_best(rate_cells, rates)])
    return [f"**{SPLIT_TITLES[split]}**", "", *_table(header, rows), ""]


def summary_table(results: Mapping[str, Any]) -> list[str]:
    """The LIBERO-style summary: per model, success rate (%) per split, mean ± SE over seeds."""
    models = stats.models_of(results)
    splits = [s for s in SPLITS if any(r["split"] == s for r in results.get("rollouts", []))]
    header = ["Method", *(SPLIT_SHORT[s] for s in splits), "Avg."]
    summaries = {m: [stats.split_summary(results, m, s) for s in splits] for m in models}
    averages = {m: stats.average_summary(results, m, splits) for m in models}
    columns: list[list[str]] = []
    for index in range(len(splits)):
        cells = [summaries[m][index].percent() for m in models]
        columns.append(_bold_best(cells, [summaries[m][index].mean for m in models]))
    average_cells = _bold_best([averages[m].percent() for m in models], [averages[m].mean for m in models])
    rows = [[label(m), *(col[i] for col in columns), average_cells[i]] for i, m in enumerate(models)]
    return _table(header, rows) + [""]


def sweep_table(results: Mapping[str, Any]) -> list[str]:
    sweep = results.get("config", {}).get("sweep")
    if not sweep:
        return []
    models = [m for m in stats.models_of(results) if m.startswith(f"{sweep}=")]
    rows = []
    for model in models:
        value = model.split("=", 1)[1]
        cells = [stats.split_summary(results, model, s).percent() for s in ("in_distribution", "ood")]
        average = stats.average_summary(results, model, ("in_distribution", "ood")).percent()
        rows.append([value, *cells, average])
    symbol = "β (THCL threshold)" if sweep == "beta" else "k (retrieved per buffer)"
    return _table([symbol, "In-dist", "OOD", "Avg."], rows) + [""]


def adaptation_table(results: Mapping[str, Any]) -> list[str]:
    adaptations = results.get("adaptations", [])
    if not adaptations:
        return []
    models = [m for m in stats.models_of(results) if any(a["model"] == m for a in adaptations)]
    rows = []
    for model in models:
        own = [a for a in adaptations if a["model"] == model]
        gates = [a.get("gate_passed") for a in own]
        passed = sum(g is True for g in gates)
        rows.append(
            [
                label(model),
                stats.adaptation_summary(results, model, "wall_time_s").plain(1, " s"),
                stats.adaptation_summary(results, model, "client_wall_time_s").plain(1, " s"),
                stats.adaptation_summary(results, model, "triplet_fraction").percent(),
                stats.adaptation_summary(results, model, "train_examples").plain(0),
                f"{passed}/{len(gates)}",
            ]
        )
    header = [
        "Method",
        "Training wall time",
        "Queued → done",
        "Triplet-branch batches",
        "Training anchors",
        "Gate passed",
    ]
    return _table(header, rows) + [""]


def retrieval_table(results: Mapping[str, Any]) -> list[str]:
    if not results.get("retrieval"):
        return []
    rows = []
    for split in ("in_distribution", "ood"):
        if not any(r["split"] == split for r in results["retrieval"]):
            continue
        rows.append(
            [
                SPLIT_SHORT[split],
                stats.retrieval_summary(results, split, "mean_topk_similarity").plain(3),
                stats.retrieval_summary(results, split, "random_similarity").plain(3),
                stats.retrieval_summary(results, split, "same_task_fraction").percent(),
                str(sum(int(r.get("queries", 0)) for r in results["retrieval"] if r["split"] == split)),
            ]
        )
    header = ["Queries", "Mean top-5 similarity", "Random sampling", "Same task (top-5)", "Query frames"]
    return _table(header, rows) + [""]


def storage_table(results: Mapping[str, Any]) -> list[str]:
    if not results.get("memory"):
        return []
    stored = stats.memory_summary(results, "bytes_per_experience")
    raw = stats.memory_summary(results, "raw_bytes_per_experience")
    ratio = stats.memory_summary(results, "compression_ratio")
    embedding_ratio = stats.memory_summary(results, "embedding_compression_ratio")
    rows = [[stored.plain(0, " B"), raw.plain(0, " B"), ratio.plain(1, ":1"), embedding_ratio.plain(1, ":1")]]
    return _table(["Stored per experience", "Raw image + actions", "Ratio", "Image vs embedding"], rows) + [
        ""
    ]


def protocol_section(results: Mapping[str, Any]) -> list[str]:
    config = results.get("config", {})
    counts = config.get("counts", {})
    seeds = config.get("seeds", len(stats.seeds_of(results)))
    pairing = ", ".join(
        f"{task} → {domain}" for task, domain in OOD_DOMAIN.items() if task in config.get("tasks", OOD_DOMAIN)
    )
    lines = [
        "## Protocol",
        "",
        f"- Command: `{results.get('command', '?')}`",
        f"- Machine: {results.get('machine', {}).get('description', '?')}",
        f"- Duration: {_duration(results.get('duration_s'))} (preset `{config.get('preset', '?')}`, {seeds} seed(s))",
        f"- Step 0, memory: {counts.get('source_demos_per_task', '?')} source-domain expert demonstrations per task.",
        f"- Step 2, data: {counts.get('target_demos', '?')} target-domain expert demonstrations over the tasks, "
        f"and {counts.get('attempts_per_task', '?')} base-policy attempts per task reported as outcomes.",
        f"- Evaluation per task and seed: {counts.get('eval_in_distribution', '?')} in-distribution (target), "
        f"{counts.get('eval_ood', '?')} OOD, {counts.get('eval_source', '?')} source episodes; OOD pairing: {pairing}.",
        f"- Receding horizon: {_horizon(config.get('replan_every', '?'))}; t_max = 100 control steps.",
        "- Evaluations go through the inference service with `record: false`, so they leave the memory "
        "untouched: every method adapts from the same memory. Evaluation seeds are disjoint from "
        "demonstration, attempt and probe seeds (`clients/src/expres/clients/runner/seeds.py`).",
        _routing_line(config.get("routing")),
    ]
    if config.get("steer"):
        settings = ", ".join(f"{k} {v:g}" for k, v in sorted(config.get("steering", {}).items()))
        lines.append(
            f"- Steering: {', '.join(label(m) for m in config['steer'])} evaluated once more with "
            + (
                "steering as the service's `auto` mode decides (a site the base serves and whose last "
                "reported outcomes succeeded below its threshold is steered; one its adapter serves is not)"
                if config.get("steering_mode") == "auto"
                else "every query steered"
            )
            + " by the site's nearest stored successes of the same command (after the site's "
            "demonstrations and attempts are stored; `+ steering` rows); settings: "
            + (settings or "the service's defaults")
            + ". Every other evaluation asks for no steering."
        )
    if config.get("online_cycles"):
        # Reports written before `online_anchors` existed trained on the round's data alone.
        data = (
            "every episode stored at the site so far (demonstrations and all rounds' attempts)"
            if config.get("online_anchors", "cycle") == "site"
            else "that round's data (earlier rounds through retrieval and replay only)"
        )
        canary = config.get("online_promotion") == "canary"
        lines.append(
            f"- Online loop: {config['online_cycles']} adaptation cycles per method, each after a round of "
            f"{counts.get('attempts_per_task', '?')} attempts per task in target (one more round measures the "
            f"last adapter); an adaptation runs when the service's trigger rule holds, on {data}, "
            + (
                "and when the gate passes it goes on canary: the next round's attempts are split between "
                "it and the incumbent by the service, the round goes on until their outcomes decide "
                "(promote, roll back, or keep the incumbent at the rule's cap), and what the site serves "
                "then is evaluated."
                if canary
                else "and serves the next round when the gate passes."
            )
            + (
                f" The serving policy also runs {counts.get('eval_in_distribution', '?')} episodes per "
                "task on the same target layouts every round (the evaluation plan's in-distribution "
                "layouts), stored nowhere."
                if results.get("online_evaluations")
                else ""
            )
        )
    if config.get("takeover_after") or config.get("takeover_drift"):
        takeovers = results.get("takeovers", [])
        when = []
        if config.get("takeover_after"):
            when.append(f"is not finished within {config['takeover_after']} control steps")
        if config.get("takeover_drift"):
            when.append(
                f"has moved against the expert's direction or gripper {config['takeover_drift']} steps in a row"
            )
        lines.append(
            f"- Operator: a stored attempt at the site is ended (a failure of the robot) once the robot "
            f"{' or '.join(when)}, and the scripted expert drives on from that state; a completed "
            "takeover is stored as a demonstration "
            f"({sum(bool(t.get('success')) for t in takeovers)} of {len(takeovers)} takeovers completed)."
        )
    preset = config.get("adaptation_preset", "paper (before presets existed)")
    plan = config.get("seed_plan", "evaluation")
    lines.append(
        f"- Adaptation preset: `{preset}`; seed plan: `{plan}`"
        + (" (tuning layouts, disjoint from the reported ones)" if plan == "validation" else "")
        + f"; one demonstration frame in {config.get('demo_frame_every', 4)} posted."
    )
    overrides = config.get("overrides") or {}
    if overrides:
        lines.append(f"- Adaptation overrides for every job: `{overrides}`")
    for model, settings in (config.get("variants") or {}).items():
        lines.append(f"- {label(model)}: `{model.partition('@')[0]}` with `{settings}` on top")
    domains = results.get("domains")
    if domains:  # reports before domains were versioned measured every preset's version 1
        lines.append("- Domains: " + ", ".join(f"`{label}`" for label in domains.values()))
    return lines + [""]


def _duration(seconds: Any) -> str:
    if not isinstance(seconds, int | float):
        return "?"
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes} min {secs:02d} s"


def online_table(results: Mapping[str, Any]) -> list[str]:
    """The online loop: per round, the serving policy on the fixed evaluation layouts (when measured)
    and the robot's own attempts; then what each adaptation did."""
    methods = stats.online_methods(results)
    if not methods:
        return []
    lines: list[str] = []
    tables = [("online_attempts", "Round's own attempts in target")]
    if results.get("online_evaluations"):
        tables.insert(0, ("online_evaluations", "Fixed evaluation layouts in target"))
    if results.get("online_steered_evaluations"):
        tables.insert(
            1,
            (
                "online_steered_evaluations",
                "Fixed evaluation layouts in target, steered by the site's stored successes",
            ),
        )
    for of, title in tables:
        lines += [f"**{title}**", ""]
        curves = {m: stats.online_curve(results, m, of) for m in methods}
        rounds = sorted({cycle for curve in curves.values() for cycle, _, _ in curve})
        rows = []
        for cycle in rounds:
            cells = [f"{cycle}" + (" (base)" if cycle == 0 else f" (after {cycle} cycle(s))")]
            for method in methods:
                point = next(((m, c) for k, m, c in curves[method] if k == cycle), None)
                cells.append("—" if point is None else f"{point[0].percent()} ({point[1].fraction()})")
            rows.append(cells)
        lines += _table(["Round", *(label(m) for m in methods)], rows)
        if lines and lines[-1] != "":
            lines.append("")
    adaptations = results.get("online_adaptations", [])
    for method in methods:
        mine = [a for a in adaptations if a.get("model") == method]
        fired = sum(bool(a.get("fired")) for a in mine)
        passed = sum(a.get("gate_passed") is True for a in mine)
        canaries = [
            c for c in results.get("online_canaries", []) if c.get("online", "").endswith(f"/{method}")
        ]
        decided = ", ".join(
            f"seed {c['seed']} round {c['cycle']}: {c.get('decision')} ({_arms(c)})"
            for c in sorted(canaries, key=lambda c: (c["seed"], c["cycle"]))
        )
        lines.append(
            f"- {label(method)}: trigger fired {fired} of {len(mine)} times; gate passed {passed} of {fired}"
            + (f"; canaries: {decided}." if canaries else ".")
        )
        takeovers = [t for t in results.get("takeovers", []) if t.get("online", "").endswith(f"/{method}")]
        if takeovers:
            completed: dict[int, list[bool]] = {}
            for takeover in takeovers:
                completed.setdefault(takeover["cycle"], []).append(bool(takeover.get("success")))
            per_round = ", ".join(
                f"round {cycle}: {sum(done)}/{len(done)}" for cycle, done in sorted(completed.items())
            )
            lines.append(f"  Operator takeovers, completed/taken over (all seeds): {per_round}.")
    return [*lines, ""]


def _arms(canary: Mapping[str, Any]) -> str:
    """Candidate and incumbent successes/episodes of a decided canary."""
    c, i = canary.get("candidate_arm") or {}, canary.get("incumbent_arm") or {}
    return f"candidate {c.get('successes', 0)}/{c.get('episodes', 0)}, incumbent {i.get('successes', 0)}/{i.get('episodes', 0)}"


def _horizon(replan_every: Any) -> str:
    if replan_every == "ensemble":
        return (
            "a query at every step, each step's action the weighted mean of every chunk's prediction for it"
        )
    if replan_every == "server":
        return "re-query after as many steps as each answer's `execute_steps` says (the checkpoint's)"
    return f"re-query every {replan_every} steps"


def _routing_line(routing: Any) -> str:
    if routing == "global":
        return (
            "- Routing: global. Every query names the site `target`, so each adapter serves every "
            "evaluated episode, source and OOD included (one shared adapter)."
        )
    if routing == "routed":
        return (
            "- Routing: routed. Each adapter belongs to the site `target`; evaluation episodes name no "
            "site, and the memory routes each at its first query (its nearest experiences vote); the "
            "base serves a site without an adapter."
        )
    return "- Routing: one shared adapter served every episode (before adapters per site)."


def routing_table(results: Mapping[str, Any]) -> list[str]:
    """Per evaluated model and split: the share of episodes its site's adapter served, the base served,
    and how they were routed. `right` counts what a perfect router does: the adapter on `target`, the
    base on `source` (OOD episodes have no right answer: this says where they go)."""
    rollouts = [
        r for r in results.get("rollouts", []) + results.get("online_evaluations", []) if "route" in r
    ]
    if not rollouts:
        return []
    rows: list[list[str]] = []
    keyed: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in rollouts:
        # Online rounds: one row per method over every seed and round.
        model = r.get("model") or f"online {str(r.get('online', '?')).rsplit('/', 1)[-1]}"
        keyed.setdefault((str(model), str(r.get("split", "in_distribution"))), []).append(r)
    for (model, split), units in sorted(
        keyed.items(), key=lambda item: (item[0][0], SPLITS.index(item[0][1]))
    ):
        n = len(units)
        adapter = sum(1 for u in units if u.get("served_adapter_id") is not None)
        routed = sum(1 for u in units if u.get("route") == "routed")
        fallback = sum(1 for u in units if u.get("route") == "fallback")
        if model.startswith("online "):  # what serves after a canary may be the base: right is the site
            right: int | None = sum(1 for u in units if u.get("route_site") == "target")
        elif unsteered(model) == "base":  # no adapter to route to: every episode is served right
            right = n
        else:
            right = {"in_distribution": adapter, "source": n - adapter}.get(split)
        by_site: dict[str, int] = {}
        for u in units:
            site = u.get("route_site") or "(none)"
            by_site[site] = by_site.get(site, 0) + 1
        sites = ", ".join(f"{site} {count}" for site, count in sorted(by_site.items()))
        rows.append(
            [
                label(model),
                SPLIT_SHORT.get(split, split),
                str(n),
                f"{adapter}/{n}",
                f"{n - adapter}/{n}",
                "—" if right is None else f"{100 * right / n:.1f}%",
                f"{routed}/{n}",
                f"{fallback}/{n}",
                sites,
            ]
        )
    header = [
        "Model",
        "Split",
        "Episodes",
        "Adapter served",
        "Base served",
        "Right",
        "Routed",
        "Fallback",
        "Site chosen",
    ]
    note = [
        "",
        "The site each episode was routed to (`Site chosen`) is the one its first frame's nearest "
        "stored experiences voted for. While no site has an adapter (the base's evaluation) the memory "
        "is not asked and every episode falls back to the base, which is right: there is nothing else "
        "to serve.",
    ]
    return _table(header, rows) + note + [""]


def render_markdown(results: Mapping[str, Any], figures: Sequence[str] = ()) -> str:
    lines = [f"# ExpReS experiment `{results.get('run_id', '?')}`", ""]
    lines += [
        "Success counts and rates as measured in the MuJoCo Franka tabletop, through the running "
        "services over HTTP. Counts are summed over seeds; rates in the summary are means over "
        "seeds ± standard error.",
        "",
    ]
    if results.get("rollouts"):  # an online-loop run evaluates nothing outside its rounds
        lines += ["## Physical-robot-style table (paper Table 3 form)", ""]
        for split in SPLITS:
            lines += counts_table(results, split)
        lines += ["## Per-method summary (LIBERO-table form, % success, mean ± SE over seeds)", ""]
        lines += summary_table(results)
    sweep = sweep_table(results)
    if sweep:
        lines += ["## Sensitivity (paper Table 2 form)", "", *sweep]
    for title, part in (
        ("## Online loop (paper 4.5): success per round, % mean ± SE over seeds", online_table(results)),
        (
            f"## Routing ({results.get('config', {}).get('routing', 'routed')}): which adapter served each evaluated episode",
            routing_table(results),
        ),
        ("## Adaptation", adaptation_table(results)),
        ("## Retrieval quality", retrieval_table(results)),
        ("## Storage", storage_table(results)),
    ):
        if part:
            lines += [title, "", *part]
    if figures:
        lines += ["## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in figures] + [""]
    videos = results.get("videos", [])
    if videos:
        lines += ["Rollout videos (not in git): " + ", ".join(f"`{v}`" for v in videos), ""]
    notes = results.get("notes", [])
    if notes:
        lines += ["## Notes", "", *(f"- {n}" for n in notes), ""]
    lines += protocol_section(results)
    return "\n".join(lines).rstrip() + "\n"


def write_report(results: Mapping[str, Any], out_dir: Path) -> list[Path]:
    """results.md and the figures in `out_dir`; returns the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = write_figures(results, out_dir)
    markdown = render_markdown(results, [f.name for f in figures])
    target = out_dir / "results.md"
    target.write_text(markdown, encoding="utf-8")
    return [target, *figures]
