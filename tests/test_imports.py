"""Imports sit at the top of their modules; an import inside a function is a lazy boundary that says why.

A start-up loads only what its command needs (issue 38: ``simulate --planner idm`` loads neither torch nor
rerun), so a few imports stay inside functions, each marked ``# lazy: REASON``. LAZY lists how many a
module may hold; a new one fails here until it is justified and counted. A CoPlanner tick on the CPU runs without
torch (core.runtime); torch's boundaries are what that path does not serve: the torch Generator (core.runtime),
collision guidance (core.strategies), the features' tensors (core.features), and the planner registry.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "coplanner_viz")
REASONS = ("torch", "scipy", "rerun", "viser", "tqdm", "matplotlib", "pyarrow", "ray", "onnx", "cli", "startup", "cycle")  # fmt: skip

LAZY = {  # module -> lazy imports it may hold (all marked "# lazy: REASON")
    "core/planners.py": 3,  # the registry builds each family: model planners (torch, the one boundary), baselines
    # (scipy), PDM-Closed (startup: its scorer stack)
    "core/graph_denoiser.py": 1,  # onnx (~1 s to import): only where a graph is built, not on a cached one
    "core/runtime.py": 2,  # torch: the torch Generator where the runtime does not serve; onnx(runtime): optional
    "core/features.py": 1,  # torch: the tensors of training and the torch Generator (a tick's are numpy)
    "core/strategies.py": 1,  # torch: collision guidance (core.plausibility)
    "core/geometry.py": 1,  # scipy
    "core/route.py": 1,  # scipy
    "core/families/splits.py": 1,  # cycle: the package imports splits, and the test-hard scan generates scenes
    "core/importers/av2.py": 5,  # an AV2 log's readers: pyarrow (feather, parquet), scipy (rotations, slerp)
    "coplanner_viz/errors.py": 2,  # cli: the error types' modules, on the error path only
    "coplanner_viz/app.py": 1,  # viser (the panel)
    "coplanner_viz/benchmark.py": 9,  # scipy (families), tqdm, ray, matplotlib
    "coplanner_viz/episode.py": 4,  # scipy (families), rerun
    "coplanner_viz/progress.py": 2,  # tqdm
    "coplanner_viz/rrd_contents.py": 2,  # rerun, pyarrow
}


def in_function_imports(path: Path) -> list[tuple[int, str]]:
    """(line, source text) of every import statement inside a function of the file."""
    text = path.read_text()
    lines = text.splitlines()
    out = set()
    for fn in ast.walk(ast.parse(text)):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    out.add((node.lineno, "\n".join(lines[node.lineno - 1 : node.end_lineno])))
    return sorted(out)


def modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_the_counter_sees_nested_imports():
    src = "import os\ndef f():\n    import json  # lazy: torch\n    def g():\n        from a import (\n            b,\n        )\n"
    path = ROOT / "tests" / "_imports_probe.py"
    path.write_text(src)
    try:
        found = in_function_imports(path)
    finally:
        path.unlink()
    assert [line for line, _ in found] == [3, 5]


def test_imports_inside_functions_are_the_listed_lazy_boundaries():
    problems = []
    for path in modules():
        rel = path.relative_to(ROOT).as_posix()
        found = in_function_imports(path)
        if len(found) != LAZY.get(rel, 0):
            problems.append(f"{rel}: {len(found)} in-function imports, LAZY allows {LAZY.get(rel, 0)}")
        for line, text in found:
            marks = [r for r in REASONS if f"# lazy: {r}" in text]
            if not marks:
                problems.append(f"{rel}:{line}: in-function import without '# lazy: REASON' ({', '.join(REASONS)})")
    assert not problems, "\n".join(problems)


def test_torch_has_its_listed_lazy_boundaries():
    """Every other module that needs torch imports it at the top and is reached only through these (or by
    commands that load a model anyway)."""
    marked = [
        path.relative_to(ROOT).as_posix()
        for path in modules()
        for _, text in in_function_imports(path)
        if "# lazy: torch" in text
    ]
    assert marked == ["core/features.py", "core/planners.py", "core/runtime.py", "core/strategies.py"]


@pytest.mark.parametrize(
    "argv,absent",
    [
        (["simulate", "scenarios/merge.json", "--ticks", "1", "--planner", "idm"], ("torch", "rerun", "viser", "tqdm")),
        (["import", "--help"], ("torch", "rerun", "viser", "tqdm", "pyarrow", "scipy.spatial.transform")),
        (["benchmark", "--help"], ("torch", "rerun", "viser", "tqdm", "pyarrow")),
    ],
)
def test_a_command_loads_only_what_it_needs(argv, absent):
    code = (
        "import sys\nfrom coplanner_viz.__main__ import main\n"
        "try:\n    rc = main(sys.argv[1:])\nexcept SystemExit as err:  # --help\n    rc = err.code\n"
        f"print(rc, *[m for m in {absent!r} if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code, *argv], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.splitlines()[-1] == "0", out.stdout[-300:]


def test_a_coplanner_tick_loads_no_torch():
    """``simulate --planner coplanner-refine`` plans on core.runtime: no torch, rerun, viser or tqdm (issue 38)."""
    from core.generator import Generator

    assert Generator.load().runtime() is not None  # its cache file, where this cache has none yet
    code = (
        "import sys\nfrom coplanner_viz.__main__ import main\n"
        "rc = main(['simulate', 'scenarios/merge.json', '--ticks', '2', '--planner', 'coplanner-refine'])\n"
        "print(rc, *[m for m in ('torch', 'rerun', 'viser', 'tqdm') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.splitlines()[-1] == "0", out.stdout[-300:]
