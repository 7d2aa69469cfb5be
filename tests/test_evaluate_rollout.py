"""Rollout / evaluate machinery on a tiny counter env (fast): replan prefixes, done/length bookkeeping,
fresh frames at policy calls, skipping finished batches, videos, batching, held-out instructions."""
import numpy as np
import pytest

import jax
import jax.numpy as jnp

from envs.env import State
from envs.paraphrases import load_paraphrases
from dem_jax.evaluation import EVAL_SEED_OFFSET, EvalCache, Evaluator, PolicyFn, Rollout, evaluate
from dem_jax.evaluation.runner import eval_instructions

TASK = "OpenDrawer"
FIXTURES = ("sink", "stove", "microwave")


class CounterEnv:
    """N worlds with a scalar x: x += action[0] per step; success when x >= target[w]; the camera
    image is filled with the step count of its last render."""

    def __init__(self, targets, horizon=10, res=4):
        self.targets = jnp.asarray(targets, jnp.float32)
        self.num_worlds, self.horizon, self.resolution = len(targets), horizon, res
        self.render_enabled, self.control_dt = True, 0.05
        self.step = jax.jit(lambda s, a: self._step(s, a, True))
        self.step_physics = jax.jit(lambda s, a: self._step(s, a, False))
        self.reset = jax.jit(self._reset)

    def _reset(self, rng):
        n, r = self.num_worlds, self.resolution
        seed = jax.random.randint(rng, (n,), 0, 1000) + EVAL_SEED_OFFSET
        return State(data={"x": jnp.zeros(n)}, obs={"images": jnp.zeros((n, 2, r, r, 3), jnp.uint8),
                                                    "state": jnp.zeros((n, 16))},
                     reward=jnp.zeros(n), done=jnp.zeros(n, bool), metrics={"success": jnp.zeros(n, bool)},
                     info={"seed": seed, "step": jnp.zeros(n, jnp.int32)})

    def _step(self, s, a, render):
        x = s.data["x"] + a[:, 0]
        step = s.info["step"] + 1
        succ = x >= self.targets
        images = s.obs["images"]
        if render:
            images = jnp.broadcast_to(step.astype(jnp.uint8)[:, None, None, None, None], images.shape)
        st = s.obs["state"].at[:, 0].set(x).at[:, 1].set(step.astype(jnp.float32))
        return State(data={"x": x}, obs={"images": images, "state": st}, reward=succ.astype(jnp.float32),
                     done=succ | (step >= self.horizon), metrics={"success": succ},
                     info=dict(s.info, step=step))

    def instruction(self, s):  # world w: the drawer under FIXTURES[w % 3]
        return [f"Open the drawer under the {FIXTURES[w % 3]}." for w in range(self.num_worlds)]


def chunk_policy(n, chunk=4, obs_only=False):
    """Action j of a chunk moves x by j + 1 if the policy sees a frame rendered at the current step,
    else by -100 (a stale frame makes every world fail). It reads only ``state.obs``: ``obs_only=True`` gives
    the split rollout (a shared policy program, host-driven chunks), False the single program."""
    def act(params, state, lang, rng):
        fresh = state.obs["images"][:, 0, 0, 0, 0].astype(jnp.float32) == state.obs["state"][:, 1]
        steps = jnp.arange(1, chunk + 1, dtype=jnp.float32)
        a0 = jnp.where(fresh[:, None], steps[None], -100.0) * params["gain"]
        return jnp.zeros((n, chunk, 12)).at[:, :, 0].set(a0)
    return PolicyFn("chunky", chunk, act, params={"gain": jnp.float32(1.0)},
                    encode=lambda texts: {"n": jnp.full((len(texts),), len(texts))}, default_replan=2,
                    obs_only=obs_only)


@pytest.mark.parametrize("obs_only", [False, True])
def test_rollout_replan_prefix_lengths_and_fresh_frames(obs_only):
    env = CounterEnv([2.5, 100.0, 0.5], horizon=10)
    ro = Rollout(env, chunk_policy(3, obs_only=obs_only), replan=2, max_steps=7)
    out = ro(ro.policy.params, env.reset(jax.random.PRNGKey(0)), {}, jax.random.PRNGKey(1))
    # Executed actions 1, 2, 1, 2, ...: x = 1, 3 -> world 0 succeeds at step 2; world 2 at step 1.
    np.testing.assert_array_equal(out["success"], [True, False, True])
    np.testing.assert_array_equal(out["length"], [2, 7, 1])
    assert ro.num_chunks == 4 and out["world_steps"] == 3 * 4 * 2
    assert len(out["policy_ms"]) == 4 and np.all(out["policy_ms"] >= 0)
    assert np.all(out["seed"] >= EVAL_SEED_OFFSET)


