"""The plugin's imports point down: the library below the policy never imports the policy or the commands.

Read from the source with `ast` (every import: top-level, inside functions and under TYPE_CHECKING alike),
so the check needs no optional dependency and a lazy import counts as much as an eager one.
"""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[2] / "lerobot_kanweflow"
ROOT = "lerobot_kanweflow"

# Lowest first. A module may import its own unit and the units of lower layers; the units of one layer
# do not import each other.
LAYERS = [
    {"constants"},
    {"model", "depth", "observation_checks", "cloud_layout", "config_compat", "optim", "width_presets"},
    {"envs", "export", "serving"},
    {"robots", "record"},
    {"policy"},
    {"__init__"},
    {"scripts"},
]
# The policy's top-level modules, one unit with `policy/`: they import each other.
POLICY_MODULES = {
    "configuration_kanweflow",
    "processor_kanweflow",
    "modeling_kanweflow",
    "checkpoint_calibration",
}


def unit_of(module: str) -> str:
    """`lerobot_kanweflow.depth.processor` -> "depth"; the policy's top-level modules -> "policy"."""
    parts = module.split(".")
    if len(parts) == 1:
        return "__init__"
    return "policy" if parts[1] in POLICY_MODULES else parts[1]


def layer_of(unit: str) -> int:
    (index,) = [i for i, layer in enumerate(LAYERS) if unit in layer]
    return index


def module_name(path: Path, package: Path) -> str:
    parts = path.relative_to(package.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, package: Path) -> set[str]:
    """The plugin modules `path` imports (`from pkg import submodule` names the submodule)."""
    module = module_name(path, package)
    parent = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name.split(".")[0] == ROOT}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = parent.split(".")[: len(parent.split(".")) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            if target.split(".")[0] != ROOT:
                continue
            for alias in node.names:
                submodule = Path(package.parent, *f"{target}.{alias.name}".split("."))
                is_module = submodule.with_suffix(".py").is_file() or (submodule / "__init__.py").is_file()
                found.add(f"{target}.{alias.name}" if is_module else target)
    return found - {module}


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    return {module_name(path, package): imports_of(path, package) for path in sorted(package.rglob("*.py"))}


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    return sorted(
        f"{module} -> {target}"
        for module, imported in graph.items()
        for target in imported
        if unit_of(target) != unit_of(module) and layer_of(unit_of(target)) >= layer_of(unit_of(module))
    )


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one module."""
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(module: str) -> None:
        index[module] = low[module] = len(index)
        stack.append(module)
        on_stack.add(module)
        for target in graph.get(module, ()):
            if target not in graph:
                continue
            if target not in index:
                visit(target)
                low[module] = min(low[module], low[target])
            elif target in on_stack:
                low[module] = min(low[module], index[target])
        if low[module] == index[module]:
            component = []
            while not component or component[-1] != module:
                component.append(stack.pop())
                on_stack.discard(component[-1])
            if len(component) > 1:
                cycles.append(sorted(component))

    for module in graph:
        if module not in index:
            visit(module)
    return cycles


def test_every_module_is_in_a_layer():
    units = {unit_of(module) for module in import_graph()}
    assert units <= set().union(*LAYERS), f"modules in no layer: {sorted(units - set().union(*LAYERS))}"


def test_imports_point_down():
    upward = upward_imports(import_graph())
    assert not upward, "imports that do not point down:\n" + "\n".join(upward)


def test_there_is_no_import_cycle():
    assert import_cycles(import_graph()) == []


def test_an_upward_lazy_import_and_the_cycle_it_closes_are_found(tmp_path):
    package = tmp_path / ROOT
    (package / "depth").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "depth" / "__init__.py").write_text("")
    (package / "configuration_kanweflow.py").write_text("from .depth import bad\n")
    (package / "depth" / "bad.py").write_text("def f():\n    from ..configuration_kanweflow import X\n")
    graph = import_graph(package)
    assert graph[f"{ROOT}.depth.bad"] == {f"{ROOT}.configuration_kanweflow"}
    assert upward_imports(graph) == [f"{ROOT}.depth.bad -> {ROOT}.configuration_kanweflow"]
    assert import_cycles(graph) == [[f"{ROOT}.configuration_kanweflow", f"{ROOT}.depth.bad"]]
