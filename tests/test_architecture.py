"""The layers of ``scrimp_runtime`` import only downward (the subpackages' docstrings say what each may use)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

RUNTIME = Path(__file__).resolve().parent.parent / "scrimp_runtime"

# layer -> the project packages its modules may import (besides the standard library and numpy)
ALLOWED = {
    "world": {"scrimp_runtime.errors", "scrimp_runtime.world"},
    "env": {"scrimp_runtime.errors", "scrimp_runtime.world", "scrimp_runtime.env"},
    "planning": {"scrimp_runtime.errors", "scrimp_runtime.world", "scrimp_runtime.planning"},
    "fleet": {"scrimp_runtime.errors", "scrimp_runtime.console", "scrimp_runtime.world", "scrimp_runtime.planning", "scrimp_runtime.fleet"},
    # glue to other ecosystems, on top of the deployment path (the runtime's layers never import it)
    "integrations": {"scrimp_runtime.errors", "scrimp_runtime.world", "scrimp_runtime.planning", "scrimp_runtime.integrations"},
}
# third-party packages that only some layers may touch (even lazily, inside a function)
EXTERNAL = {"onnxruntime": {"planning"}, "zenoh": {"fleet"}, "pogema": {"integrations"}, "pogema_toolbox": {"integrations"},
            "gymnasium": {"integrations"}, "pydantic": {"integrations"}}
NEVER = {"torch", "training", "exporter", "fleet_sim", "onnx"}


def module_name(path: Path) -> str:
    parts = path.relative_to(RUNTIME.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> set[str]:
    return imports_in(path.read_text(), module_name(path), path.name == "__init__.py")


def imports_in(source: str, module: str, is_package: bool) -> set[str]:
    """Every module ``source`` imports anywhere in its body (lazy imports too), relative ones resolved."""
    package = module.split(".") if is_package else module.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            found.add(target)
            found.update(f"{target}.{alias.name}" for alias in node.names)  # "from . import x" imports x
    return found


def layer_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 and parts[1] in ALLOWED else None


MODULES = sorted(RUNTIME.rglob("*.py"))


def test_the_layers_are_subpackages():
    assert {p.relative_to(RUNTIME).parts[0] for p in MODULES if p.parent != RUNTIME} == set(ALLOWED)
    top = {p.stem for p in MODULES if p.parent == RUNTIME}
    assert top == {"__init__", "__main__", "errors", "console", "evaluation", "cli", "distributed"}


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(RUNTIME)))
def test_imports_run_downward(path):
    module = module_name(path)
    layer = layer_of(module) or (module.split(".")[1] if module.count(".") == 1 and module.split(".")[1] in ALLOWED else None)
    # (a subpackage's __init__ is "scrimp_runtime.<layer>": the same rules)
    for imported in imports_of(path):
        root = imported.split(".")[0]
        assert root not in NEVER, f"{module} imports {imported}: the runtime never imports {root}"
        if root in EXTERNAL:
            assert layer in EXTERNAL[root], f"{module} imports {root}, which only {sorted(EXTERNAL[root])} may use"
        if root == "scrimp_runtime" and layer is not None:
            project = ".".join(imported.split(".")[:2])
            if project in ("scrimp_runtime.maps", "scrimp_runtime.models"):
                continue
            assert project in ALLOWED[layer] or imported == "scrimp_runtime", (
                f"{module} (layer {layer}) imports {imported}; {layer} may import only {sorted(ALLOWED[layer])}"
            )


def test_the_scan_resolves_relative_and_lazy_imports():
    source = "from ..planning.planner import Planner\ndef f():\n    from . import rules\n    import zenoh\n"
    found = imports_in(source, "scrimp_runtime.world.grid", is_package=False)
    assert {"scrimp_runtime.planning.planner", "scrimp_runtime.world.rules", "zenoh"} <= found
    assert layer_of("scrimp_runtime.world.grid") == "world" and layer_of("scrimp_runtime.evaluation") is None


def test_the_deployment_path_loads_neither_torch_nor_zenoh_nor_the_trainer():
    code = (
        "import sys\n"
        "from scrimp_runtime import GridMap, Planner\n"
        "planner = Planner(GridMap.builtin('empty-10'), seed=0)\n"
        "planner.step({0: ((0, 0), (3, 3)), 1: ((5, 5), (0, 0))})\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'zenoh', 'training', 'exporter', 'fleet_sim'}))\n"
        "print(sorted(m for m in sys.modules if m.startswith('scrimp_runtime.fleet')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "[]" and out[1] == "[]"
