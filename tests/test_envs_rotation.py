"""The kitchen's rotations go through ``jax.scipy.spatial.transform.Rotation`` (scalar-last x, y, z, w inside;
MuJoCo and the env state are scalar-first w, x, y, z). Checked against the hand-written helpers they replaced
(kept here as the reference) on many random rotations, under jit and vmap, including angles near 0 and pi."""
import jax
import jax.numpy as jp
import numpy as np
from jax.scipy.spatial.transform import Rotation

from envs import ik

N = 20_000
TOL = 2e-5   # float32: the largest difference measured is a few 1e-7 (matrices) to a few 1e-6 (angles near pi)


# ---------------------------------------------------------------- the replaced helpers (envs/ik.py, envs/layout.py)
def old_quat_to_mat(q):
    w, x, y, z = q
    return jp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def old_mat_to_quat(r):
    t = jp.trace(r)
    qs = jp.stack([
        jp.array([1 + t, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
        jp.array([r[2, 1] - r[1, 2], 1 + r[0, 0] - r[1, 1] - r[2, 2], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]),
        jp.array([r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 - r[0, 0] + r[1, 1] - r[2, 2], r[1, 2] + r[2, 1]]),
        jp.array([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 - r[0, 0] - r[1, 1] + r[2, 2]])])
    q = qs[jp.argmax(jp.array([t, r[0, 0], r[1, 1], r[2, 2]]))]
    q = q / jp.linalg.norm(q)
    return q * jp.where(q[0] < 0, -1.0, 1.0)


def old_rot_log(r):
    q = old_mat_to_quat(r)
    s = jp.linalg.norm(q[1:])
    ang = 2 * jp.arctan2(s, q[0])
    return jp.where(s > 1e-8, q[1:] / jp.maximum(s, 1e-8) * ang, 2 * q[1:])


def old_rot_exp(v):
    ang = jp.linalg.norm(v)
    axis = v / jp.maximum(ang, 1e-9)
    return old_quat_to_mat(jp.concatenate([jp.cos(ang / 2)[None], jp.sin(ang / 2) * axis]))


def old_quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jp.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


# ---------------------------------------------------------------- samples
def _quats(seed, n=N):
    """Uniform random unit quaternions (w, x, y, z) float32 [n, 4], with w of either sign."""
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return jp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True), jp.float32)


