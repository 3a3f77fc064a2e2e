"""The package layout keeps its shape (docs/layout.md): modules a page or two, data flowing one way.

Read from the source with ``ast`` (nothing is imported), so every import counts: top-level ones and
those inside functions alike.
"""

from __future__ import annotations

import ast
from pathlib import Path

CAPCTL = Path(__file__).resolve().parents[1] / "capctl"
MAX_LINES = 550

# Modules allowed over MAX_LINES, each with its reason. One algorithm may be that long; a module of
# several jobs should be far shorter.
LONG_MODULES = {
    # issue 21: still to split
    "config.py": "issue 21: still to split (the TOML reader, specs and the perturbation factory)",
    "store/bundle.py": "issue 21: still to split (export, import, comparison)",
}

# Package-level import cycles that are known and still to be broken.
KNOWN_CYCLES = {
    frozenset({"config", "sim"}),  # issue 21: still to untangle (item 4: the simulator's spec into sim/)
}


def _modules() -> list[Path]:
    return sorted(CAPCTL.rglob("*.py"))


def _rel(path: Path) -> str:
    return path.relative_to(CAPCTL).as_posix()


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports (absolute names; ``from a import b`` counts as ``a`` and ``a.b``)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against the module's package
                pkg = ("capctl", *path.relative_to(CAPCTL).parts[:-1])
                up = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join((*up, base) if base else up)
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return out


def _imports_module(path: Path, name: str) -> bool:
    return any(m == name or m.startswith(name + ".") for m in _imports(path))


def _unit(module: str) -> str | None:
    """The top-level part of ``capctl`` a module belongs to (``capctl.store.repo`` -> ``store``)."""
    parts = module.split(".")
    if parts[0] != "capctl" or len(parts) < 2:
        return None
    unit = parts[1]
    return unit if (CAPCTL / unit).is_dir() or (CAPCTL / f"{unit}.py").is_file() else None


def test_no_module_is_over_the_limit_but_the_listed_ones():
    long = {_rel(p): n for p in _modules() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    new = {k: v for k, v in long.items() if k not in LONG_MODULES}
    assert not new, f"modules over {MAX_LINES} lines (split them, or list one algorithm with its reason): {new}"
    stale = [k for k in LONG_MODULES if k not in long]
    assert not stale, f"listed as over {MAX_LINES} lines but no longer are (take them off LONG_MODULES): {stale}"


def test_the_pipeline_stages_are_a_page_or_two():
    stages = sorted((CAPCTL / "pipeline").glob("*.py"))
    assert len(stages) >= 5
    assert all(len(p.read_text().splitlines()) <= 350 for p in stages), \
        {_rel(p): len(p.read_text().splitlines()) for p in stages}


def test_agents_and_sim_never_import_the_store():
    bad = [_rel(p) for d in ("agents", "sim") for p in sorted((CAPCTL / d).rglob("*.py"))
           if _imports_module(p, "capctl.store")]
    assert not bad, f"agents and sim must not import capctl.store: {bad}"


def test_run_specs_are_pure_values():
    """capctl/runs/ (a run's identity as typed specs) imports neither the store nor torch, SB3, imitation or MuJoCo."""
    bad = [(_rel(p), m) for p in sorted((CAPCTL / "runs").rglob("*.py"))
           for m in ("capctl.store", "capctl.pipeline", "capctl.queue", "torch", "stable_baselines3", "imitation",
                     "mujoco") if _imports_module(p, m)]
    assert (CAPCTL / "runs" / "specs.py").is_file() and not bad, f"capctl/runs must stay pure values: {bad}"


def test_the_tables_are_split_into_catalog_tables_render():
    """report/tables.py (746 lines, three jobs) became the catalog, the tables and their rendering."""
    sizes = {m: len((CAPCTL / "report" / f"{m}.py").read_text().splitlines()) for m in ("catalog", "tables", "render")}
    assert all(n <= 360 for n in sizes.values()), sizes


def test_reports_never_import_torch():
    bad = [_rel(p) for p in sorted((CAPCTL / "report").rglob("*.py")) if _imports_module(p, "torch")]
    assert not bad, f"capctl/report must not import torch: {bad}"


def _reach(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for nxt in graph.get(todo.pop(), ()):
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def test_no_import_cycle_between_packages():
    """The parts of ``capctl`` (packages and top-level modules) import each other one way only: every
    group of parts that reach each other (a strongly connected component) is a known one."""
    graph: dict[str, set[str]] = {}
    for p in _modules():
        src = _unit(".".join(("capctl", *p.relative_to(CAPCTL).with_suffix("").parts)))
        if src is None:
            continue
        graph.setdefault(src, set()).update(t for m in _imports(p) if (t := _unit(m)) not in (None, src))
    reach = {u: _reach(graph, u) for u in graph}
    groups = {frozenset({u} | {v for v in reach[u] if u in reach.get(v, ())}) for u in graph}
    cycles = {g for g in groups if len(g) > 1}
    assert cycles <= KNOWN_CYCLES, f"import cycles between packages: {sorted(map(sorted, cycles - KNOWN_CYCLES))}"


def test_the_checks_see_function_level_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from capctl.store import repo\n    import torch.nn\n")
    assert _imports_module(f, "capctl.store") and _imports_module(f, "torch")
    assert not _imports_module(f, "capctl.sim")