@pytest.mark.parametrize("obs_only", [False, True])
def test_rollout_stale_frames_fail_and_gain_is_an_argument(obs_only):
    env = CounterEnv([2.5, 0.5], horizon=6)
    ro = Rollout(env, chunk_policy(2, obs_only=obs_only), replan=2)
    state0, key = env.reset(jax.random.PRNGKey(0)), jax.random.PRNGKey(1)
    out = ro({"gain": jnp.float32(-1.0)}, state0, {}, key)  # params change: same compiled program
    assert not out["success"].any() and (out["length"] == 6).all()
    assert ro._compiled is not None
    compiled = ro._compiled
    ro({"gain": jnp.float32(1.0)}, state0, {}, key)
    assert ro._compiled is compiled


@pytest.mark.parametrize("obs_only", [False, True])
def test_rollout_skips_chunks_once_all_done_and_records_video(obs_only):
    env = CounterEnv([2.5, 0.5], horizon=10)
    ro = Rollout(env, chunk_policy(2, obs_only=obs_only), replan=2, video_worlds=1)
    out = ro(ro.policy.params, env.reset(jax.random.PRNGKey(0)), {}, jax.random.PRNGKey(1))
    assert out["world_steps"] == 2 * 2  # one chunk, then every world is done
    assert len(out["policy_ms"]) == 1
    frames = out["frames"]
    assert frames.shape == (5 * 2 + 1, 1, 2, 4, 4, 3) and frames.dtype == np.uint8
    np.testing.assert_array_equal(frames[:3, 0, 0, 0, 0, 0], [0, 1, 2])  # rendered at every step
    assert not frames[3:].any()  # skipped chunks


def test_rollout_rejects_bad_options():
    env = CounterEnv([1.0], horizon=5)
    with pytest.raises(ValueError, match="replan"):
        Rollout(env, chunk_policy(1), replan=5)
    with pytest.raises(ValueError, match="max_steps"):
        Rollout(env, chunk_policy(1), max_steps=6)
    with pytest.raises(ValueError, match="video_worlds"):
        Rollout(env, chunk_policy(1), video_worlds=2)


def _cache_with(env):
    cache = EvalCache()
    cache.envs[(TASK, env.num_worlds, env.resolution, EVAL_SEED_OFFSET, True)] = env
    return cache


def test_evaluate_batches_counts_and_heldout_instructions(tmp_path):
    env = CounterEnv([2.5, 100.0, 0.5], horizon=6)
    pol = chunk_policy(3)
    res = evaluate(pol, tasks=[TASK], episodes=5, num_envs=3, resolution=env.resolution, log=None,
                   cache=_cache_with(env), video_dir=tmp_path, video_episodes=2)
    e = res["tasks"][TASK]
    assert (e["episodes"], e["batches"], e["successes"]) == (5, 2, 3)  # [T, F, T] + [T, F]
    assert e["episode_length"] == [2, 6, 1, 2, 6]
    assert e["mean_length"] == pytest.approx(17 / 5)
    assert e["stderr"] == pytest.approx(np.sqrt(0.6 * 0.4 / 5))
    assert res["categories"]["drawers"]["successes"] == 3 and set(res["categories"]) == {"drawers"}
    assert len(res["videos"]) == 2 and all((tmp_path / f"{TASK}_ep00{i}.mp4").stat().st_size > 0
                                           for i in range(2))
    # Worlds 0, 1, 2 of each batch: sink, stove, microwave; success [T, F, T] + [T, F].
    assert e["episode_slot"] == ["sink", "stove", "microwave", "sink", "stove"]
    assert {v: (r["successes"], r["episodes"]) for v, r in e["by_slot"].items()} == {
        "sink": (2, 2), "stove": (0, 2), "microwave": (1, 1)}
    tp = load_paraphrases()[TASK]
    for text, slot in zip(e["instructions"], e["episode_slot"]):
        assert text in {tp.fill(p, slot) for p in tp.eval} and text not in {tp.fill(p, slot) for p in tp.train}


