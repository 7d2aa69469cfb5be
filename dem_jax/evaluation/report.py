"""Success tables in the paper's Table I layout (per-category columns + average), markdown and JSON.

Rates are fractions in [0, 1]. Every rate carries ``ci95 = [low, high]``: the Wilson 95 % score interval
(:func:`wilson_interval`, fractions), which stays honest for few episodes and for 0 or n successes (0 of 2 is
[0, 0.658], where the binomial s.e. claims 0 ± 0); the tables print "12.5 [3.5, 36.0] (2/16)" (percent).
``stderr`` (the binomial ``sqrt(p (1 - p) / n)``) is kept in the JSON for readers of older results. A category
pools the episodes of its evaluated tasks; the average is the mean of the per-task rates (every task weighs the
same, as RoboCasa averages), with standard error ``sqrt(sum_i p_i (1 - p_i) / n_i) / T`` and the Wilson interval
of that rate over the effective episode count ``T^2 / sum_i 1 / n_i`` (the pooled count when every task ran the
same number of episodes). Categories without an evaluated task show "–".
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Collection, Mapping, Sequence


def binomial_stderr(successes: int, n: int) -> float:
    """Standard error of a success rate from ``successes`` of ``n`` episodes (ValueError for n < 1)."""
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n and n >= 1, got successes={successes}, n={n}")
    p = successes / n
    return math.sqrt(p * (1.0 - p) / n)


Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile: a two-sided 95 % interval


def wilson_interval(successes: float, n: float, z: float = Z95) -> list[float]:
    """Wilson score interval ``[low, high]`` (fractions in [0, 1]) of a success rate from ``successes`` of ``n``
    episodes (``n`` may be an effective, non-integer count), ``z``: the normal quantile (95 % by default).
    ``low`` is exactly 0 for no success and ``high`` exactly 1 for all; ValueError for n <= 0."""
    if not n > 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n and n > 0, got successes={successes}, n={n}")
    p, z2 = successes / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return [low, high]


def interval(e: Mapping) -> list[float]:
    """The ``ci95`` of a rate entry; for an entry written before intervals existed (a resumed task's saved
    ``tasks/<Task>.json``), the Wilson interval of its ``successes`` / ``episodes``."""
    ci = e.get("ci95")
    return list(ci) if ci is not None else wilson_interval(e["successes"], e["episodes"])


def _rate(successes: int, n: int) -> dict:
    return {"successes": successes, "episodes": n, "success_rate": successes / n,
            "stderr": binomial_stderr(successes, n), "ci95": wilson_interval(successes, n)}


def task_entry(task: str, category: str, success, length, slots=None) -> dict:
    """Per-task summary from per-episode ``success`` (bools) and ``length`` (control steps). With per-episode
    ``slots`` (the templated part of each episode's instruction: the drawer's fixture, the burner, the rack's
    direction; None for a task without one) it also holds ``by_slot``: {value: successes, episodes, rate, s.e., ci95}
    in order of first appearance, which shows whether a policy follows the instruction or one favourite."""
    success = [bool(s) for s in success]
    n = len(success)
    if n == 0:
        raise ValueError(f"task {task!r}: no episodes")
    if slots is not None and len(slots) != n:
        raise ValueError(f"task {task!r}: {len(slots)} slot values for {n} episodes")
    k = sum(success)
    lengths = [int(x) for x in length]
    ok = [x for x, s in zip(lengths, success) if s]
    entry = {"task": task, "category": category, **_rate(k, n), "mean_length": sum(lengths) / n,
             "mean_length_success": (sum(ok) / len(ok)) if ok else None}
    if slots is not None and any(v is not None for v in slots):
        values = list(dict.fromkeys(str(v) for v in slots))
        entry["by_slot"] = {v: _rate(sum(s for s, x in zip(success, slots) if str(x) == v),
                                     sum(str(x) == v for x in slots)) for v in values}
    return entry


def category_of(task: str, categories: Mapping[str, Sequence[str]]) -> str:
    for cat, names in categories.items():
        if task in names:
            return cat
    raise ValueError(f"task {task!r} is in no category of {sorted(categories)}")


def summarize(tasks: Mapping[str, dict], categories: Mapping[str, Sequence[str]]) -> dict:
    """``{"categories": {cat: {...}}, "average": {...}}`` from per-task entries (:func:`task_entry`)."""
    cats = {}
    for cat, names in categories.items():
        ev = [tasks[t] for t in names if t in tasks]
        if not ev:
            continue
        k, n = sum(e["successes"] for e in ev), sum(e["episodes"] for e in ev)
        cats[cat] = {**_rate(k, n), "tasks": [e["task"] for e in ev]}
    entries = list(tasks.values())
    if not entries:
        raise ValueError("no tasks to summarise")
    t = len(entries)
    rate = sum(e["success_rate"] for e in entries) / t
    se = math.sqrt(sum(e["success_rate"] * (1 - e["success_rate"]) / e["episodes"] for e in entries)) / t
    n_eff = t * t / sum(1.0 / e["episodes"] for e in entries)  # var(mean of rates) = p (1 - p) / n_eff
    avg = {"success_rate": rate, "stderr": se, "ci95": wilson_interval(rate * n_eff, n_eff), "tasks": t,
           "successes": sum(e["successes"] for e in entries), "episodes": sum(e["episodes"] for e in entries)}
    return {"categories": cats, "average": avg}


def _cell(e: dict | None, counts: bool = True) -> str:
    if e is None:
        return "–"
    lo, hi = interval(e)
    s = f"{100 * e['success_rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"
    return s + (f" ({e['successes']}/{e['episodes']})" if counts else "")


def table_markdown(results: Sequence[dict], categories: Mapping[str, Sequence[str]]) -> str:
    """Table I: one row per evaluated policy (``results`` from :func:`dem_jax.evaluation.evaluate`),
    one column per category plus the task average; cells are "success % [Wilson 95 % interval, %] (k/n)"."""
    cols = list(categories)
    head = "| Policy | " + " | ".join(cols) + " | Average |"
    lines = [head, "|" + "---|" * (len(cols) + 2)]
    for r in results:
        cells = [_cell(r["categories"].get(c)) for c in cols]
        lines.append(f"| {r['policy']} | " + " | ".join(cells) + f" | {_cell(r['average'])} |")
    return "\n".join(lines)


def tasks_markdown(result: dict) -> str:
    """Per-task table: success % [95 % interval] (k/n), mean episode length (control steps), policy latency (ms),
    control steps/s."""
    lines = ["| Task | Category | Success % | Mean length | Policy call (ms, median) | Steps/s |",
             "|---|---|---|---|---|---|"]
    for name, e in result["tasks"].items():
        lat = e.get("policy_ms_median")
        lat_s = f"{lat:.2f}" if lat is not None else "–"
        sps = e.get("steps_per_s")
        sps_s = f"{sps:.1f}" if sps is not None else "–"
        lines.append(f"| {name} | {e['category']} | {_cell(e)} | {e['mean_length']:.1f} | {lat_s} | {sps_s} |")
    return "\n".join(lines)


def slots_markdown(result: dict) -> str:
    """Success per instruction slot value of the tasks that have one ("" when none does): one row per value."""
    lines = ["| Task | Instruction slot | Success % |", "|---|---|---|"]
    for name, e in result["tasks"].items():
        lines += [f"| {name} | {v} | {_cell(r)} |" for v, r in e.get("by_slot", {}).items()]
    return "\n".join(lines) if len(lines) > 2 else ""


def to_markdown(result: dict, categories: Mapping[str, Sequence[str]], image: str | None = None,
                implemented: Collection[str] | None = None) -> str:
    """Full markdown report of one evaluation: Table I row, the tasks it covers (:func:`coverage_line`),
    per-task table (after the picture ``image``, a path relative to the report, if given), the success per
    instruction slot value (:func:`slots_markdown`), run settings and
    ``result["warnings"]`` (e.g. training data from another kitchen model)."""
    cfg = result.get("config", {})
    settings = ", ".join(f"{k}={v}" for k, v in cfg.items())
    picture = f"![success per task]({image})\n\n" if image else ""
    settings += "".join(f"\n\n**Warning:** {w}" for w in result.get("warnings", []))
    slots = slots_markdown(result)
    by_slot = f"\n## Per instruction slot\n\n{slots}\n" if slots else ""
    return (f"# Closed-loop evaluation: {result['policy']}\n\n{settings}\n\n## Table I (success %)\n\n"
            f"{table_markdown([result], categories)}\n\n{coverage_line(result, categories, implemented)}\n\n"
            f"## Per task\n\n{picture}{tasks_markdown(result)}\n{by_slot}")


def coverage_line(result: dict, categories: Mapping[str, Sequence[str]],
                  implemented: Collection[str] | None = None) -> str:
    """Which of the categories' tasks the Table I row covers, e.g. "Average over 2 of the 18 tasks; each
    category pools its evaluated tasks (drawers: OpenDrawer; buttons: TurnOnMicrowave). Not evaluated:
    OpenCabinet, ... Not implemented yet: PickPlaceSinkToCounter, ..." (the paper's average is over all 18). Without
    ``implemented`` (e.g. ``envs.TASKS``) every missing task is listed as not evaluated."""
    known = [t for names in categories.values() for t in names]
    missing = [t for t in known if t not in result["tasks"]]
    absent = [t for t in missing if implemented is not None and t not in implemented]
    skipped = [t for t in missing if t not in absent]
    pooled = "; ".join(f"{c}: {', '.join(e['tasks'])}" for c, e in result["categories"].items())
    line = (f"Average over {result['average']['tasks']} of the {len(known)} tasks; each category pools its "
            f"evaluated tasks ({pooled}).")
    line += f" Not evaluated: {', '.join(skipped)}." if skipped else ""
    return line + (f" Not implemented yet: {', '.join(absent)}." if absent else "")


def json_default(x):
    """``json.dumps(default=...)`` for numpy scalars / arrays and paths."""
    import numpy as np
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
