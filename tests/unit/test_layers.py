"""The package's structure: its import graph has no cycles, no module imports from a layer above
its own (nor a private name of another module), the public API is the documented objects, and no
module outside the model hard-codes the model's size."""

import ast
import importlib
import inspect
import re
from pathlib import Path

import pytest

import drakehand

PACKAGE_DIR = Path(drakehand.__file__).resolve().parent

# Layers, bottom up, each a name and its levels, bottom up. A level is one entry (a module or a
# subpackage, with everything inside it) or a tuple of peer entries, which do not import each other.
# A module may import its own entry and any entry of a lower level, of its own layer or of a lower
# one. An import made for annotations only (under ``if TYPE_CHECKING:``) may also reach a higher
# level of its own layer (``keypoints`` names ``ArmHandModel`` in a signature, while the model's
# reprojection reads ``Keypoints2D``), never a higher layer.
LAYERS = (
    ("base", (  # the shared mechanics: strict TOML, atomic files, locations, natural order,
        "drakehand.base",  # the keypoint-map type, the fork pool; nothing else of drakehand
    )),
    ("model", (  # the shared types and the model
        ("drakehand._camera_kernel", "drakehand.nan_median", "drakehand.workspace"),
        "drakehand.camera",
        ("drakehand.camera_kernels", "drakehand.keypoints", "drakehand.result"),  # result: holds refined cameras
        ("drakehand.model", "drakehand.instances"),  # instances: every person a detector returned
        ("drakehand.health",  # what "converged" requires: reads the model's kinematics and limits
         "drakehand.association"),  # the participant among the people in view: cameras and instances
        "drakehand.hand_sides",  # detected hands re-sided by their tracks (association) and chirality (model)
    )),
    ("io", (  # files in and out of the model's types
        "drakehand.io",
    )),
    ("methods", (
        "drakehand.side_assignment",  # a step both methods run; loads the shipped hand21 map (io)
        ("drakehand.two_stage", "drakehand.synthetic", "drakehand.detect"),  # detect: videos -> keypoint files
        "drakehand.end_to_end",  # initialised from the two-stage result, uses its triangulation
    )),
    ("study+viz", (
        ("drakehand.study", "drakehand.viz"),
    )),
    ("cli", (
        "drakehand.cli",
        "drakehand.__main__",
        "drakehand",  # the package's own __init__ (exactly): the public API, on top of everything
    )),
)

