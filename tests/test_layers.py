"""The layers of the tree, and who may import whom: no cycle between packages,
the controller's loop never imports the plant or the tools, and the plant
imports only the wire, the model it shares, and the shared infrastructure."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
INFRA = {"hil.errors", "hil.paths", "hil.tables"}

#: What each package may import, beyond itself and the infrastructure.
ALLOWED = {
    "hil.wire": set(),
    "hil.inputs": {"hil.wire"},
    "hil.control": set(),
    "hil.config": {"hil.wire", "hil.inputs", "hil.control"},
    "hil.supervisor": {"hil.wire", "hil.inputs", "hil.control", "hil.config"},
    "hil.runtime": {"hil.wire", "hil.config", "hil.supervisor"},
    "hil.tools": {"hil.wire", "hil.inputs", "hil.control", "hil.config", "hil.supervisor", "hil.runtime", "plant"},
    "hil.campaign": {"hil.wire", "hil.control", "hil.config", "hil.supervisor", "hil.runtime", "hil.tools", "plant"},
    "hil.cli": {
        "hil.wire",
        "hil.control",
        "hil.config",
        "hil.supervisor",
        "hil.runtime",
        "hil.tools",
        "hil.campaign",
        "plant",
    },
    "plant": {"hil.wire", "hil.control"},
    "hil.errors": set(),
    "hil.paths": set(),
    "hil.tables": set(),
}
LOOP = ("hil.wire", "hil.inputs", "hil.control", "hil.config", "hil.supervisor", "hil.runtime")


def _package(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] == "plant":
        return "plant"
    if parts[0] != "hil" or len(parts) == 1:
        return None
    return f"hil.{parts[1]}"


def _imports() -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for path in [*ROOT.glob("hil/**/*.py"), *ROOT.glob("plant/*.py")]:
        module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        source = _package(module)
        if source is None:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            for name in names:
                target = _package(name)
                if target is not None and target != source:
                    found.setdefault(source, set()).add(target)
    return found


def test_every_package_imports_only_what_its_layer_allows():
    for source, targets in _imports().items():
        if source == "hil.__main__":
            continue
        assert source in ALLOWED, f"{source} is a package the layers do not know"
        wrong = targets - ALLOWED[source] - INFRA
        assert not wrong, f"{source} imports {sorted(wrong)}"


def test_the_loop_never_imports_the_plant_or_the_tools():
    for source, targets in _imports().items():
        if source in LOOP:
            assert not targets & {"plant", "hil.tools", "hil.cli"}, source


def test_there_is_no_cycle_between_packages():
    graph = _imports()

    def reaches(start, goal, seen=()):
        return any(t == goal or (t not in seen and reaches(t, goal, (*seen, t))) for t in graph.get(start, ()))

    assert not [p for p in graph if reaches(p, p)]
