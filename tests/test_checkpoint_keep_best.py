"""checkpoint.keep_best: the best checkpoint by mean training loss survives a resume (a reopened Checkpointer);
reading a checkpoint back logs no warning."""
import jax
import numpy as np

from dem_jax.training import checkpointing

STATS = {"state": {"mean": [0.0], "std": [1.0]}, "action": {"mean": [0.0], "std": [1.0]}}


def _save(ckpt, step, loss):
    ckpt.save(step, {"w": np.full(2, step, np.float32)}, {}, jax.random.key(0), {}, {}, STATS,
              metrics={"loss": loss})


def test_the_best_checkpoint_survives_a_reopen_and_save(tmp_path):
    ckpt = checkpointing.Checkpointer(tmp_path, every=1, keep=1, keep_best=1, async_save=False)
    for step, loss in [(1, 0.9), (2, 0.1), (3, 0.5), (4, 0.7)]:
        _save(ckpt, step, loss)
    assert ckpt.all_steps() == [2, 4]  # the latest and the lowest loss
    ckpt.close()

    again = checkpointing.Checkpointer(tmp_path, every=1, keep=1, keep_best=1, async_save=False)
    assert again.all_steps() == [2, 4]
    _save(again, 5, 0.8)
    assert again.all_steps() == [2, 5]  # step 2 (loss 0.1) is still the best: kept after the resume
    _save(again, 6, 0.05)
    assert again.all_steps() == [6]  # a new best replaces it (lower is better)
    again.close()
    assert sorted(int(p.name) for p in tmp_path.iterdir() if p.name.isdigit()) == [6]


def test_without_keep_best_only_the_latest_stay(tmp_path):
    ckpt = checkpointing.Checkpointer(tmp_path, every=1, keep=2, keep_best=0, async_save=False)
    for step, loss in [(1, 0.1), (2, 0.5), (3, 0.7)]:
        _save(ckpt, step, loss)
    assert ckpt.all_steps() == [2, 3]
    ckpt.close()


def test_a_kept_best_checkpoint_reads_back_for_inference(tmp_path):
    ckpt = checkpointing.Checkpointer(tmp_path, every=1, keep=1, keep_best=1, async_save=False)
    for step, loss in [(1, 0.2), (2, 0.9)]:
        _save(ckpt, step, loss)
    ckpt.close()
    params, stats, _ = checkpointing.restore_params(tmp_path, step=1)
    np.testing.assert_array_equal(params["w"], np.full(2, 1, np.float32))
    assert stats["state"]["mean"] == [0.0]


def test_reading_a_checkpoint_logs_nothing(tmp_path, caplog):
    """Policy.from_checkpoint / evaluate.py read through restore_params: orbax's three read-only warnings (options
    reset, 'Given directory is read only') are not printed on every read."""
    ckpt = checkpointing.Checkpointer(tmp_path, every=1, keep=1, keep_best=0, async_save=False)
    _save(ckpt, 1, 0.3)
    ckpt.close()
    caplog.clear()
    with caplog.at_level("WARNING"):
        checkpointing.restore_params(tmp_path)
    assert [r.getMessage() for r in caplog.records if r.levelname == "WARNING"] == []
