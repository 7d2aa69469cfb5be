"""Every command that README.md, docs/*.md and the tools' own docstrings (their ``--help``) show still parses.

A renamed flag, a value out of range, an unknown task, variant or config key in the docs fails here. Each
command goes through its tool's ``parse_args`` only (train.py: absl's flag parse of the config file with its
overrides, then ``check_config``): nothing is built, compiled or written.
"""
from __future__ import annotations

import ast
import importlib
import importlib.util
import re
import shlex
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
TOOLS = ["train.py", "evaluate.py", *(f"envs/{n}.py" for n in ("bench", "expert_eval", "view")),
         "dem_jax/data/collect.py",
         "dem_jax/bench/__main__.py", "dem_jax/serve/__main__.py", "dem_jax/training/curves.py",
         *(f"dem_jax/bench/{n}.py" for n in ("profiling", "training", "data", "evaluation")),
         *(f"benchmarks/{n}.py" for n in ("collect_record", "device_assets", "eval_split", "grasp_trace", "nav_trace",
                                             "host_overhead",
                                             "lerobot_conformance", "pack_wheels", "pix_fmt_psnr", "policy_call",
                                             "serve_latency", "vision_probe"))]
# placeholders the docs use, and what stands in for them here
PLACEHOLDERS = {"<run>": "runs/dem", "runs/<run>": "runs/dem", "<seed>": "0", "<T>": "OpenDrawer",
                "DIR": "/tmp/out", "PATH": "/tmp/out.json", "N": "2"}


def _shell_lines(text: str) -> list[str]:
    """Lines of ```bash / ```sh / bare fences (continuations joined) and `inline` spans, split at ``&&``."""
    lines, fence, block = [], None, []
    for line in text.splitlines():
        if line.startswith("```"):
            if fence is None:
                fence, block = line[3:].strip(), []
            else:
                if fence in ("", "bash", "sh", "console"):
                    lines += re.sub(r"\\\n\s*", " ", "\n".join(block)).splitlines()
                fence = None
        elif fence is not None:
            block.append(line)
    prose = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    lines += [re.sub(r"\s*\n\s*", " ", span) for span in re.findall(r"`([^`]+)`", prose)]
    return [part.strip() for line in lines for part in line.split("&&")]


def _docstring_lines(tool: str) -> list[str]:
    """Example lines of a tool's module docstring; grammar lines (``...``, `` | `` choices) are left out."""
    doc = re.sub(r"\\\n\s*", " ", ast.get_docstring(ast.parse((ROOT / tool).read_text())) or "")
    lines = [m.group(0) for m in re.finditer(r"python3? (-m \S+|\S+\.py)[^`\n]*", doc)]
    return [line for line in lines if "..." not in line and " | " not in line]


def _expand(argv: list[str]) -> list[list[str]]:
    """``[--opt x]`` -> ``--opt x``; ``a|b`` -> one command per alternative; placeholders filled in."""
    argv = [PLACEHOLDERS.get(a, a) for a in (t.strip("[]") for t in argv) if a]
    n = max((len(a.split("|")) for a in argv), default=1)
    return [[a.split("|")[min(i, len(a.split("|")) - 1)] for a in argv] for i in range(n)]


def documented_commands() -> list[tuple[str, list[str]]]:
    """(where, argv after ``python``) of every ``python -m M ...`` / ``python X.py ...`` shown."""
    sources = [(doc.name, _shell_lines(doc.read_text())) for doc in DOCS]
    sources += [(tool, _docstring_lines(tool)) for tool in TOOLS]
    found = []
    for where, lines in sources:
        for line in lines:
            m = re.match(r"(?:\S*/)?python3? (.*)", line)
            if not m:
                continue
            argv = shlex.split(m.group(1), comments=True)
            if argv[:2] in (["-m", "venv"], ["-m", "pytest"]):
                continue
            for i, cmd in enumerate(_expand(argv)):
                found.append((f"{where}: {line[:70]}" + (f" [{i}]" if i else ""), cmd))
    return found


