"""Table I report, Wilson intervals (and the binomial s.e. kept in the JSON), episode videos and the demo/eval seed split (no simulator)."""
import json
import math

import imageio.v2 as imageio
import jax
import numpy as np
import pytest

import envs
from dem_jax.data.video import decode_video
from dem_jax.evaluation import plot, report, seeds
from dem_jax.evaluation.video import compose_frames, title_bar, write_episode_video


def _result():
    tasks = {
        "OpenDrawer": report.task_entry("OpenDrawer", "drawers", [1, 1, 0, 1], [10, 12, 750, 14]),
        "TurnOnMicrowave": report.task_entry("TurnOnMicrowave", "buttons", [0, 0], [450, 450]),
        "NavigateKitchen": report.task_entry("NavigateKitchen", "navigation", [1, 0], [40, 450]),
    }
    return {"policy": "p", "config": {"episodes": 4}, "tasks": tasks, **report.summarize(tasks, envs.CATEGORIES),
            "totals": {}}


def test_binomial_stderr():
    assert report.binomial_stderr(3, 4) == pytest.approx(math.sqrt(0.75 * 0.25 / 4))
    assert report.binomial_stderr(0, 10) == 0.0
    with pytest.raises(ValueError):
        report.binomial_stderr(5, 4)
    with pytest.raises(ValueError):
        report.binomial_stderr(0, 0)


@pytest.mark.parametrize("k,n", [(0, 2), (2, 2), (1, 3), (3, 4), (2, 16), (0, 10), (57, 100), (999, 1000)])
def test_wilson_interval_matches_scipy(k, n):
    stats = pytest.importorskip("scipy.stats")
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert report.wilson_interval(k, n) == pytest.approx([ci.low, ci.high], abs=1e-9)


def test_wilson_interval_edges_and_cells():
    assert report.wilson_interval(0, 2) == [0.0, pytest.approx(0.6576, abs=1e-4)]  # not "0.0 ± 0.0"
    assert report.wilson_interval(5, 5)[1] == 1.0 and report.wilson_interval(0, 5)[0] == 0.0
    lo, hi = report.wilson_interval(1.5, 4.5)  # an effective (non-integer) count: between its neighbours
    assert report.wilson_interval(1, 3)[0] < lo < report.wilson_interval(2, 6)[0]
    assert report.wilson_interval(2, 6)[1] < hi < report.wilson_interval(1, 3)[1]
    for bad in [(5, 4), (0, 0), (-1, 3)]:
        with pytest.raises(ValueError):
            report.wilson_interval(*bad)
    assert report._cell(report._rate(2, 16)) == "12.5 [3.5, 36.0] (2/16)"
    assert report._cell(report._rate(0, 2)) == "0.0 [0.0, 65.8] (0/2)"
    old = {"successes": 3, "episodes": 4, "success_rate": 0.75, "stderr": 0.2165}  # a results entry without ci95
    assert report._cell(old) == "75.0 [30.1, 95.4] (3/4)"


def test_task_entry_and_summary():
    r = _result()
    e = r["tasks"]["OpenDrawer"]
    assert (e["successes"], e["episodes"], e["success_rate"]) == (3, 4, 0.75)
    assert e["mean_length"] == pytest.approx(786 / 4) and e["mean_length_success"] == pytest.approx(12.0)
    assert r["tasks"]["TurnOnMicrowave"]["mean_length_success"] is None
    assert set(r["categories"]) == {"drawers", "buttons", "navigation"}
    assert r["categories"]["buttons"]["success_rate"] == 0.0
    avg = r["average"]
    assert avg["success_rate"] == pytest.approx((0.75 + 0.0 + 0.5) / 3)  # mean of task rates, not pooled
    assert avg["stderr"] == pytest.approx(math.sqrt(0.75 * 0.25 / 4 + 0.5 * 0.5 / 2) / 3)
    n_eff = 9 / (1 / 4 + 1 / 2 + 1 / 2)  # the effective episode count of the mean of three rates
    assert avg["ci95"] == pytest.approx(report.wilson_interval(avg["success_rate"] * n_eff, n_eff))
    assert e["ci95"] == pytest.approx(report.wilson_interval(3, 4))
    assert r["categories"]["buttons"]["ci95"] == [0.0, pytest.approx(report.wilson_interval(0, 2)[1])]
    same = {t: report.task_entry(t, "x", [1, 0, 0, 0], [1] * 4) for t in ("A", "B")}  # equal n: the pooled count
    assert report.summarize(same, {"x": ("A", "B")})["average"]["ci95"] == pytest.approx(report.wilson_interval(2, 8))
    with pytest.raises(ValueError, match="no category"):
        report.category_of("Juggle", envs.CATEGORIES)


