"""The package graph: `envs` (the simulator) imports nothing from `dem_jax`, and no import circle exists between
modules of the tree (data flows env -> demos -> dataset -> loader -> train step -> checkpoint -> policy -> env)."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, known: set[str]) -> set[str]:
    """The tree's modules that ``path`` imports (at module level or inside functions)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name:
                out.add(name)
    return out


def graph() -> dict[str, set[str]]:
    files = [p for pkg in ("envs", "dem_jax") for p in (ROOT / pkg).rglob("*.py")]
    known = {_module(p) for p in files}
    g = {_module(p): _imports(p, known) for p in files}
    for m in g:   # importing a.b.c runs a/__init__ and a/b/__init__ first: not an edge of the graph
        g[m] -= {m} | {m.rsplit(".", k)[0] for k in range(1, m.count(".") + 1)}
    return g


def test_envs_imports_nothing_from_dem_jax():
    bad = sorted(f"{m} -> {d}" for m, deps in graph().items() if m.split(".")[0] == "envs"
                 for d in deps if d.split(".")[0] == "dem_jax")
    assert bad == [], bad


def _cycle(g: dict[str, set[str]]) -> list[str] | None:
    state, stack = {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(g.get(m, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (c := visit(d)):
                return c
        stack.pop()
        state[m] = 2
        return None
    for m in sorted(g):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_no_import_circle():
    assert _cycle(graph()) is None, " -> ".join(_cycle(graph()))


def test_the_checks_can_fail():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
    with pytest.raises(AssertionError):
        assert _cycle({"x": {"x"}}) is None


def test_policy_and_server_load_no_video_table_or_simulator_libraries():
    """A trained policy is loaded and served without PyAV, pyarrow or MuJoCo (a robot's machine may lack them):
    the checkpoint code reads only ``dem_jax.data.errors``, and ``dem_jax.data`` imports its modules on first use."""
    import subprocess
    import sys
    code = ("import sys; import dem_jax.policy, dem_jax.serve.server, dem_jax.training.checkpointing, "
            "dem_jax.evaluation.checkpoint; from dem_jax.data import DatasetError; "
            # the server's observation names (2026-12-24: on a GPU machine without PyAV this imported it and failed)
            "from dem_jax.serve.protocol import camera_names; camera_names(2); "
            "print(sorted(m for m in ('av', 'pyarrow', 'mujoco') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
