"""pyproject.toml declares exactly what the code imports (ast over the source tree and the notebooks).

Runtime: every ``[project].dependencies`` entry and every line of ``requirements-assets.txt`` is imported (or, for an
assets-only package, located with ``importlib.util.find_spec("name")``) somewhere in dem_jax/, envs/, benchmarks/,
configs/, train.py, evaluate.py or notebooks/, and every third-party import there is declared. Tests: every
``[project.optional-dependencies].test`` entry is imported by tests/ (``NOT_IMPORTED`` names the exceptions and why),
and every third-party import of tests/ is declared in one of the two. Imports guarded by ``try: ... except
ImportError`` (or ``Exception``) are optional: declared in the test extra (torch: dem_jax/torch_io.py) or listed in
``OPTIONAL`` with the package they come from.
"""
from __future__ import annotations

import ast
import importlib.metadata as md
import json
import re
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUNTIME_SOURCES = ("dem_jax", "envs", "benchmarks", "configs", "train.py", "evaluate.py", "notebooks")
TEST_SOURCES = ("tests",)
ASSETS = "requirements-assets.txt"  # installed with --no-deps, for their files (README's install line)

#: distribution (PEP 503 name) -> the modules it provides, where not its own name with "-" -> "_".
MODULES = {
    "orbax-checkpoint": ("orbax.checkpoint",),
    "mujoco-mjx": ("mujoco.mjx",),
    # The Warp impl (mujoco.mjx.warp) imports warp; mujoco-mjx declares warp-lang only as its [warp] extra.
    "warp-lang": ("warp", "mujoco.mjx.warp"),
    "pillow": ("PIL",),
    "absl-py": ("absl",),
    "tensorboardx": ("tensorboardX",),
}
#: declared and never imported, with the reason
NOT_IMPORTED = {"ipykernel": "the Jupyter kernel that nbclient starts for tests/test_evaluate_notebook.py"}
#: optional imports (guarded by try/except) that are not declared -> the distribution that provides them
OPTIONAL = {"pynvml": "nvidia-ml-py (dem_jax/bench/latency.py: GPU board power when NVML is there)"}
#: modules of tools that run under another interpreter, not dem-jax's (never dependencies of the package)
EXTERNAL = {"lerobot": "benchmarks/lerobot_conformance.py runs in a venv with the real lerobot (docs/data.md)",
            "torchcodec": "lerobot's video decoder, in that venv"}


def normalize(name: str) -> str:
    """PEP 503 distribution name: lower case, runs of ``-_.`` as one ``-``."""
    return re.sub(r"[-_.]+", "-", name).lower()


def requirement_name(spec: str) -> str:
    """The distribution of a requirement string (``"mujoco-mjx[warp]==3.17.0 ; python_version>'3'"``)."""
    m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", spec)
    if not m:
        raise ValueError(f"cannot read a distribution name from {spec!r}")
    return normalize(m.group(1))


def modules_of(dist: str) -> tuple[str, ...]:
    """Dotted module names a distribution provides (MODULES, else its name with ``-`` -> ``_``)."""
    return MODULES.get(dist, (dist.replace("-", "_"),))


def declared(root: Path) -> tuple[set[str], set[str]]:
    """(runtime distributions: pyproject dependencies + the assets file, test-extra distributions)."""
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    runtime = {requirement_name(r) for r in project.get("dependencies", [])}
    assets = root / ASSETS
    if assets.is_file():
        runtime |= {requirement_name(line) for line in assets.read_text().splitlines()
                    if line.strip() and not line.lstrip().startswith("#")}
    test = {requirement_name(r) for r in project.get("optional-dependencies", {}).get("test", [])}
    return runtime, test


# ---------------------------------------------------------------------------------------------- imports
def _guards_import_errors(node: ast.Try) -> bool:
    """True if a handler of this try catches ImportError (bare, ImportError, ModuleNotFoundError, Exception)."""
    names = set()
    for h in node.handlers:
        if h.type is None:
            return True
        for t in (h.type.elts if isinstance(h.type, ast.Tuple) else [h.type]):
            names.add(t.id if isinstance(t, ast.Name) else getattr(t, "attr", ""))
    return bool(names & {"ImportError", "ModuleNotFoundError", "Exception", "BaseException"})


