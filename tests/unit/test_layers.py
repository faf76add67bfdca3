"""The package's structure: its import graph has no cycles, no module imports from a layer above
its own, the public API resolves, and no module outside the model hard-codes the model's size."""

import ast
import re
from pathlib import Path

import pytest

import drakehand

PACKAGE_DIR = Path(drakehand.__file__).resolve().parent

# Layers, bottom first: a module may import its own subpackage, the bottom layer, and any layer
# below its own; never a layer above, nor a peer subpackage of its own layer.
LAYERS = (
    ("drakehand.camera", "drakehand.camera_kernels", "drakehand._camera_kernel", "drakehand.keypoints",
     "drakehand.nan_median", "drakehand.result", "drakehand.health", "drakehand.io", "drakehand.model",
     "drakehand.side_assignment", "drakehand.workspace"),
    ("drakehand.detect", "drakehand.two_stage", "drakehand.synthetic"),  # detect: videos -> keypoint files
    ("drakehand.end_to_end",),  # initialised from the two-stage result
    ("drakehand.study", "drakehand.viz"),
    ("drakehand.cli",),
    ("drakehand.__main__",),
    ("drakehand",),  # the package's own __init__ (exactly): the public API, on top of everything
)


def module_name(path: Path) -> str:
    parts = ("drakehand",) + path.relative_to(PACKAGE_DIR).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_module(name: str) -> bool:
    relative = Path(*name.split(".")[1:]) if "." in name else Path()
    return (PACKAGE_DIR / relative).with_suffix(".py").is_file() or (
        PACKAGE_DIR / relative).with_suffix(".pyx").is_file() or (  # (a compiled extension's source)
        PACKAGE_DIR / relative / "__init__.py").is_file()


def imports_of(path: Path) -> set[str]:
    """The drakehand modules a file imports anywhere (module level, in functions, for typing)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "drakehand"}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import (use absolute drakehand.* imports)"
            if node.module and node.module.split(".")[0] == "drakehand":
                for alias in node.names:  # `from pkg import submodule` depends on the submodule
                    sub = f"{node.module}.{alias.name}"
                    out.add(sub if is_module(sub) else node.module)
    return out


GRAPH = {module_name(p): imports_of(p) for p in sorted(PACKAGE_DIR.rglob("*.py"))}


def layer_of(module: str) -> tuple[int, str]:
    """(layer index, the layer entry the module belongs to)."""
    best = None
    for rank, entries in enumerate(LAYERS):
        for entry in entries:
            inside = module == entry or (entry != "drakehand" and module.startswith(entry + "."))
            if inside and (
                    best is None or len(entry) > len(best[1])):
                best = (rank, entry)
    assert best is not None, f"{module} is in no layer: add it to LAYERS"
    return best


def test_every_module_is_in_a_layer_and_imports_only_downwards():
    wrong = []
    for module, imported in GRAPH.items():
        rank, entry = layer_of(module)
        for target in imported:
            target_rank, target_entry = layer_of(target)
            allowed = target_rank < rank or target_entry == entry or target_rank == 0 == rank
            if not allowed:
                wrong.append(f"{module} (layer {rank}) imports {target} (layer {target_rank})")
    assert not wrong, "\n".join(wrong)


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for target in sorted(graph.get(node, ())):
            if state.get(target) == 1:
                return stack[stack.index(target):] + [target]
            if target not in state:
                cycle = visit(target)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def test_import_graph_has_no_cycle():
    cycle = find_cycle(GRAPH)
    assert cycle is None, " -> ".join(cycle)


def test_cycle_finder_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert find_cycle(graph) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_layers_catch_an_upward_import(monkeypatch):
    assert layer_of("drakehand.model.arm_hand")[0] == 0
    assert layer_of("drakehand.study.report")[0] > layer_of("drakehand.end_to_end.fit")[0]
    with pytest.raises(AssertionError, match="is in no layer"):
        layer_of("drakehand.utils")


@pytest.mark.parametrize("name", drakehand.__all__)
def test_public_api_resolves(name):
    assert getattr(drakehand, name) is not None
    assert name in dir(drakehand)


# No module outside the model hard-codes the model's size or tests coordinate names by prefix.
_SIZE_LITERAL = re.compile(r"\b34\b|startswith\(\s*[\"']thorax")


def test_no_model_size_literals_outside_the_model_table():
    hits = []
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if _SIZE_LITERAL.search(line):
                hits.append(f"{path.relative_to(PACKAGE_DIR.parent)}:{number}: {line.strip()}")
    assert not hits, "\n".join(hits)
