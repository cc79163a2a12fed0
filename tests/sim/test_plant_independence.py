"""The simulator is an honest test: it shares no code with the estimators and the MPC, in either
direction (ARCHITECTURE.md, interfaces.md)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2] / "evade"
FORBIDDEN = ("evade.tyre", "evade.vehicle", "evade.vse", "evade.nav", "evade.control", "evade.linalg")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def _hits(names: set[str], prefixes: tuple[str, ...]) -> set[str]:
    return {n for n in names if any(n == p or n.startswith(p + ".") for p in prefixes)}


def test_sim_imports_no_estimator_or_controller_code() -> None:
    files = sorted((ROOT / "sim").rglob("*.py"))     # with the sensors package
    assert len(files) >= 20
    bad = {str(f.relative_to(ROOT)): _hits(_imports(f), FORBIDDEN) for f in files}
    assert not any(bad.values()), bad


def test_estimators_and_controller_do_not_import_the_sim() -> None:
    files = [ROOT / "tyre.py", ROOT / "vehicle.py", ROOT / "vse.py",
             *(ROOT / "nav").glob("*.py"), *(ROOT / "control").glob("*.py")]
    bad = {str(f.relative_to(ROOT)): _hits(_imports(f), ("evade.sim",)) for f in files if f.is_file()}
    assert not any(bad.values()), bad
