"""The self-contained Python examples of the README and docs run as shown (full-size networks: slow)."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def python_blocks(doc: str) -> list[str]:
    """The ```python fenced blocks of ``doc`` (a path relative to the repository)."""
    return re.findall(r"^```python\n(.*?)^```", (ROOT / doc).read_text(), flags=re.S | re.M)


def test_the_examples_are_found():
    assert len(python_blocks("README.md")) == 1 and len(python_blocks("docs/policy.md")) == 1
    assert len(python_blocks("docs/kitchen.md")) == 1


@pytest.mark.slow
@pytest.mark.parametrize("doc", ["README.md", "docs/policy.md"])
def test_policy_example_runs(doc):
    scope: dict = {}
    exec(compile(python_blocks(doc)[0], doc, "exec"), scope)  # noqa: S102  (our own docs)
    actions = np.asarray(scope["actions"])
    assert actions.shape == (1, 16, 12) and np.isfinite(actions).all()
    if "hlo" in scope:
        assert "HloModule" in scope["hlo"]


@pytest.mark.slow
def test_kitchen_example_runs():
    scope: dict = {}
    exec(compile(python_blocks("docs/kitchen.md")[0], "docs/kitchen.md", "exec"), scope)  # noqa: S102
    s = scope["s"]
    assert s.obs["images"].shape == (16, 2, 64, 64, 3) and s.obs["images"].dtype == np.uint8
    assert s.obs["state"].shape == (16, 16) and len(scope["env"].instruction(s)) == 16
