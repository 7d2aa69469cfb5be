"""Serving a trained DEM policy over openpi's websocket protocol (``openpi_client.WebsocketClientPolicy`` as is).

    python -m dem_jax.serve --checkpoint runs/dem_tiny [--port 8000] [--host 0.0.0.0] [--step N]
                            [--max-batch 8] [--batch-wait-ms 2]
    python -m dem_jax.serve --random-init dem.py:tiny        # random weights of a training config (timing only)

Client side (any machine that reaches the port; ``pip install openpi-client``)::

    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    policy = WebsocketClientPolicy("localhost", 8000)
    meta = policy.get_server_metadata()       # cameras, image_size, state_dim, chunk, action_dim, instructions, ...
    out = policy.infer({"images": {cam: frame_uint8 for cam, frame_uint8 in ...}, "state": q, "prompt": "..."})
    out["actions"]                            # float32 [chunk, action_dim], raw units

Observation (one dict per call; other keys are refused):

* ``images``: ``{camera: uint8 [S, S, 3]}``, one RGB frame per camera of the checkpoint, S = its
  ``data.image_size`` (exactly: resize on the client). Camera names: ``robot0_agentview_left`` (scene),
  ``robot0_eye_in_hand`` (wrist) for the kitchen models' 2 cameras (``metadata["cameras"]``);
* ``state``: float32 ``[state_dim]`` raw proprioception (the training data's units; finite);
* ``prompt``: str, the instruction (a ``one_hot`` model knows only ``metadata["instructions"]``);
* ``seed`` (optional): int in [0, 2**32); the noise is ``jax.random.key(seed)``'s draw, so the reply equals
  ``Policy.act(images[None], state[None], prompt, rng=jax.random.key(seed))[0]``. Default: the number of
  requests this connection sent before (0, 1, 2, ...: a new connection replays the same noise sequence);
* ``noise`` (optional, instead of ``seed``): float32 ``[chunk, action_dim]``, the sampler's initial noise ``z0``.

Reply: ``{"actions": float32 [chunk, action_dim] (raw units), "server_timing": {"infer_ms", "queue_ms",
"batch_size", "padded_batch", "prev_total_ms"}, "seed": int}`` (``seed`` unless ``noise`` was sent; timing keys in
:mod:`dem_jax.serve.server`). A bad observation gets a one-line text error and the connection is closed
(the client raises ``RuntimeError``). Requests of several clients that arrive within ``--batch-wait-ms`` run as
one jitted call, padded to a power of two <= ``--max-batch`` (compiled at start-up). Protocol, batching and
measured latency: docs/serving.md.

* :mod:`~dem_jax.serve.protocol` -- the msgpack + numpy encoding, the observation keys and their checks;
* :mod:`~dem_jax.serve.batching` -- several requests -> one jitted ``act`` call at a padded batch size;
* :mod:`~dem_jax.serve.server` -- the asyncio websocket server and its batcher;
* ``__main__`` -- the command line.
"""
from dem_jax.serve.batching import BatchedPolicy, batch_sizes
from dem_jax.serve.protocol import Observation, ObservationError, ObservationSpec, camera_names, packb, unpackb
from dem_jax.serve.server import PolicyServer

__all__ = ["BatchedPolicy", "Observation", "ObservationError", "ObservationSpec", "PolicyServer", "batch_sizes",
           "camera_names", "packb", "unpackb"]