def test_eval_instructions_deterministic_and_varied():
    texts = ["Open the drawer under the sink."] * 8
    a, b = eval_instructions(TASK, texts, 0, 0), eval_instructions(TASK, texts, 0, 0)
    assert a == b and len(set(a)) > 1
    assert eval_instructions(TASK, texts, 0, 1) != a


def test_evaluator_reuses_compiled_rollouts():
    env = CounterEnv([2.5, 0.5], horizon=4)
    ev = Evaluator(chunk_policy(2), tasks=[TASK], episodes=2, num_envs=2, resolution=env.resolution)
    ev.cache = _cache_with(env)
    m1 = ev({"gain": jnp.float32(1.0)}, step=1)
    compiled = [r._compiled for r in ev.cache.rollouts.values()]
    m2 = ev({"gain": jnp.float32(-1.0)}, step=2)
    assert [r._compiled for r in ev.cache.rollouts.values()] == compiled and ev.num_compiled == 1
    assert m1["success/OpenDrawer"] == 1.0 and m2["success/OpenDrawer"] == 0.0
    assert m1["success/drawers"] == 1.0 and m1["success/average"] == 1.0
    assert all(isinstance(v, float) for v in m1.values())


def test_evaluate_rejects_bad_input():
    with pytest.raises(ValueError, match="unknown policy"):
        evaluate("greedy", tasks=[TASK])
    with pytest.raises(ValueError, match="unknown or unimplemented"):
        evaluate("zero", tasks=["NoSuchTask"])
    with pytest.raises(ValueError, match="video_dir"):
        evaluate("zero", tasks=[TASK], video_episodes=1)


def test_rollout_times_the_policy_on_the_cpu_backend_only(monkeypatch):
    """On GPUs the ordered callbacks' timestamps do not bracket the device work: no in-loop clock there."""
    env = CounterEnv([2.5, 0.5], horizon=6)
    assert Rollout(env, chunk_policy(2), replan=2).time_policy
    assert not Rollout(env, chunk_policy(2), replan=2, time_policy=False).time_policy
    with monkeypatch.context() as m:
        m.setattr(jax, "default_backend", lambda: "gpu")
        ro = Rollout(env, chunk_policy(2), replan=2)
        assert Rollout(env, chunk_policy(2, obs_only=True), replan=2).time_policy  # synced, valid anywhere
    assert not ro.time_policy
    out = ro(ro.policy.params, env.reset(jax.random.PRNGKey(0)), {}, jax.random.PRNGKey(1))
    assert out["success"].all() and len(out["policy_ms"]) == 0



def test_split_rollout_matches_the_single_program_and_shares_one_policy_compile():
    """An obs-only policy: same outcomes, lengths and frames as the single program; the policy call compiles once
    for two rollouts of the same shapes (two 'tasks'), and its latency is timed on any backend."""
    from dem_jax.evaluation.policy_program import PolicyPrograms
    programs = PolicyPrograms()
    outs = {}
    for obs_only in (False, True):
        pol = chunk_policy(3, obs_only=obs_only)  # one policy, as evaluate() gives every task's rollout
        for targets in ([2.5, 100.0, 0.5], [0.5, 3.5, 1.5]):
            env = CounterEnv(targets, horizon=9)
            ro = Rollout(env, pol, replan=2, video_worlds=2, programs=programs)
            assert ro.split == obs_only
            outs[obs_only, tuple(targets)] = out = ro(ro.policy.params, env.reset(jax.random.PRNGKey(0)), {},
                                                     jax.random.PRNGKey(1))
            assert len(out["policy_ms"]) == out["world_steps"] // (3 * 2)
            if obs_only:
                first = targets[0] == 2.5
                assert (ro.policy_compile_s > 0) == first and ro.compile_s >= ro.policy_compile_s
    for targets in ([2.5, 100.0, 0.5], [0.5, 3.5, 1.5]):
        a, b = outs[False, tuple(targets)], outs[True, tuple(targets)]
        for k in ("success", "length", "seed", "frames"):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        assert a["world_steps"] == b["world_steps"]
    assert len(programs._entries) == 1  # both split rollouts used one compiled call
    with pytest.raises(ValueError, match="not obs_only"):
        programs.lower(chunk_policy(3), None, {}, {}, jax.random.PRNGKey(0))
