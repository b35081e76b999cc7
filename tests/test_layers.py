"""The storage boundary: storage builds on the neutral core (records, configs, the stage table) only, the core
imports nothing of the project but itself and nothing heavy, and storage's modules import each other without a
cycle (counting imports inside functions, which hide a cycle from a plain import but still tie the modules)."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORE = ("allocgen.pipeline.records", "allocgen.pipeline.config", "allocgen.pipeline.stages")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(("allocgen", *(parts[:-1] if parts[-1] == "__init__" else parts)))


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
    outside = {m: sorted(n for n in deps if n.startswith("allocgen.pipeline") and n not in CORE
                   and n != "allocgen.pipeline")
               for m, deps in graph.items()}
    assert not any(outside.values()), {m: v for m, v in outside.items() if v}


def test_storage_has_no_import_cycle() -> None:
    assert _cycles(_graph(("storage",))) == []


def test_the_core_imports_nothing_of_the_project_but_itself() -> None:
    for name in CORE:
        path = ROOT / (name.removeprefix("allocgen.").replace(".", "/") + ".py")
        project = _imports(path) & PROJECT
        assert project <= set(CORE), (name, sorted(project - set(CORE)))


def test_importing_the_core_loads_nothing_heavy() -> None:
    """In a fresh interpreter: the core loads no stage, no storage module, and none of the heavy libraries."""
    code = ("import sys; import " + ", ".join(CORE) + "\n"
            "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('allocgen', 'h5py', 'scipy', 'torch', 'ompl', 'numba', 'dask', 'distributed', 'open3d'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT, check=True)
    assert set(out.stdout.split()) == {"allocgen", "allocgen.pipeline", *CORE}, out.stdout


STAGE_LIBRARIES = ("numba", "scipy", "ompl", "osqp", "open3d", "torch")


def _loaded_after(code: str) -> set[str]:
    """Top-level and pipeline modules loaded in a fresh interpreter after running `code`."""
    code += ("\nimport sys; print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in "
             f"{STAGE_LIBRARIES!r} and '.' not in m or m.startswith('allocgen.pipeline.') "
             "or m in ('scipy.optimize', 'scipy.spatial', 'scipy.ndimage'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT, check=True)
    return set(out.stdout.split())


def test_the_build_driver_loads_no_stage_module() -> None:
    """The driver never runs a stage, it names `run_shard` for Dask (pickled by reference): importing
    pipeline.worker pulled in every stage (numba, scipy.optimize, ...), ~0.5 s of CPU in every build's driver."""
    from allocgen.pipeline.stages import STAGE_TABLE

    stage_modules = {"allocgen.pipeline." + f.removesuffix(".py").replace("/", ".") for s in STAGE_TABLE for f in s.modules}
    # the shard loop and the planner's seed streams are the driver's own
    stage_modules -= {"allocgen.pipeline.shardwork", "allocgen.pipeline.rng", "allocgen.pipeline.sources.__init__"}
    loaded = _loaded_after("import allocgen.pipeline.cli, allocgen.pipeline.driver, allocgen.pipeline.landing, "
                           "allocgen.pipeline.planning, allocgen.pipeline.progress, allocgen.pipeline.worker")
    assert "allocgen.pipeline.worker" in loaded  # the check sees what was imported
    assert not loaded & stage_modules, sorted(loaded & stage_modules)
    assert not loaded & set(STAGE_LIBRARIES), sorted(loaded & set(STAGE_LIBRARIES))


def test_the_stages_do_not_load_scipy_optimize() -> None:
    """scipy.optimize (~0.3 s of CPU to import) serves only the exact LP check `polytope.chebyshev_center`,
    which the label stage calls rarely: it is imported there, so a worker that never needs it never pays it."""
    from allocgen.pipeline.stages import STAGES

    loaded = _loaded_after("from allocgen.pipeline.stages import STAGE\n" + "".join(f"STAGE[{s!r}].load()\n" for s in STAGES))
    assert {"allocgen.pipeline.labels", "allocgen.pipeline.corridors", "numba", "scipy"} <= loaded  # the stages did load
    assert "scipy.optimize" not in loaded


def test_a_relabel_does_not_load_scipy_spatial() -> None:
    """A relabel runs the label stage only: `polytope`'s Qhull functions (prune, vertices, volume) import
    scipy.spatial (~0.25 s of CPU) where they run, which the label stage never does; it used to be a top import."""
    loaded = _loaded_after("from allocgen.pipeline.stages import STAGE\nSTAGE['labels'].load()\n"
                           "import allocgen.pipeline.worker\nimport allocgen.pipeline.polytope")
    assert {"allocgen.pipeline.labels", "allocgen.pipeline.polytope", "scipy"} <= loaded
    assert "scipy.spatial" not in loaded


def test_a_random_map_shard_does_not_load_scipy_spatial_or_ndimage() -> None:
    """Every stage of a random-map shard runs without scipy.spatial and scipy.ndimage (~0.05 s of CPU each per
    worker): the queries stage's exact clearance is `distance_field.PointBuckets`, not a k-d tree per tile,
    observed space casts rays (with a k-d tree of poses) only for scanned maps, and free-space components are
    `collision.connected_components`."""
    loaded = _loaded_after("from allocgen.pipeline.workflow import workflow_from_dict\n"
                           "from allocgen.pipeline.shardwork import plan_shards, compute_shard\n"
                           "wf = workflow_from_dict({'name': 'r', 'seed': 1, 'sources': [{'kind': 'random', 'name': 'r', "
                           "'n_tiles': 1}], 'queries': {'per_tile': 3}})\n"
                           "r = compute_shard(wf, plan_shards(wf)[0], None)\nassert r.samples, r.rejects")
    assert {"allocgen.pipeline.queries", "allocgen.pipeline.labels", "allocgen.pipeline.observed"} <= loaded
    assert not {"scipy.spatial", "scipy.ndimage"} & loaded


def test_no_module_imports_another_modules_private_name() -> None:
    """What modules share is public (minco's compile options, polytope's compiled kernels); a private name
    (`_x`) is its module's own: `from allocgen.pipeline.minco import _NJIT` tied three modules to one detail."""
    files = [p for pkg in ("allocgen", "pipeline", "storage") for p in (ROOT / pkg).rglob("*.py")]
    files += [ROOT / "examples" / "train_allocnet.py"]
    private = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("allocgen"):
                private += [f"{path.relative_to(ROOT)}: {node.module}.{a.name}" for a in node.names
                            if a.name.startswith("_") and a.name != "__version__"]
    assert not private, private


CODE_IMPORT = re.compile(r"(?:^|[\n;]\s*)(?:from|import) ((?:pipeline|storage)\b[\w.]*)")


def test_nothing_imports_the_bare_package_names() -> None:
    """The installed import package is `allocgen` alone: `import pipeline` / `from storage import ...` would
    work only in the source tree (and clash with a training repository's own `storage/`)."""
    files = [p for d in ("allocgen", "pipeline", "storage", "tests", "examples") for p in (ROOT / d).rglob("*.py")]
    bare = []
    for path in files:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        docstrings = {id(n.body[0].value) for n in ast.walk(tree)
                      if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef)) and n.body
                      and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            if isinstance(node, ast.Call) and ast.unparse(node.func).endswith("import_module") and node.args:
                names = [ast.unparse(node.args[0]).strip("f'\"")]  # importlib.import_module(f"pipeline.{x}")
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
                names = CODE_IMPORT.findall(node.value)  # code run in a subprocess: "from storage.dataset import"
            bare += [f"{path.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] in ("pipeline", "storage")]
    assert not bare, bare
