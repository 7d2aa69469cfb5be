"""The picture of an evaluation: success per task, grouped and coloured by category (``results.png``).

One horizontal bar per evaluated task (success %, whiskers: the Wilson 95 % interval, as in the tables), in
the order of ``categories`` (the paper's Table I columns), labelled "57.0 % (57/100)"; a dashed line marks the
task average (the mean of the task rates), labelled with its interval. Drawn with matplotlib's object API (no
pyplot state, no display, safe in threads), written atomically.
"""
from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Collection, Mapping, Sequence

from dem_jax.evaluation.report import interval, json_default, to_markdown

# one colour per category, in Table I order (matplotlib's tab10)
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
           "#bcbd22", "#17becf")


def ordered_tasks(result: dict, categories: Mapping[str, Sequence[str]]) -> list[str]:
    """The evaluated tasks of ``result``, category by category (``categories``' order), then any other."""
    tasks = result["tasks"]
    listed = [t for names in categories.values() for t in names if t in tasks]
    return listed + [t for t in tasks if t not in listed]


def success_figure(result: dict, categories: Mapping[str, Sequence[str]]):
    """A matplotlib ``Figure`` of ``result`` (from :func:`dem_jax.evaluation.evaluate`); see the module doc."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch
    tasks = ordered_tasks(result, categories)
    if not tasks:
        raise ValueError("no evaluated tasks to plot")
    cats = list(dict.fromkeys([*categories, *(result["tasks"][t]["category"] for t in tasks)]))
    colour = {c: PALETTE[i % len(PALETTE)] for i, c in enumerate(cats)}
    entries = [result["tasks"][t] for t in tasks]
    fig = Figure(figsize=(9.0, 1.2 + 0.32 * len(tasks)), dpi=110, layout="constrained")
    ax = fig.add_subplot()
    y = list(range(len(tasks)))[::-1]  # first task on top
    rates = [100 * e["success_rate"] for e in entries]
    cis = [[100 * v for v in interval(e)] for e in entries]  # percent
    err = [[max(r - lo, 0.0) for r, (lo, _) in zip(rates, cis)], [max(hi - r, 0.0) for r, (_, hi) in zip(rates, cis)]]
    ax.barh(y, rates, xerr=err, color=[colour[e["category"]] for e in entries],
            height=0.7, error_kw={"elinewidth": 1, "capsize": 2, "ecolor": "#333333"})
    for yi, e, r, (_, hi) in zip(y, entries, rates, cis):
        ax.text(hi + 1.5, yi, f"{r:.1f} % ({e['successes']}/{e['episodes']})", va="center", fontsize=7.5)
    avg = result.get("average")
    if avg:
        lo, hi = (100 * v for v in interval(avg))
        ax.axvline(100 * avg["success_rate"], color="#333333", linestyle="--", linewidth=1)
        ax.text(100 * avg["success_rate"], len(tasks) - 0.4, f" average {100 * avg['success_rate']:.1f} % "
                f"[{lo:.1f}, {hi:.1f}]", fontsize=8, va="bottom")
    ax.set_yticks(y, tasks, fontsize=8)
    ax.set_xlim(0, 122)
    ax.set_xticks(range(0, 101, 20))
    ax.set_ylim(-0.6, len(tasks) + 0.2)
    ax.set_xlabel("success (%), whiskers: Wilson 95 % interval")
    ax.grid(axis="x", alpha=0.3)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    present = [c for c in cats if any(e["category"] == c for e in entries)]
    fig.legend(handles=[Patch(color=colour[c], label=c) for c in present], loc="outside right center",
               fontsize=7.5, frameon=False, title="category", title_fontsize=8)
    episodes = sorted({e["episodes"] for e in entries})
    ax.set_title(f"{result.get('policy', 'policy')}: {len(tasks)} tasks x "
                 f"{episodes[0] if len(episodes) == 1 else f'{episodes[0]}-{episodes[-1]}'} episodes", fontsize=10)
    return fig


def write_success_plot(result: dict, path: str | Path, categories: Mapping[str, Sequence[str]]) -> Path:
    """Draw :func:`success_figure` into the PNG ``path`` (atomically: never half-written); returns it."""
    from dem_jax.data.lerobot import atomic_write_bytes
    buf = io.BytesIO()
    success_figure(result, categories).savefig(buf, format="png")
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def write_reports(result: dict, out_dir: str | Path, categories: Mapping[str, Sequence[str]],
                  implemented: Collection[str] | None = None) -> dict:
    """Write ``results.json``, ``results.png`` (success per task, :func:`write_success_plot`) and
    ``results.md`` (showing the picture) into ``out_dir``, each atomically; returns their paths."""
    from dem_jax.data.lerobot import atomic_write_text
    out = Path(out_dir)
    paths = {"json": out / "results.json", "plot": out / "results.png", "markdown": out / "results.md"}
    atomic_write_text(paths["json"], json.dumps(result, indent=1, default=json_default) + "\n")
    write_success_plot(result, paths["plot"], categories)
    atomic_write_text(paths["markdown"], to_markdown(result, categories, image=paths["plot"].name,
                                                       implemented=implemented))
    return paths