def test_success_per_instruction_slot():
    """by_slot counts each slot value's episodes and successes (first-seen order); the report shows one row per
    value, and no section when no task has a slot."""
    e = report.task_entry("SlideDishwasherRack", "drawers", [1, 0, 1, 1, 0], [9] * 5, ["out", "in", "out", "in", "in"])
    assert list(e["by_slot"]) == ["out", "in"]
    assert {v: (r["successes"], r["episodes"]) for v, r in e["by_slot"].items()} == {"out": (2, 2), "in": (1, 3)}
    assert e["by_slot"]["in"]["stderr"] == pytest.approx(math.sqrt(2 / 9 / 3))
    assert e["by_slot"]["in"]["ci95"] == pytest.approx(report.wilson_interval(1, 3))
    assert "by_slot" not in report.task_entry("NavigateKitchen", "navigation", [1, 0], [9, 9], [None, None])
    with pytest.raises(ValueError, match="2 slot values for 3 episodes"):
        report.task_entry("OpenDrawer", "drawers", [1, 0, 1], [9] * 3, ["sink", "stove"])
    r = _result()
    assert report.slots_markdown(r) == "" and "Per instruction slot" not in report.to_markdown(r, envs.CATEGORIES)
    r["tasks"]["SlideDishwasherRack"] = e
    md = report.to_markdown(r, envs.CATEGORIES)
    rows = md.split("## Per instruction slot\n\n")[1].strip().splitlines()
    assert rows[2:] == ["| SlideDishwasherRack | out | 100.0 [34.2, 100.0] (2/2) |",
                        "| SlideDishwasherRack | in | 33.3 [6.1, 79.2] (1/3) |"]


def test_pooled_category():
    t = {"A": report.task_entry("A", "x", [1, 1], [1, 1]), "B": report.task_entry("B", "x", [0, 0, 0, 1], [1] * 4)}
    s = report.summarize(t, {"x": ("A", "B"), "y": ("C",)})
    assert s["categories"]["x"]["successes"] == 3 and s["categories"]["x"]["episodes"] == 6
    assert "y" not in s["categories"]