def _rotvecs(seed, n=N):
    """Axis-angle vectors float32 [n, 3] (rad): a third uniform in [0, pi), a third near 0, a third near pi."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    k = n // 3
    ang = np.concatenate([rng.uniform(0, np.pi, k), 10.0 ** rng.uniform(-6, -2, k),
                          np.pi - 10.0 ** rng.uniform(-3, -1, n - 2 * k)])
    return jp.asarray(axis * ang[:, None], jp.float32)


def _max(a, b):
    return float(jp.max(jp.abs(jp.asarray(a) - jp.asarray(b))))


def test_quaternion_to_matrix_matches_the_old_helper():
    q = _quats(0)
    old = jax.vmap(old_quat_to_mat)(q)
    new = jax.jit(jax.vmap(lambda x: ik.wxyz_rotation(x).as_matrix()))(q)
    err = _max(old, new)
    print(f"quat -> matrix: max |old - new| = {err:.2e} over {N}")
    assert err < TOL
    assert _max(ik.wxyz_rotation(q).as_matrix(), new) < 1e-6  # batched without vmap: the same


def test_matrix_to_quaternion_matches_up_to_sign_and_the_env_hemisphere_rule_is_unchanged():
    from envs.env import EE_QUAT_REF
    r = jax.vmap(old_quat_to_mat)(_quats(1))
    old = jax.vmap(old_mat_to_quat)(r)
    new = jax.jit(jax.vmap(lambda m: Rotation.from_matrix(m).as_quat(scalar_first=True)))(r)
    assert np.allclose(np.linalg.norm(np.asarray(new), axis=1), 1, atol=1e-6)
    aligned = new * jp.sign(jp.sum(new * old, axis=1, keepdims=True))
    err = _max(old, aligned)
    print(f"matrix -> quat: max |old - new| (same sign) = {err:.2e} over {N}")
    assert err < TOL
    flip = lambda q: q * jp.where(q @ EE_QUAT_REF < 0, -1.0, 1.0)[:, None]  # envs/env.py's state rule
    assert _max(flip(old), flip(new)) < TOL


def test_log_and_exp_match_the_old_helpers_near_zero_and_pi():
    v = _rotvecs(2)
    r = jax.vmap(old_rot_exp)(v)
    new_exp = jax.jit(jax.vmap(lambda x: Rotation.from_rotvec(x).as_matrix()))(v)
    err_exp = _max(r, new_exp)
    old_log = jax.vmap(old_rot_log)(r)
    new_log = jax.jit(jax.vmap(lambda m: Rotation.from_matrix(m).as_rotvec()))(r)
    ang = np.linalg.norm(np.asarray(old_log), axis=1)
    # At pi, v and -v are the same rotation; float32 decides the sign when w ~ 0: compare those up to sign.
    near_pi = ang > np.pi - 1e-2
    d = np.abs(np.asarray(old_log) - np.asarray(new_log)).max(1)
    d_flip = np.abs(np.asarray(old_log) + np.asarray(new_log)).max(1)
    err_log = float(np.where(near_pi, np.minimum(d, d_flip), d).max())
    print(f"rotvec -> matrix: {err_exp:.2e}; matrix -> rotvec: {err_log:.2e} (near 0: "
          f"{d[ang < 1e-2].max():.2e}) over {N}")
    assert err_exp < TOL and err_log < TOL
    assert d[~near_pi].max() < TOL          # away from pi: the same vector, sign included
    # What the experts feed the ee action (envs/tasks/base.py): the log of a rotation product.
    r2 = jax.vmap(old_quat_to_mat)(_quats(3))
    prod = jp.einsum("nij,nkj->nik", r, r2)
    err_prod = _max(jax.vmap(old_rot_log)(prod)[~near_pi], Rotation.from_matrix(prod).as_rotvec()[~near_pi])
    print(f"log of products (the experts' rotation error): {err_prod:.2e}")
    assert err_prod < 1e-3  # products of float32 matrices: larger near pi, still small


def test_camera_jitter_composition_matches_the_old_quaternion_product():
    v = _rotvecs(4) * 0.01   # the layout's jitter is ~1.7 deg
    base = _quats(5)
    ang = jp.linalg.norm(v, axis=1, keepdims=True) + 1e-9
    dq = jp.concatenate([jp.cos(ang / 2), jp.sin(ang / 2) * v / ang], axis=1)
    old = jax.vmap(old_quat_mul)(dq, base)
    new = jax.jit(jax.vmap(lambda a, b: (Rotation.from_rotvec(a) * ik.wxyz_rotation(b)).as_quat(
        scalar_first=True)))(v, base)
    err = _max(old, new)  # no sign freedom: both keep the sign of the product
    print(f"jitter * cam_quat: max |old - new| = {err:.2e} over {N}")
    assert err < TOL


def test_wxyz_rotation_reads_mujoco_order():
    """A quarter turn about z, written MuJoCo's way (w first), rotates x onto y; the scalar-last reading would not."""
    q = jp.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)], jp.float32)
    np.testing.assert_allclose(ik.wxyz_rotation(q).apply(jp.array([1.0, 0.0, 0.0])), [0, 1, 0], atol=1e-6)
    assert not np.allclose(Rotation.from_quat(q).apply(jp.array([1.0, 0.0, 0.0])), [0, 1, 0], atol=1e-3)
    np.testing.assert_allclose(ik.wxyz_rotation(q).as_quat(scalar_first=True), q, atol=1e-7)