def module_name(path: Path) -> str:
    parts = ("drakehand",) + path.relative_to(PACKAGE_DIR).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_module(name: str) -> bool:
    relative = Path(*name.split(".")[1:]) if "." in name else Path()
    return (PACKAGE_DIR / relative).with_suffix(".py").is_file() or (
        PACKAGE_DIR / relative).with_suffix(".pyx").is_file() or (  # (a compiled extension's source)
        PACKAGE_DIR / relative / "__init__.py").is_file()


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the nodes inside ``if TYPE_CHECKING:`` blocks."""
    inside = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and (
                (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING")
                or (isinstance(node.test, ast.Attribute) and node.test.attr == "TYPE_CHECKING")):
            for statement in node.body:
                inside |= {id(n) for n in ast.walk(statement)}
    return inside


def imports_of(path: Path) -> dict[str, bool]:
    """The drakehand modules a file imports anywhere (module level, in functions, for typing):
    module -> whether it is imported for annotations only (every import of it under TYPE_CHECKING)."""
    tree = ast.parse(path.read_text(), str(path))
    typing_only = _type_checking_nodes(tree)
    out: dict[str, bool] = {}

    def add(module, node):
        out[module] = out.get(module, True) and id(node) in typing_only

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "drakehand":
                    add(a.name, node)
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import (use absolute drakehand.* imports)"
            if node.module and node.module.split(".")[0] == "drakehand":
                for alias in node.names:  # `from pkg import submodule` depends on the submodule
                    sub = f"{node.module}.{alias.name}"
                    add(sub if is_module(sub) else node.module, node)
    return out


def private_names_of(path: Path) -> set[str]:
    """The private names (``_x``, not dunders) of drakehand modules a file uses: imported
    (``from m import _x``) or read through an imported module (``m._x``), as ``module._x``."""
    tree = ast.parse(path.read_text(), str(path))
    modules: dict[str, str] = {}  # local name -> the drakehand module it is bound to
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "drakehand" and a.asname:
                    modules[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "drakehand":
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if is_module(sub):
                    modules[a.asname or a.name] = sub
                if a.name.startswith("_") and not a.name.startswith("__"):
                    out.add(sub)
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules
                and node.attr.startswith("_") and not node.attr.startswith("__")):
            out.add(f"{modules[node.value.id]}.{node.attr}")
    return out


PATHS = {module_name(p): p for p in sorted(PACKAGE_DIR.rglob("*.py"))}
GRAPH = {module: imports_of(path) for module, path in PATHS.items()}


def layer_of(module: str) -> tuple[int, int, str]:
    """(layer index, level index in the layer, the entry the module belongs to)."""
    best = None
    for rank, (_, levels) in enumerate(LAYERS):
        for level, entries in enumerate(levels):
            for entry in (entries,) if isinstance(entries, str) else entries:
                inside = module == entry or (entry != "drakehand" and module.startswith(entry + "."))
                if inside and (best is None or len(entry) > len(best[2])):
                    best = (rank, level, entry)
    assert best is not None, f"{module} is in no layer: add it to LAYERS"
    return best


def wrong_imports(graph: dict[str, dict[str, bool]]) -> list[str]:
    """Every import of ``graph`` (module -> {imported module: annotations only}) into a higher
    layer, a higher level of its own layer (but for annotations), or a peer entry of its level."""
    wrong = []
    for module, imported in sorted(graph.items()):
        rank, level, entry = layer_of(module)
        for target, typing_only in sorted(imported.items()):
            target_rank, target_level, target_entry = layer_of(target)
            allowed = (target_entry == entry or (target_rank, target_level) < (rank, level)
                       or (typing_only and target_rank == rank))
            if not allowed:
                wrong.append(f"{module} ({LAYERS[rank][0]}) imports {target} ({LAYERS[target_rank][0]}"
                             + (", a peer" if (target_rank, target_level) == (rank, level) else "")
                             + (", for annotations" if typing_only else "") + ")")
    return wrong


def test_every_module_is_in_a_layer_and_imports_only_downwards():
    wrong = wrong_imports(GRAPH)
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("module, target, typing_only", [
    ("drakehand.model.table", "drakehand.io.calibration", False),  # model -> io
    ("drakehand.base.strict_toml", "drakehand.model", False),  # base -> model
    ("drakehand.base.keypoint_maps", "drakehand.model", True),  # base -> model, for annotations
    ("drakehand.keypoints", "drakehand.io.keypoint_maps", False),  # a shared type -> io
    ("drakehand.io.keypoint_files", "drakehand.two_stage.triangulation", False),  # io -> methods
    ("drakehand.camera", "drakehand.keypoints", False),  # a higher level of its own layer
    ("drakehand.two_stage.pipeline", "drakehand.synthetic.tasks", False),  # a peer of its level
    ("drakehand.end_to_end.fit", "drakehand.study.metrics", True),  # methods -> study, for annotations
    ("drakehand.viz.overlay", "drakehand.cli", False),  # viz -> cli
])
def test_a_planted_upward_import_fails(module, target, typing_only):
    graph = {m: dict(imported) for m, imported in GRAPH.items()}
    graph[module][target] = typing_only
    wrong = wrong_imports(graph)
    assert len(wrong) == 1 and wrong[0].startswith(f"{module} ") and f" imports {target} " in wrong[0]


def test_downward_and_annotation_imports_in_a_layer_pass():
    graph = {"drakehand.io.calibration": {"drakehand.base.strict_toml": False, "drakehand.camera": False},
             "drakehand.keypoints": {"drakehand.model": True}, "drakehand.cli": {"drakehand.study.runner": False}}
    assert wrong_imports(graph) == []


def test_layers_are_in_order():
    assert [name for name, _ in LAYERS] == ["base", "model", "io", "methods", "study+viz", "cli"]
    assert layer_of("drakehand.base.forked_map")[0] == 0
    assert layer_of("drakehand.model.arm_hand")[0] == 1
    assert layer_of("drakehand.io.calibration")[0] == 2
    assert layer_of("drakehand.study.report")[0] > layer_of("drakehand.end_to_end.fit")[0]
    with pytest.raises(AssertionError, match="is in no layer"):
        layer_of("drakehand.utils")


def test_base_imports_nothing_above_it():
    above = {f"{m} imports {t}" for m, imported in GRAPH.items() if layer_of(m)[0] == 0
             for t in imported if layer_of(t)[0] != 0}
    assert not above, "\n".join(sorted(above))


def find_cycle(graph) -> list[str] | None:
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


def private_imports(paths: dict[str, Path]) -> set[tuple[str, str]]:
    """(module, another module's private name it uses); a private module (``_kernel``) may be
    imported by the modules of its own package."""
    out = set()
    for module, path in paths.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for name in private_names_of(path):
            owner = name.rpartition(".")[0]
            if owner != module and not (is_module(name) and owner == package):
                out.add((module, name))
    return out


def test_no_module_uses_another_modules_private_names():
    found = sorted(private_imports(PATHS))
    assert not found, "\n".join(f"{m} uses {n}" for m, n in found)


def test_private_name_check_finds_planted_uses(tmp_path):
    planted = tmp_path / "planted.py"
    planted.write_text("from drakehand.two_stage import block_least_squares as bls\n"
                       "from drakehand.io.keypoint_files import _positions\n"
                       "from drakehand import _camera_kernel\n"
                       "bls._free_mask(None)\nbls.solve\n")
    assert private_imports({"drakehand.viz.planted": planted}) == {
        ("drakehand.viz.planted", "drakehand.two_stage.block_least_squares._free_mask"),
        ("drakehand.viz.planted", "drakehand.io.keypoint_files._positions"),
        ("drakehand.viz.planted", "drakehand._camera_kernel"),  # another package's private module
    }
    assert private_imports({"drakehand.camera": planted}) >= {  # its own package's private module
        ("drakehand.camera", "drakehand.io.keypoint_files._positions")}
    assert ("drakehand.camera", "drakehand._camera_kernel") not in private_imports({"drakehand.camera": planted})


# The public API: each name of ``drakehand.__all__`` is the object its documented module defines.
PUBLIC = drakehand._PUBLIC


@pytest.mark.parametrize("name", sorted(PUBLIC))
def test_public_api_is_the_documented_objects(name):
    obj = getattr(drakehand, name)
    home = importlib.import_module(PUBLIC[name])
    assert obj is getattr(home, name), f"drakehand.{name} is not {PUBLIC[name]}.{name}"
    assert inspect.isclass(obj) or inspect.isfunction(obj), f"drakehand.{name}: {type(obj)}, not a class or function"
    assert obj.__name__ == name, f"drakehand.{name} is {obj.__name__} under another name"
    assert obj.__module__ == PUBLIC[name] or obj.__module__.startswith(PUBLIC[name] + "."), (
        f"drakehand.{name} is defined in {obj.__module__}, outside {PUBLIC[name]}")
    assert inspect.getdoc(obj), f"drakehand.{name} has no docstring"
    assert name in dir(drakehand)


def test_public_api_names_and_example():
    assert drakehand.__all__ == sorted(PUBLIC) + ["__version__"]
    assert re.fullmatch(r"\d+\.\d+\.\d+", drakehand.__version__)
    with pytest.raises(AttributeError, match="has no attribute 'fit'"):
        drakehand.fit  # noqa: B018
    example = re.search(r"from drakehand import \(?([^)\n]+(?:\n[^)\n]+)*)\)?", drakehand.__doc__)
    named = {n.strip() for n in example.group(1).replace("\n", ",").split(",") if n.strip()}
    assert named and named <= set(PUBLIC), f"the docstring's example imports {sorted(named - set(PUBLIC))}"


# No module outside the model hard-codes the model's size or tests coordinate names by prefix.
_SIZE_LITERAL = re.compile(r"\b34\b|startswith\(\s*[\"']thorax")


def test_no_model_size_literals_outside_the_model_table():
    hits = []
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if _SIZE_LITERAL.search(line):
                hits.append(f"{path.relative_to(PACKAGE_DIR.parent)}:{number}: {line.strip()}")
    assert not hits, "\n".join(hits)


MAX_MODULE_LINES = 700  # DESIGN.md section 8


def modules_over(limit: int, root: Path = PACKAGE_DIR) -> dict:
    """{path: lines} of the package's modules (and compiled extensions' sources) longer than ``limit``."""
    sources = sorted(list(root.rglob("*.py")) + list(root.rglob("*.pyx")))
    return {str(p.relative_to(root)): n for p in sources if (n := len(p.read_text().splitlines())) > limit}


def test_no_module_is_over_700_lines():
    assert modules_over(MAX_MODULE_LINES) == {}


def test_the_module_length_check_finds_a_long_module(tmp_path):
    (tmp_path / "short.py").write_text("x = 1\n" * 700)
    (tmp_path / "long.pyx").write_text("x = 1\n" * 701)
    assert modules_over(MAX_MODULE_LINES, tmp_path) == {"long.pyx": 701}