def test_markdown_table_layout(tmp_path):
    r = _result()
    md = report.table_markdown([r, dict(r, policy="q")], envs.CATEGORIES)
    lines = md.splitlines()
    assert lines[0] == "| Policy | " + " | ".join(envs.CATEGORIES) + " | Average |"
    assert len(lines) == 4 and lines[2].startswith("| p |") and lines[3].startswith("| q |")
    cells = [c.strip() for c in lines[2].split("|")[1:-1]]
    cols = ["Policy"] + list(envs.CATEGORIES) + ["Average"]
    row = dict(zip(cols, cells))
    assert row["drawers"] == "75.0 [30.1, 95.4] (3/4)" and row["doors"] == "–"
    assert row["buttons"] == "0.0 [0.0, 65.8] (0/2)" and "±" not in md
    paths = plot.write_reports(r, tmp_path, envs.CATEGORIES)
    loaded = json.loads(paths["json"].read_text())
    assert loaded["tasks"]["OpenDrawer"]["successes"] == 3
    assert loaded["tasks"]["OpenDrawer"]["ci95"] == pytest.approx([0.3006, 0.9544], abs=1e-4)
    assert loaded["tasks"]["OpenDrawer"]["stderr"] == pytest.approx(math.sqrt(0.75 * 0.25 / 4))  # kept for readers
    assert loaded["average"]["ci95"] == pytest.approx(r["average"]["ci95"])
    text = paths["markdown"].read_text()
    assert "## Per task" in text and "| OpenDrawer | drawers | 75.0 [30.1, 95.4] (3/4) |" in text
    cover = next(l for l in text.splitlines() if l.startswith("Average over"))
    assert cover.startswith("Average over 3 of the 18 tasks; each category pools its evaluated tasks (drawers: "
                            "OpenDrawer; buttons: TurnOnMicrowave; navigation: NavigateKitchen). Not evaluated: ")
    assert "CloseToasterOvenDoor" in cover and "OpenDrawer" not in cover.split("Not evaluated: ")[1]
    assert "Not implemented yet" not in cover  # without `implemented` every missing task is "not evaluated"
    # all 18 are implemented now; a suite without two of them names those apart from the skipped ones
    implemented = {t: c for t, c in envs.TASKS.items() if t not in ("PickPlaceSinkToCounter", "CloseFridge")}
    split = report.coverage_line(r, envs.CATEGORIES, implemented=implemented)
    skipped, absent = split.split(" Not evaluated: ")[1].split(" Not implemented yet: ")
    assert skipped.rstrip(".").split(", ") == [t for ts in envs.CATEGORIES.values() for t in ts
                                               if t in implemented and t not in r["tasks"]]
    assert absent.rstrip(".").split(", ") == ["PickPlaceSinkToCounter", "CloseFridge"]
    assert " Not implemented yet" not in report.coverage_line(r, envs.CATEGORIES, implemented=envs.TASKS)
    done = dict(r, tasks={t: r["tasks"]["OpenDrawer"] for t in envs.TASKS})  # every implemented task evaluated
    assert " Not evaluated" not in report.coverage_line(done, envs.CATEGORIES, implemented=envs.TASKS)
    assert "![success per task](results.png)" in text and "results.png" not in report.to_markdown(r, envs.CATEGORIES)
    png = imageio.imread(paths["plot"])
    assert png.shape[0] > 100 and png.shape[1] == 990 and png.std() > 0  # 9 in x 110 dpi
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json", "results.md", "results.png"]


def test_success_plot_bars_follow_the_table_order():
    from matplotlib.colors import to_hex

    from dem_jax.evaluation import plot
    r = _result()
    ax = plot.success_figure(r, envs.CATEGORIES).axes[0]
    order = plot.ordered_tasks(r, envs.CATEGORIES)
    cat_order = list(envs.CATEGORIES)
    assert [r["tasks"][t]["category"] for t in order] == sorted((r["tasks"][t]["category"] for t in order),
                                                                 key=cat_order.index)
    ticks = dict(zip(ax.get_yticks(), (t.get_text() for t in ax.get_yticklabels())))
    assert [ticks[y] for y in sorted(ticks, reverse=True)] == order  # the first task on top
    bars = ax.patches[:len(order)]
    width = {ticks[round(b.get_y() + b.get_height() / 2)]: b.get_width() for b in bars}
    assert width == pytest.approx({t: 100 * r["tasks"][t]["success_rate"] for t in order})
    lines = ax.containers[0].lines[2][0].get_segments()  # the whiskers: one [lo, hi] segment per bar
    whiskers = {ticks[round(seg[0][1])]: (seg[0][0], seg[1][0]) for seg in lines}
    for t in order:
        want = report.wilson_interval(r["tasks"][t]["successes"], r["tasks"][t]["episodes"])
        assert whiskers[t] == pytest.approx([100 * v for v in want])
    assert "Wilson 95 %" in ax.get_xlabel()
    colours = {to_hex(b.get_facecolor()) for b in bars}
    assert len(colours) == len({r["tasks"][t]["category"] for t in order})  # one colour per category
    assert [t.get_text() for t in ax.figure.legends[0].get_texts()] == [c for c in cat_order
                                                                    if c in {"drawers", "buttons", "navigation"}]
    with pytest.raises(ValueError, match="no evaluated tasks"):
        plot.success_figure(dict(r, tasks={}), envs.CATEGORIES)