def imports_in(source: str) -> list[tuple[str, bool]]:
    """``(dotted module name, optional)`` of every absolute import in ``source``.

    ``from a.b import c`` gives ``a.b`` and ``a.b.c`` (c may be a submodule); ``importlib.import_module("x")`` and
    ``find_spec("x")`` with a literal name count as imports of x. Optional: inside a try that catches ImportError."""
    out: list[tuple[str, bool]] = []

    def visit(node: ast.AST, optional: bool) -> None:
        if isinstance(node, ast.Try):
            guarded = optional or _guards_import_errors(node)
            for child in node.body:
                visit(child, guarded)
            for child in node.handlers + node.orelse + node.finalbody:
                visit(child, optional)
            return
        if isinstance(node, ast.Import):
            out.extend((a.name, optional) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.module, optional))
            out.extend((f"{node.module}.{a.name}", optional) for a in node.names if a.name != "*")
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("import_module", "find_spec")):
            out.append((node.args[0].value, optional))
        for child in ast.iter_child_nodes(node):
            visit(child, optional)

    visit(ast.parse(source), False)
    return out


def notebook_code(path: Path) -> str:
    """The code cells of a notebook, IPython magics and shell lines (``%``, ``!``) left out."""
    cells = json.loads(path.read_text())["cells"]
    return "\n".join(line for c in cells if c["cell_type"] == "code"
                     for line in "".join(c["source"]).splitlines() if not line.lstrip().startswith(("%", "!")))


def source_files(root: Path, names) -> list[Path]:
    files = []
    for n in names:
        p = root / n
        if p.is_file():
            files.append(p)
        elif p.is_dir():
            files += sorted(f for f in p.rglob("*") if f.suffix in (".py", ".ipynb")
                            and ".ipynb_checkpoints" not in f.parts and "__pycache__" not in f.parts)
    return files


def third_party_imports(root: Path, names) -> dict[str, dict]:
    """``{dotted module: {"files": [...], "optional": bool}}`` of every non-stdlib, non-first-party import
    (first party: the repository's top-level packages / modules and the importing file's sibling modules)."""
    first = {p.stem for p in root.iterdir() if p.suffix == ".py" or (p.is_dir() and any(p.glob("*.py")))}
    out: dict[str, dict] = {}
    for f in source_files(root, names):
        src = notebook_code(f) if f.suffix == ".ipynb" else f.read_text()
        siblings = {p.stem for p in f.parent.glob("*.py")}
        for mod, optional in imports_in(src):
            top = mod.split(".")[0]
            if top in sys.stdlib_module_names or top in first or top in siblings or top == "__future__":
                continue
            e = out.setdefault(mod, {"files": [], "optional": True})
            e["files"].append(str(f.relative_to(root)))
            e["optional"] &= optional
    return out


def _covers(module: str, provided: str) -> bool:
    return module == provided or module.startswith(provided + ".")


def owner(module: str, dists) -> str | None:
    """The distribution among ``dists`` (and MODULES) providing ``module``: the longest matching module name."""
    best, length = None, -1
    for d in set(dists) | set(MODULES):
        for m in modules_of(d):
            if _covers(module, m) and len(m) > length:
                best, length = d, len(m)
    return best


def audit(root: Path) -> list[str]:
    """Every problem found (empty when pyproject.toml and the imports agree)."""
    runtime, test = declared(root)
    problems = []
    for sources, dists, allowed, what in ((RUNTIME_SOURCES, runtime, runtime, "runtime"),
                                          (TEST_SOURCES, test, runtime | test, "test")):
        found = third_party_imports(root, sources)
        for d in sorted(dists - set(NOT_IMPORTED)):
            if not any(_covers(mod, m) for mod in found for m in modules_of(d)):
                problems.append(f"{what} dependency {d!r} is declared but never imported by {', '.join(sources)}")
        missing: dict[str, list] = {}  # one line per missing distribution (or unknown top-level module)
        for mod, e in sorted(found.items()):
            d = owner(mod, runtime | test)
            if d in allowed or mod.split(".")[0] in EXTERNAL or (
                    e["optional"] and (d in runtime | test or mod.split(".")[0] in OPTIONAL)):
                continue
            missing.setdefault(d or mod.split(".")[0], []).append((mod, e))
        for key, entries in missing.items():
            mod = min((m for m, _ in entries), key=len)
            files = sorted({f for _, e in entries for f in e["files"]})
            kind = "optional import" if all(e["optional"] for _, e in entries) else "import"
            problems.append(f"{kind} {mod!r} ({', '.join(files)}) is not declared as a {what} dependency"
                            + (f" (distribution {key!r})" if key in MODULES else ""))
    for d in NOT_IMPORTED:
        if d not in runtime | test:
            problems.append(f"NOT_IMPORTED names {d!r}, which pyproject.toml does not declare")
    return problems