def _load(target: str):
    """The module of ``-m pkg.mod`` or of a script path relative to the repository."""
    if target.endswith(".py"):
        path = ROOT / target
        assert path.is_file(), f"{target} does not exist"
        spec = importlib.util.spec_from_file_location("_doc_" + path.stem, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    module = importlib.import_module(target)
    if hasattr(module, "__path__"):   # python -m a package: its __main__
        module = importlib.import_module(target + ".__main__")
    return module


_TRAIN = {}


def _parse_train(args: list[str], monkeypatch) -> None:
    """train.py's own path: prepare_argv, absl's flag parse (config file + overrides), check_config."""
    from absl import flags

    from dem_jax.training.config_check import check_config
    if "module" not in _TRAIN:  # its flags are defined once per process
        monkeypatch.setattr(sys, "argv", ["train.py"])
        _TRAIN["module"] = _load("train.py")
    train = _TRAIN["module"]
    argv = train.prepare_argv(["train.py", *args])
    monkeypatch.setattr(sys, "argv", argv)  # config_flags reads the --config.* overrides from sys.argv
    try:
        flags.FLAGS(argv)
        check_config(train._CONFIG.value)
    finally:
        flags.FLAGS.unparse_flags()
        for name in [n for n in flags.FLAGS if n.startswith("config.")]:  # each parse defines its overrides
            delattr(flags.FLAGS, name)


def parse_command(argv: list[str], monkeypatch) -> None:
    """Parse ``python <argv>`` as its tool does before any work; raises or exits if the tool rejects it."""
    target, args = (argv[1], argv[2:]) if argv[0] == "-m" else (argv[0], argv[1:])
    if target == "train.py":
        return _parse_train(args, monkeypatch)
    module = _load(target)
    assert hasattr(module, "main"), f"{target} has no main()"
    if not hasattr(module, "parse_args"):  # a tool without options: it must be given none
        assert not args, f"{target} takes no arguments"
        return
    module.parse_args(args)


COMMANDS = documented_commands()


def _path(module: str) -> str:
    """The file ``python -m module`` runs."""
    path = module.replace(".", "/")
    return path + "/__main__.py" if (ROOT / path).is_dir() else path + ".py"


def test_the_docs_show_commands_of_every_tool():
    targets = {_path(argv[1]) if argv[0] == "-m" else argv[0] for _, argv in COMMANDS}
    assert set(TOOLS) <= targets, sorted(set(TOOLS) - targets)
    # the README's two set-up commands end in the main job and the tests
    readme = [line for line in _shell_lines((ROOT / "README.md").read_text())[:8] if "python" in line]
    assert readme[1].endswith("train.py --config dem.py:tiny") and readme[3].endswith("-m pytest"), readme


@pytest.mark.parametrize("argv", [c for _, c in COMMANDS], ids=[w for w, _ in COMMANDS])
def test_documented_command_parses(argv, monkeypatch, capsys):
    parse_command(argv, monkeypatch)


@pytest.mark.parametrize("argv", [
    ["evaluate.py", "--policy", "expert", "--episodes", "0"],
    ["evaluate.py", "--policy", "zero", "--tasks", "OpenDrawer,Nope"],
    ["evaluate.py", "--random-init", "dem.py:tiny", "--set", "model.hed=foo"],
    ["evaluate.py", "--random-init", "dem.py:tiny", "--set", "batch_size=0"],
    ["-m", "envs.bench", "--wrolds", "16"],
    ["-m", "dem_jax.data.collect", "--tasks", "OpenDrawr"],
    ["-m", "envs.expert_eval", "--seeds", "200"],  # not a multiple of --batch 16
    ["-m", "envs.view", "--task", "OpenDrawer"],  # neither --out nor --grid
    ["-m", "dem_jax.bench.training", "--config", "dem.py:tiny", "--config.total_steps=0"],
    ["-m", "dem_jax.bench.profiling", "--variant", "taps+pakced", "--out", "x"],
    ["-m", "dem_jax.bench.profiling"],  # --out is required
    ["-m", "dem_jax.bench", "latency", "--variants", "taps,nope"],
    ["-m", "dem_jax.serve", "--checkpoint", "runs/dem", "--max-batch", "0"],
    ["-m", "dem_jax.serve", "--random-init", "dem.py:tiny", "--step", "3"],
])
def test_a_stale_command_fails(argv, monkeypatch, capsys):
    with pytest.raises(SystemExit) as e:
        parse_command(argv, monkeypatch)
    assert e.value.code != 0


@pytest.mark.parametrize("argv,error", [
    (["train.py", "--config", "dem.py:tiny", "--config.batch_size=0"], ValueError),  # ConfigError
    (["train.py", "--config", "dem.py:tiny", "--config.batch_sise=8"], KeyError),  # ConfigKeyError
    (["train.py", "--config", "dem.py:tiny", "--work_dir", "x"], Exception),  # absl's UnrecognizedFlagError
    (["benchmarks/device_assets.py", "--out", "x"], AssertionError),  # takes no arguments
    (["benchmarks/no_such_tool.py"], AssertionError),
])
def test_a_stale_command_fails_to_parse(argv, error, monkeypatch):
    with pytest.raises(error):
        parse_command(argv, monkeypatch)
