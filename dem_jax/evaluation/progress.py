"""The evaluation's progress bar: episodes done, the task at hand and its phase (compiling / batch b of B)."""
from __future__ import annotations


class Progress:
    """tqdm bar over episodes (stderr; a no-op unless ``enabled``) whose ``write`` puts ``log`` lines above it."""

    def __init__(self, total: int, initial: int, log, enabled: bool):
        from tqdm.auto import tqdm
        self._bar = tqdm(total=total, initial=initial, unit="ep", desc="eval", dynamic_ncols=True,
                         disable=not enabled)
        self._log, self._enabled = log, enabled

    def phase(self, task: str, what: str) -> None:
        self._bar.set_description_str(f"{task}: {what}")

    def update(self, n: int) -> None:
        self._bar.update(n)

    def write(self, msg: str) -> None:
        if self._enabled and self._log is print:
            self._bar.write(msg)
        elif self._log is not None:
            self._log(msg)

    def close(self) -> None:
        self._bar.close()