# ---------------------------------------------------------------------------------------------- tests
def test_pyproject_declares_exactly_what_the_code_imports():
    problems = audit(ROOT)
    assert not problems, "\n".join(problems)


def test_the_audit_finds_unused_and_undeclared_packages(tmp_path):
    (tmp_path / "pyproject.toml").write_text(
        '[project]\nname = "x"\ndependencies = ["numpy>=2", "chex>=0.1", "mujoco==3.17.0", "Mujoco_MJX==3.17.0"]\n'
        '[project.optional-dependencies]\ntest = ["pytest>=8", "ipykernel>=6", "torch"]\n')
    (tmp_path / "dem_jax").mkdir()
    (tmp_path / "dem_jax" / "a.py").write_text(
        "import numpy as np\nfrom mujoco import mjx\nimport mediapy\nfrom mujoco.mjx.warp import types\n"
        "from dem_jax import b\nimport b\nimport os.path\n"
        "try:\n    import pynvml\n    import torch\nexcept ImportError:\n    pass\n"
        "try:\n    import fancy\nexcept Exception:\n    pass\n")
    (tmp_path / "dem_jax" / "b.py").write_text("")
    (tmp_path / "notebooks").mkdir()
    (tmp_path / "notebooks" / "n.ipynb").write_text(json.dumps({"cells": [
        {"cell_type": "code", "source": ["%matplotlib inline\n", "import seaborn\n"]},
        {"cell_type": "markdown", "source": ["import nothing"]}]}))
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "test_a.py").write_text("import pytest\nimport _helper\nimport numpy\nimport scipy\n")
    (tmp_path / "tests" / "_helper.py").write_text("")
    got = audit(tmp_path)
    text = "\n".join(got)
    assert "runtime dependency 'chex' is declared but never imported" in text
    assert "import 'mediapy' (dem_jax/a.py) is not declared as a runtime dependency" in text
    assert "'seaborn' (notebooks/n.ipynb)" in text
    # mujoco.mjx.warp needs warp-lang, which this pyproject lacks; mujoco.mjx itself is declared
    assert "'mujoco.mjx.warp' (dem_jax/a.py) is not declared as a runtime dependency (distribution 'warp-lang')" in text
    assert "optional import 'fancy'" in text and "pynvml" not in text
    assert "test dependency 'torch' is declared but never imported" in text
    assert "import 'scipy' (tests/test_a.py) is not declared as a test dependency" in text
    assert not any(w in text for w in ("'numpy'", "'b'", "'_helper'", "'os", "'pytest'", "ipykernel")), text
    assert len(got) == 7, text


def test_imports_in_reads_every_form():
    src = ("import a.b as c\nfrom d import e, f\nfrom . import g\nfrom .h import i\n"
           "def k():\n    import l\n    importlib.import_module('m.n')\n    importlib.util.find_spec('robosuite')\n"
           "try:\n    import o\nexcept (ValueError, ModuleNotFoundError):\n    import p\n")
    assert imports_in(src) == [("a.b", False), ("d", False), ("d.e", False), ("d.f", False), ("l", False),
                               ("m.n", False), ("robosuite", False), ("o", True), ("p", False)]


@pytest.mark.parametrize("dist", sorted(MODULES))
def test_module_map_agrees_with_the_installed_metadata(dist):
    """Each MODULES entry's top-level package is one the installed distribution ships (skipped if absent)."""
    try:
        md.distribution(dist)
    except md.PackageNotFoundError:
        pytest.skip(f"{dist} is not installed")
    owners = md.packages_distributions()
    for m in modules_of(dist):
        top = m.split(".")[0]
        if dist == "warp-lang" and m.startswith("mujoco."):
            init = Path(md.distribution("mujoco-mjx").locate_file("mujoco/mjx/warp/__init__.py"))
            assert any(mod.split(".")[0] == "warp" for mod, _ in imports_in(init.read_text())), init
            continue
        assert dist in {normalize(d) for d in owners.get(top, [])}, (dist, m, owners.get(top))
