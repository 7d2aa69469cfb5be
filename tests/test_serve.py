"""python -m dem_jax.serve: the real openpi client against the server, batching, errors (dem_jax/serve/)."""
import http.client
import threading

import jax
import numpy as np
import pytest

openpi_client = pytest.importorskip("openpi_client")
from openpi_client import msgpack_numpy  # noqa: E402
from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402

from dem_jax.serve import __main__ as cli  # noqa: E402
from dem_jax.model import DEMModel, norm_stats_of, normalizers  # noqa: E402
from dem_jax.policy import Policy  # noqa: E402
from dem_jax.serve import PolicyServer, batch_sizes, packb, unpackb  # noqa: E402
from dem_jax.training.checkpointing import Checkpointer  # noqa: E402
from dem_jax.training.config_loader import config_to_json_dict, load_config  # noqa: E402

INSTRUCTIONS = ["open the drawer", "turn on the faucet"]
CAMERAS = ("robot0_agentview_left", "robot0_eye_in_hand")
# openpi_client calls websockets.sync.client.connect() without a context manager (websockets >= 14 warns)
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


def _open_head(params, seed=3):
    """The zero-initialised head tensors (gates, output layer) randomised, so images, state and prompt all change
    the actions (as tests/test_policy.py does; a fresh head returns its noise whatever it sees)."""
    keys = iter(jax.random.split(jax.random.key(seed), len(jax.tree.leaves(params["head"]))))
    head = jax.tree.map(lambda x: x + 0.1 * jax.random.normal(next(keys), x.shape) if not np.any(np.asarray(x))
                        else x, params["head"])
    return {**params, "head": head}


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A dem.py:test checkpoint (32 px, 2 cameras, state 16, chunk 4 x 12 actions, one_hot language over two
    instructions) with random weights, written like tests/test_evaluate_checkpoint.py's ``_saved_run``."""
    workdir = tmp_path_factory.mktemp("run")
    config = load_config("dem.py:test", [])
    model = DEMModel.from_config(config, task_names=INSTRUCTIONS)
    params = _open_head(model.init(jax.random.PRNGKey(0)))
    stats = {"state": {"mean": [0.5] * 16, "std": [2.0] * 16}, "action": {"mean": [1.0] * 12, "std": [0.3] * 12}}
    norm_stats = {**norm_stats_of(normalizers(stats)), "instructions": INSTRUCTIONS}
    ckpt = Checkpointer(workdir / "checkpoints", every=1, keep=1, keep_best=0, async_save=False)
    ckpt.save(3, params, {"count": np.int32(0)}, jax.random.key(0), {}, config_to_json_dict(config), norm_stats)
    ckpt.close()
    return workdir


@pytest.fixture(scope="module")
def reference(workdir):
    """A second Policy of the same checkpoint: what the served actions must equal."""
    return Policy.from_checkpoint(workdir)


@pytest.fixture(scope="module")
def server(workdir):
    """The server on a free localhost port, batches of up to 4 (sizes 1, 2, 4 compiled at start)."""
    srv = PolicyServer(Policy.from_checkpoint(workdir), host="127.0.0.1", port=0, max_batch=4,
                       batch_wait_ms=10_000, metadata={"step": None})
    with srv:
        yield srv


def _obs(i, **extra):
    """Observation number ``i``: random images and state, one of the two instructions."""
    rng = np.random.default_rng(i)
    return {"images": {c: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for c in CAMERAS},
            "state": rng.normal(size=16).astype(np.float32), "prompt": INSTRUCTIONS[i % 2], **extra}


def _want(reference, obs, seed=None, noise=None):
    images = np.stack([obs["images"][c] for c in CAMERAS])[None]
    if noise is not None:
        return np.asarray(reference.act(images, obs["state"][None], obs["prompt"], z0=noise[None]))[0]
    return np.asarray(reference.act(images, obs["state"][None], obs["prompt"], rng=jax.random.key(seed)))[0]


def _client(server):
    return WebsocketClientPolicy("127.0.0.1", server.port)


def _close(client):
    client._ws.close()  # WebsocketClientPolicy has no close(); the server then counts one connection less


def test_batch_sizes_and_msgpack_match_openpi_client():
    assert batch_sizes(1) == (1,) and batch_sizes(4) == (1, 2, 4) and batch_sizes(6) == (1, 2, 4, 6)
    x = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.int64(7), "s": "text", "n": [1, 2.5]}
    for back in (unpackb(msgpack_numpy.packb(x)), msgpack_numpy.unpackb(packb(x))):
        np.testing.assert_array_equal(back["a"], x["a"])
        assert back["a"].dtype == np.float32 and back["b"] == 7 and back["b"].dtype == np.int64
        assert back["s"] == "text" and back["n"] == [1, 2.5]
    evil = msgpack_numpy.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]})
    with pytest.raises(ValueError, match="dtype object"):
        unpackb(evil)


