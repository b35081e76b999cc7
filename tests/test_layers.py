"""The storage boundary: storage builds on the neutral core (records, configs, the stage table) only, the core
imports nothing of the project but itself and nothing heavy, and storage's modules import each other without a
cycle (counting imports inside functions, which hide a cycle from a plain import but still tie the modules)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORE = ("pipeline.records", "pipeline.config", "pipeline.stages")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module named by an import anywhere in the file (also inside functions), except under
    `if TYPE_CHECKING:` (annotations only, never run)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and ast.unparse(node.test).endswith("TYPE_CHECKING")
            for sub in node.body for n in ast.walk(sub)}
    names: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


PROJECT = {_module_name(p) for pkg in ("pipeline", "storage") for p in (ROOT / pkg).rglob("*.py")}


def _graph(packages: tuple[str, ...]) -> dict[str, set[str]]:
    files = {_module_name(p): p for pkg in packages for p in (ROOT / pkg).rglob("*.py")}
    return {m: {n for n in _imports(p) if n in PROJECT and n != m} for m, p in files.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_storage_imports_only_the_core_of_pipeline() -> None:
    graph = _graph(("storage",))
    outside = {m: sorted(n for n in deps if n.startswith("pipeline") and n not in CORE and n != "pipeline")
               for m, deps in graph.items()}
    assert not any(outside.values()), {m: v for m, v in outside.items() if v}


def test_storage_has_no_import_cycle() -> None:
    assert _cycles(_graph(("storage",))) == []


def test_the_core_imports_nothing_of_the_project_but_itself() -> None:
    for name in CORE:
        path = ROOT / (name.replace(".", "/") + ".py")
        project = _imports(path) & PROJECT
        assert project <= set(CORE), (name, sorted(project - set(CORE)))


def test_importing_the_core_loads_nothing_heavy() -> None:
    """In a fresh interpreter: the core loads no stage, no storage module, and none of the heavy libraries."""
    code = ("import sys; import " + ", ".join(CORE) + "\n"
            "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('pipeline', 'storage', 'h5py', 'scipy', 'torch', 'ompl', 'numba', 'dask', 'distributed', 'open3d'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT, check=True)
    assert set(out.stdout.split()) == {"pipeline", *CORE}, out.stdout


STAGE_LIBRARIES = ("numba", "scipy", "ompl", "osqp", "open3d", "torch")


def _loaded_after(code: str) -> set[str]:
    """Top-level and pipeline modules loaded in a fresh interpreter after running `code`."""
    code += ("\nimport sys; print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in "
             f"{STAGE_LIBRARIES!r} and '.' not in m or m.startswith('pipeline.') or m == 'scipy.optimize')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT, check=True)
    return set(out.stdout.split())


def test_the_build_driver_loads_no_stage_module() -> None:
    """The driver never runs a stage, it names `run_shard` for Dask (pickled by reference): importing
    pipeline.worker pulled in every stage (numba, scipy.optimize, ...), ~0.5 s of CPU in every build's driver."""
    from pipeline.stages import STAGE_TABLE

    stage_modules = {"pipeline." + f.removesuffix(".py").replace("/", ".") for s in STAGE_TABLE for f in s.modules}
    stage_modules -= {"pipeline.shardwork", "pipeline.rng", "pipeline.sources.__init__"}  # the shard loop, the planner's
    loaded = _loaded_after("import pipeline.cli, pipeline.driver, pipeline.landing, pipeline.planning, pipeline.progress, "
                           "pipeline.worker")
    assert "pipeline.worker" in loaded  # the check sees what was imported
    assert not loaded & stage_modules, sorted(loaded & stage_modules)
    assert not loaded & set(STAGE_LIBRARIES), sorted(loaded & set(STAGE_LIBRARIES))


def test_the_stages_do_not_load_scipy_optimize() -> None:
    """scipy.optimize (~0.3 s of CPU to import) serves only the exact LP check `polytope.chebyshev_center`,
    which the label stage calls rarely: it is imported there, so a worker that never needs it never pays it."""
    from pipeline.stages import STAGES

    loaded = _loaded_after("from pipeline.stages import STAGE\n" + "".join(f"STAGE[{s!r}].load()\n" for s in STAGES))
    assert {"pipeline.labels", "pipeline.corridors", "numba", "scipy"} <= loaded  # the stages did load
    assert "scipy.optimize" not in loaded
