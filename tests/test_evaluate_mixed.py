"""One mixed batch for all tasks (``evaluate(one_program=True)``) and the mixed env's per-task horizons
(slow: each compiled MJX program takes ~1 min on a 2-core CPU)."""
import re

import jax
import jax.numpy as jp
import numpy as np
import pytest

import envs
from dem_jax.evaluation import evaluate
from dem_jax.evaluation.runner import eval_instructions, instruction_slots
from dem_jax.evaluation.seeds import EVAL_SEED_OFFSET, seed_split
from envs.paraphrases import load_paraphrases

TASKS = ["TurnOnMicrowave", "OpenDrawer"]  # horizons 450 and 750


@pytest.mark.slow
def test_mixed_env_ends_each_world_at_its_own_tasks_horizon():
    env = envs.make(TASKS, num_worlds=2, render=False)
    assert env.horizon == 750 and env.task_horizons.tolist() == [450, 750]
    s = env.reset(jax.random.PRNGKey(0))
    assert np.asarray(s.info["task_id"]).tolist() == [0, 1]
    s = s.replace(info=dict(s.info, step=jp.full((2,), 449, jp.int32)))
    s = env.step_physics(s, jp.zeros((2, 12)))
    assert np.asarray(s.done).tolist() == [True, False]  # step 450: the microwave world's horizon only
    assert envs.make(TASKS[0], num_worlds=1, render=False, horizon=20).task_horizons.tolist() == [20]


@pytest.mark.slow
def test_one_program_evaluates_every_task_with_its_own_instructions(tmp_path):
    r = evaluate("expert", tasks=TASKS, episodes=3, num_envs=2, resolution=16, max_steps=40, time_policy=False,
                 log=None, one_program=True, video_dir=tmp_path, video_episodes=1)
    assert r["config"]["one_program"] is True and list(r["tasks"]) == TASKS
    # the set-up (env build, the reset's compile, instructions) split evenly over the tasks, apart from the compile
    assert r["tasks"][TASKS[0]]["setup_s"] == r["tasks"][TASKS[1]]["setup_s"] > 0
    para = load_paraphrases()
    seeds = []
    for task in TASKS:
        e = r["tasks"][task]
        assert e["episodes"] == 3 and e["batches"] == 2 and e["num_worlds"] == 2
        assert all(seed_split(s) == "eval" for s in e["episode_seeds"])
        seeds += e["episode_seeds"]
        pats = [re.compile(re.sub(r"\\\{\w+\\\}", ".+", re.escape(p)) + "$") for p in para[task].eval]
        for text in e["instructions"]:  # a held-out paraphrase of this task (slot filled in)
            assert any(pat.match(text) for pat in pats), (task, text)
        assert all(1 <= n <= 40 for n in e["episode_length"])
    # The episodes of a per-task run: batch b's worlds get layout_seeds(PRNGKey(2b)); so both tasks share them.
    per_task = [envs.KitchenEnv.layout_seeds(jax.random.PRNGKey(2 * b), 2) + EVAL_SEED_OFFSET for b in (0, 1)]
    expected = np.concatenate(per_task)[:3].tolist()
    assert seeds == expected * 2 and len(set(expected)) == 3
    alone = envs.make("OpenDrawer", num_worlds=2, render=False, seed_offset=EVAL_SEED_OFFSET)
    s0 = alone.reset(jax.random.PRNGKey(0))  # batch 0 of evaluating OpenDrawer on its own
    assert np.asarray(s0.info["seed"]).tolist() == expected[:2]
    assert r["tasks"]["OpenDrawer"]["instructions"][:2] == eval_instructions("OpenDrawer", alone.instruction(s0), 0, 0)
    # ... and each episode's instruction slot (the drawer's fixture; the microwave task has none)
    assert r["tasks"]["OpenDrawer"]["episode_slot"][:2] == instruction_slots("OpenDrawer", alone.instruction(s0))
    assert sum(r["tasks"]["OpenDrawer"]["by_slot"][v]["episodes"] for v in r["tasks"]["OpenDrawer"]["by_slot"]) == 3
    assert "by_slot" not in r["tasks"]["TurnOnMicrowave"]
    # Each world ran its own task's expert: the microwave button is pressed within ~15 control steps, the
    # drawer takes ~40 (36-40 measured) or runs out the 40.
    micro, drawer = r["tasks"]["TurnOnMicrowave"], r["tasks"]["OpenDrawer"]
    assert micro["successes"] == 3 and min(drawer["episode_length"]) > max(micro["episode_length"])
    assert sorted(p.rsplit("/", 1)[1] for p in r["videos"]) == ["OpenDrawer_ep000.mp4", "TurnOnMicrowave_ep000.mp4"]