def test_metadata_and_single_client_equals_policy_act(server, reference):
    client = _client(server)
    meta = client.get_server_metadata()
    assert meta["cameras"] == list(CAMERAS) and meta["image_size"] == 32 and meta["state_dim"] == 16
    assert (meta["chunk"], meta["action_dim"], meta["instructions"]) == (4, 12, INSTRUCTIONS)
    assert meta["batch_sizes"] == [1, 2, 4] and meta["server"] == "dem_jax.serve"
    assert set(meta["observation"]) == {"images", "state", "prompt", "seed", "noise"}
    first = client.infer(_obs(0))  # no seed: the connection's request index (0, then 1)
    second = client.infer(_obs(0))
    seeded = client.infer(_obs(1, seed=12345))
    noise = np.random.default_rng(9).normal(size=(4, 12)).astype(np.float32)
    given = client.infer(_obs(1, noise=noise))
    _close(client)
    assert (first["seed"], second["seed"], seeded["seed"]) == (0, 1, 12345) and "seed" not in given
    assert first["actions"].shape == (4, 12) and first["actions"].dtype == np.float32
    np.testing.assert_allclose(first["actions"], _want(reference, _obs(0), seed=0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(second["actions"], _want(reference, _obs(0), seed=1), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(seeded["actions"], _want(reference, _obs(1), seed=12345), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(given["actions"], _want(reference, _obs(1), noise=noise), rtol=1e-5, atol=1e-5)
    assert np.abs(first["actions"] - second["actions"]).max() > 1e-3  # different noise, different actions
    timing = first["server_timing"]
    assert timing["batch_size"] == 1 and timing["padded_batch"] == 1 and timing["infer_ms"] > 0
    assert "prev_total_ms" in second["server_timing"] and "prev_total_ms" not in timing


def _together(server, observations):
    """One client per observation, connected first, then all infer at once (a barrier) -> their replies."""
    clients = [_client(server) for _ in observations]
    barrier, replies = threading.Barrier(len(clients)), [None] * len(clients)

    def call(i):
        barrier.wait()
        replies[i] = clients[i].infer(observations[i])
    threads = [threading.Thread(target=call, args=(i,)) for i in range(len(clients))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for c in clients:
        _close(c)
    return replies


@pytest.mark.parametrize("n, padded", [(2, 2), (3, 4)])
def test_concurrent_clients_share_one_call_and_get_their_own_actions(server, reference, n, padded):
    traces = server.runner.policy.trace_count
    before = len(server.batch_log)
    observations = [_obs(10 + i, seed=100 + i) for i in range(n)]
    replies = _together(server, observations)
    assert server.batch_log[before:] == [(n, padded)]  # one policy call for all of them
    assert server.runner.policy.trace_count == traces  # sizes compiled at start-up: no new program
    for obs, reply in zip(observations, replies):
        assert reply["server_timing"]["batch_size"] == n and reply["server_timing"]["padded_batch"] == padded
        np.testing.assert_allclose(reply["actions"], _want(reference, obs, seed=obs["seed"]), rtol=1e-5, atol=1e-5)
    assert np.abs(replies[0]["actions"] - replies[1]["actions"]).max() > 1e-3


def _bad(obs, **change):
    obs = {**obs, **change}
    return {k: v for k, v in obs.items() if v is not None}


@pytest.mark.parametrize("obs, message", [
    (_bad(_obs(0), state=None), r"missing key\(s\) \['state'\]"),
    (_bad(_obs(0), images={"front": np.zeros((32, 32, 3), np.uint8)}), r"unknown camera\(s\) \['front'\]"),
    (_bad(_obs(0), images={c: np.zeros((64, 64, 3), np.uint8) for c in CAMERAS}),
     r"images\['robot0_agentview_left'\] must be uint8 \[32, 32, 3\].*got uint8 \[64, 64, 3\]"),
    (_bad(_obs(0), images={c: np.zeros((32, 32, 3), np.float32) for c in CAMERAS}), r"got float32 \[32, 32, 3\]"),
    (_bad(_obs(0), state=np.zeros(5, np.float32)), r"state must be a float32 array \[16\], got float32 \[5\]"),
    (_bad(_obs(0), state=np.full(16, np.nan, np.float32)), "state holds non-finite"),
    (_bad(_obs(0), prompt="make coffee"), "unknown task / instruction 'make coffee'"),
    (_bad(_obs(0), seed=-1), r"seed must be in \[0, 2\*\*32\), got -1"),
    (_bad(_obs(0), noise=np.zeros((4, 12), np.float32), seed=3), "pass seed or noise, not both"),
    (_bad(_obs(0), sead=3), r"unknown key\(s\) \['sead'\]"),
])
def test_bad_observation_is_a_clear_error_and_the_server_goes_on(server, reference, obs, message):
    client = _client(server)
    with pytest.raises(RuntimeError, match="invalid observation: .*" + message):
        client.infer(obs)
    good = _client(server)  # the server still serves
    np.testing.assert_allclose(good.infer(_obs(2, seed=4))["actions"], _want(reference, _obs(2), seed=4),
                               rtol=1e-5, atol=1e-5)
    _close(good)


def test_failed_policy_call_sends_the_traceback(server, monkeypatch):
    def broken(batch):
        raise RuntimeError("device lost")
    monkeypatch.setattr(server.runner, "run", broken)
    client = _client(server)
    with pytest.raises(RuntimeError, match="(?s)Error in inference server.*Traceback.*device lost"):
        client.infer(_obs(0))


def test_healthz(server):
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    conn.request("GET", "/healthz")
    r = conn.getresponse()
    assert (r.status, r.read()) == (200, b"OK\n")


def test_cli_errors_are_one_line(tmp_path):
    with pytest.raises(SystemExit, match="--checkpoint .*nope: no checkpoint directory"):
        cli.main(["--checkpoint", str(tmp_path / "nope")])
    with pytest.raises(SystemExit) as e:
        cli.parse_args(["--checkpoint", "x", "--set", "a=1"])
    assert e.value.code == 2