def test_video_composition_and_mp4(tmp_path):
    t, s = 5, 32
    frames = np.zeros((t, 2, s, s, 3), np.uint8)
    frames[:, 0, ..., 0] = 200  # scene red, wrist green
    frames[:, 1, ..., 1] = 200
    out = compose_frames(frames, "Open the drawer under the sink.", min_width=256)
    bar = title_bar("Open the drawer under the sink.", 256)
    assert out.shape == (t, bar.shape[0] + 128, 256, 3)
    body = out[:, bar.shape[0]:]
    assert (body[:, :, :128, 0] == 200).all() and (body[:, :, 128:, 1] == 200).all()
    assert bar.std() > 0  # the caption drew something
    path = write_episode_video(tmp_path / "ep.mp4", frames, "Open the drawer under the sink.")
    video = decode_video(path)
    assert video.shape[0] == t and video.shape[2] >= 512
    with pytest.raises(ValueError, match="uint8"):
        compose_frames(frames.astype(np.float32), "x")


def test_seed_ranges_are_disjoint_and_demo_default():
    assert set(range(0, 10)) <= set(seeds.DEMO_SEEDS[:10])
    assert seeds.DEMO_SEEDS.stop <= seeds.EVAL_SEEDS.start or seeds.EVAL_SEEDS.stop <= seeds.DEMO_SEEDS.start
    assert seeds.EVAL_SEEDS.stop - 1 <= 2 ** 31 - 1  # int32 seeds
    assert seeds.seed_split(0) == "demo" and seeds.seed_split(2 ** 30) == "eval"
    with pytest.raises(ValueError):
        seeds.seed_split(-1)
    # dem_jax.data.collect builds its envs with the envs.make default seed_offset: the demo range.
    for task in envs.TASKS:
        assert envs.default_config(task)["seed_offset"] == seeds.DEMO_SEED_OFFSET


def test_cli_reports_bad_tasks_and_needs_a_source(capsys):
    import evaluate as cli
    with pytest.raises(SystemExit, match="unknown or unimplemented tasks"):
        cli.main(["--policy", "zero", "--tasks", "NoSuchTask", "--out", "/nonexistent/never_written"])
    with pytest.raises(SystemExit):
        cli.main(["--tasks", "OpenDrawer"])  # neither --checkpoint nor --policy
    assert "one of the arguments --checkpoint --policy --random-init is required" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--set applies to --random-init only"):
        cli.main(["--policy", "zero", "--set", "model.head_dim=64"])
    with pytest.raises(SystemExit, match="--random-init dem.py:tiny: .*no_such_field"):
        cli.main(["--random-init", "dem.py:tiny", "--set", "model.no_such_field=1"])


def test_random_init_policy_builds_the_configs_network():
    from dem_jax.evaluation.checkpoint import random_init_policy
    pol, policy = random_init_policy("dem.py:tiny", ["data.image_size=32"])
    assert pol.chunk == 16 and pol.params[0] is policy.params and set(policy.params) >= {"vision", "head"}
    assert pol.image_size == 32 and pol.act is not None
    other, _ = random_init_policy("dem.py:tiny", ["data.image_size=32"], seed=1)
    a, b = jax.tree.leaves(pol.params[0]["head"]), jax.tree.leaves(other.params[0]["head"])
    assert any(not np.array_equal(x, y) for x, y in zip(a, b))  # the seed picks the weights
