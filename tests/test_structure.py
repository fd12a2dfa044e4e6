"""The code's shape: the import graph has no circle, the parts keep their boundaries, the worker
processes (not their importers) set single-threaded BLAS, and both command lines document themselves."""

import ast
import os
import subprocess
import sys
import typing
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "simworker", "trainer")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports, at the top or inside functions (every import counts,
    lazy ones too: a circle through a function-level import is still a circle)."""
    files = {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {m: set() for m in files}
    for mod, path in files.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = mod.split(".")[: len(mod.split(".")) - node.level + (1 if is_pkg else 0)]
                    prefix = ".".join(base + ([node.module] if node.module else []))
                else:
                    prefix = node.module
                # "from pkg import sub" imports the submodule pkg.sub when there is one
                targets = [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in files else prefix for a in node.names]
            else:
                continue
            for t in targets:
                while t and t not in files:  # "import a.b.c" of a name inside a module: the module
                    t = t.rpartition(".")[0]
                if t and t != mod:
                    graph[mod].add(t)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_circle():
    graph = import_graph()
    assert len(graph) > 80 and "trainer.commands.train" in graph
    assert graph["trainer.cli"] >= {"trainer.commands"}  # the parser reaches the commands ...
    assert not any(m.startswith("trainer.commands") or m == "trainer.cli"
                   for dep in ("trainer.demo", "trainer.evaluation.evaluate", "trainer.training.train", "trainer.training.algorithm")
                   for m in graph[dep])  # ... and the domain modules never reach back
    assert cycles(graph) == []


def test_the_circle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def reach(graph: dict[str, set[str]], mod: str) -> set[str]:
    """Every project module reachable from ``mod``."""
    seen, todo = set(), [mod]
    while todo:
        for n in graph[todo.pop()]:
            if n not in seen:
                seen.add(n)
                todo.append(n)
    return seen


def test_the_parts_keep_their_boundaries():
    graph = import_graph()
    for mod in graph:
        top = mod.split(".")[0]
        if top == "protocol":
            assert not {m.split(".")[0] for m in reach(graph, mod)} - {"protocol"}, mod
        if top == "simworker":
            assert not {m.split(".")[0] for m in reach(graph, mod)} & {"trainer"}, mod
    for path in (ROOT / "simworker").rglob("*.py"):
        tree = ast.parse(path.read_text())
        names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        names |= {(n.module or "").split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        assert not names & {"torch", "torchvision", "trainer"}, path


def test_the_label_client_reaches_no_data_set_training_or_pictures():
    """trainer.labels sits under everything that uses labels: it reaches the hand and object models only."""
    graph = import_graph()
    above = ("trainer.data", "trainer.training", "trainer.evaluation", "trainer.pictures", "trainer.models",
             "trainer.refine", "trainer.deepsim", "trainer.commands", "trainer.demo", "trainer.cli")
    for mod in (m for m in graph if m.startswith("trainer.labels")):
        bad = sorted(m for m in reach(graph, mod) if m.startswith(above))
        assert not bad, (mod, bad)


def test_importing_simworker_leaves_the_importers_threads_alone_and_its_processes_use_one():
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                             "MKL_NUM_THREADS")}
    code = "import os, simworker, simworker.engine; print(os.environ.get('OMP_NUM_THREADS'))"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
    assert p.returncode == 0 and p.stdout.strip() == "None", p.stderr
    code = ("import os, runpy, sys; sys.argv = ['simworker', 'profiles'];"
            "from simworker.entry import main; main(); print(os.environ['OMP_NUM_THREADS'])")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
    assert p.returncode == 0 and p.stdout.strip().splitlines()[-1] == "1", p.stderr
    from simworker.entry import single_thread_env

    assert single_thread_env({"OMP_NUM_THREADS": "4"}) == {"OMP_NUM_THREADS": "4", "OPENBLAS_NUM_THREADS": "1",
                                                           "MKL_NUM_THREADS": "1"}  # a user's value is kept


@pytest.mark.parametrize("cli", ["simworker", "trainer"])
def test_both_command_lines_have_a_version_and_show_defaults(cli):
    p = subprocess.run([sys.executable, "-m", cli, "--version"], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0 and p.stdout.strip() == f"{cli} (deepsimho) 0.1.0"
    sub = "serve" if cli == "simworker" else "label"
    p = subprocess.run([sys.executable, "-m", cli, sub, "--help"], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0 and "(default: default)" in p.stdout and "(default: 30.0)" in p.stdout.replace(
        "120.0", "30.0")


def test_every_option_of_both_command_lines_has_help():
    from simworker.cli import build_parser as worker_parser
    from trainer.cli import build_parser as trainer_parser

    missing = []
    for parser in (worker_parser(), trainer_parser()):
        subs = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"][0]
        for name, p in subs.choices.items():
            for a in p._actions:
                if a.help is None and a.dest != "help":
                    missing.append(f"{parser.prog} {name} {'/'.join(a.option_strings) or a.dest}")
    assert missing == []


def test_the_config_literals_are_the_registries():
    from trainer.training.config import DataConfig, DeepSimConfig
    from trainer.data import DATASETS
    from trainer.deepsim.models import VARIANTS
    from trainer.deepsim.nearfield import NEAR_FIELD_VARIANTS

    assert set(typing.get_args(typing.get_type_hints(DeepSimConfig)["variant"])) == set(VARIANTS) | set(NEAR_FIELD_VARIANTS)
    assert set(typing.get_args(typing.get_type_hints(DataConfig)["kind"])) == set(DATASETS)


def test_the_training_docs_name_every_configuration_key():
    import dataclasses

    from trainer.training.config import SECTIONS, TrainConfig

    text = (ROOT / "docs" / "training.md").read_text()
    keys = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in SECTIONS]
    keys += [f"{s}.{f.name}" for s, cls in SECTIONS.items() for f in dataclasses.fields(cls)]
    missing = [k for k in keys if f"`{k}`" not in text and f"`{k.split('.')[-1]}`" not in text]
    assert missing == []


def test_the_environment_variables_read_are_documented():
    import re

    text = (ROOT / "docs" / "environment.md").read_text()
    found = set()
    for path in [*ROOT.glob("protocol/**/*.py"), *ROOT.glob("simworker/**/*.py"), *ROOT.glob("trainer/**/*.py"),
                 *ROOT.glob("scripts/*.sh"), *ROOT.glob("deploy/*Dockerfile")]:
        src = path.read_text()
        found |= set(re.findall(r"\b(DEEPSIMHO_[A-Z_]+|MUJOCO_GL|[A-Z]+_NUM_THREADS|ZENOH_CONNECT|SIMWORKER_PROCS)\b",
                                src))
    assert "DEEPSIMHO_CACHE_DIR" in found and not [v for v in found if f"`{v}`" not in text]


def test_the_trainer_parser_loads_no_torch():
    """Building every subcommand's parser (what --help and a usage error need) imports no torch: a
    regression here cost every `trainer` invocation seconds."""
    code = ("import sys; from trainer.cli import build_parser; build_parser(); "
            "assert 'torch' not in sys.modules, sorted(m for m in sys.modules if m.startswith('trainer'))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
