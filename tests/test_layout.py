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
LONG_MODULES: dict[str, str] = {}

# Package-level import cycles that are known and still to be broken.
KNOWN_CYCLES: set[frozenset[str]] = set()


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


def test_the_store_modules_are_a_page_or_two():
    """The store's parts (repository, jobs, queries, records, migrations, the bundle's parts) stay short."""
    sizes = {_rel(p): len(p.read_text().splitlines()) for p in sorted((CAPCTL / "store").rglob("*.py"))}
    long = {k: n for k, n in sizes.items() if n > 350}
    assert not long, long


def test_agents_and_sim_never_import_the_store():
    bad = [_rel(p) for d in ("agents", "sim") for p in sorted((CAPCTL / d).rglob("*.py"))
           if _imports_module(p, "capctl.store")]
    assert not bad, f"agents and sim must not import capctl.store: {bad}"


def test_the_simulator_never_imports_the_matrix_reader():
    """One direction between ``sim`` and ``config``: the simulator's spec and the perturbation
    registry live in ``sim/`` and know nothing of TOML; the reader depends on them."""
    bad = [_rel(p) for p in sorted((CAPCTL / "sim").rglob("*.py")) if _imports_module(p, "capctl.config")]
    assert not bad, f"capctl/sim must not import capctl.config: {bad}"


def test_the_matrix_reader_is_modules_of_a_page_or_two():
    parts = sorted((CAPCTL / "config").glob("*.py"))
    assert len(parts) >= 4
    assert all(len(p.read_text().splitlines()) <= 350 for p in parts), \
        {_rel(p): len(p.read_text().splitlines()) for p in parts}


def test_sqlalchemy_is_imported_only_under_the_store():
    """All SQL is in ``capctl/store/`` (docs/layout.md): no other module imports SQLAlchemy at all,
    not even in a function (a URL is parsed by :func:`capctl.store.db.password_hidden`)."""
    bad = [_rel(p) for p in _modules() if CAPCTL / "store" not in p.parents and _imports_module(p, "sqlalchemy")]
    assert not bad, f"only capctl/store/ may import sqlalchemy: {bad}"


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


#: the modules that became several (one job each) and the names they still re-export, private ones too
SPLIT_SHIMS = {
    "report/plots.py": ("report", ("traces", "groups", "curves", "run_curves", "figbase"),
                        {"GROUPS", "ROLES", "CURVE_ABLATIONS", "EXPERT_REWARD", "LEARNER_REWARD", "RUN_METRICS",
                         "Figure", "load_trace", "resolve_evaluation", "trace_figure", "trace_stem",
                         "evaluation_figure", "write_evaluation_figure", "group_figure", "curves_figure",
                         "runs_figure", "_band", "_smooth", "_grid", "_cat", "_save", "_who", "_what", "_horizon",
                         "_trace_title", "_trainer", "_label", "_series_names", "_buffer_roles"}),
    "agents/imitate.py": ("agents", ("rollouts", "generators", "gail", "bc"),
                          {"RolloutStats", "make_venv", "generate_rollouts", "save_rollouts", "load_transitions",
                           "subset", "GailLearner", "build_gail", "GAIL_TRAINERS", "LearnerSAC", "LearnerSB3SAC",
                           "LearnerPPO", "ProcessedReward", "ReplayBufferRewardWrapper", "_TrueRewardCallback",
                           "_GlobalProgress", "_as_float_tensor", "train_bc", "bc_policy", "save_bc_policy",
                           "load_bc_policy", "bc_policy_function"}),
}


def _bound_names(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    return {a.asname or a.name for node in tree.body if isinstance(node, ast.ImportFrom) for a in node.names}


def test_the_figures_and_imitation_are_split_into_modules_of_one_job():
    """report/plots.py (487 lines: traces, groups, curves) and agents/imitate.py (430: rollouts, GAIL, BC)
    became modules of a page or two; the old modules only re-export, every name callers used."""
    for shim, (pkg, parts, names) in SPLIT_SHIMS.items():
        sizes = {p: len((CAPCTL / pkg / f"{p}.py").read_text().splitlines()) for p in parts}
        assert all(n <= 350 for n in sizes.values()), sizes
        tree = ast.parse((CAPCTL / shim).read_text())
        defs = [n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))]
        assert not defs, f"{shim} re-exports only: {defs}"
        assert names <= _bound_names(CAPCTL / shim), f"{shim} lacks {sorted(names - _bound_names(CAPCTL / shim))}"
        inner = [_rel(p) for p in _modules() if p != CAPCTL / shim
                 and _imports_module(p, "capctl." + shim.removesuffix(".py").replace("/", "."))]
        assert not inner, f"{inner} import {shim}: capctl imports from its parts (the re-export is for callers)"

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
    f.write_text("def f():\n    from capctl.store import repo\n    import torch.nn\n"
                 "    from sqlalchemy.engine import make_url\n")
    assert _imports_module(f, "capctl.store") and _imports_module(f, "torch") and _imports_module(f, "sqlalchemy")
    assert not _imports_module(f, "capctl.sim")


# ------------------------------------------------------------------------------------ the CLI is thin
CLI = CAPCTL / "cli"
#: what a command module may import of the CLI: the root app (state, store, progress) and the helpers
#: several commands share; ``app.py`` mounts the command modules, ``__init__`` re-exports the app
CLI_SHARED = {"capctl.cli", "capctl.cli.app", "capctl.cli._common"}


def _cli_imports_of_commands(path: Path) -> set[str]:
    """The CLI modules ``path`` imports beyond :data:`CLI_SHARED` (another command module's functions)."""
    return {m for m in _imports(path) if (m == "capctl.cli" or m.startswith("capctl.cli."))
            and m not in CLI_SHARED and not m.startswith(("capctl.cli.app.", "capctl.cli._common."))}


def _commands(path: Path) -> set[str]:
    """The functions of ``path`` that are typer commands or callbacks (``@x.command(...)``, ``@x.callback()``)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.FunctionDef):
            for d in node.decorator_list:
                f = d.func if isinstance(d, ast.Call) else d
                if isinstance(f, ast.Attribute) and f.attr in ("command", "callback"):
                    out.add(node.name)
    return out


def _called(path: Path) -> set[str]:
    """Every name ``path`` calls (``f(...)`` and ``x.f(...)`` count as ``f``)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Call):
            f = node.func
            out.add(f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else "")
    return out


def _command_calls(paths: list[Path]) -> dict[str, set[str]]:
    commands = set().union(*(_commands(p) for p in paths))
    return {p.name: hits for p in paths if (hits := _called(p) & commands)}


def test_cli_modules_import_no_other_command_module():
    """A command reuses another's work through the library (or a helper of ``cli/_common.py``), never
    by importing that command's module."""
    bad = {_rel(p): sorted(hits) for p in sorted(CLI.glob("*.py")) if p.name not in ("app.py", "__init__.py")
           and (hits := _cli_imports_of_commands(p))}
    assert not bad, f"CLI modules importing other command modules: {bad}"
    assert not _cli_imports_of_commands(CLI / "app.py") - {f"capctl.cli.{p.stem}" for p in CLI.glob("*.py")}


def test_no_command_calls_a_command():
    assert _commands(CLI / "report.py") >= {"report_cmd", "plot_trace_cmd"}  # the check sees the commands
    assert not _command_calls(sorted(CLI.glob("*.py"))), "a command function is called: call the library instead"


def _error_handlers(path: Path) -> list[str]:
    """``path:line`` of every ``except`` of a capctl error (CapctlError, UserError, ConfigError) that does
    more than fall back (a body of one ``return``)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ExceptHandler) and node.type is not None:
            names = {n.id if isinstance(n, ast.Name) else getattr(n, "attr", "") for n in ast.walk(node.type)}
            fallback = len(node.body) == 1 and isinstance(node.body[0], ast.Return)
            if names & {"CapctlError", "UserError", "ConfigError"} and not fallback:
                out.append(f"{_rel(path) if path.is_relative_to(CAPCTL) else path.name}:{node.lineno}")
    return out


def test_no_command_body_catches_capctl_error():
    """A CapctlError becomes its line and exit code at the app's edge only (``app._Edge``)."""
    bad = [h for p in sorted(CLI.glob("*.py")) for h in _error_handlers(p)]
    edge = [b for b in bad if b.startswith("cli/app.py:")]
    assert len(edge) == 2, bad  # the edge (_Edge.invoke) and main()'s backstop, one function between them
    assert bad == edge, f"command bodies catching CapctlError (the edge reports it): {bad}"


def test_the_cli_checks_see_a_command_calling_a_command(tmp_path):
    a = tmp_path / "a.py"
    a.write_text("@app.command('a')\ndef a_cmd():\n    pass\n")
    b = tmp_path / "b.py"
    b.write_text("from capctl.cli.a import a_cmd\nfrom capctl.cli._common import with_globals\n\n"
                 "@app.command('b')\ndef b_cmd():\n    a_cmd()\n")
    assert _command_calls([a, b]) == {"b.py": {"a_cmd"}}
    assert _cli_imports_of_commands(b) == {"capctl.cli.a", "capctl.cli.a.a_cmd"}
    c = tmp_path / "c.py"
    c.write_text("def c():\n    try:\n        x()\n    except UserError as exc:\n        fail(exc)\n"
                 "    try:\n        y()\n    except CapctlError:\n        return {}\n")
    assert _error_handlers(c) == ["c.py:4"]


#: the library below the CLI: its errors are worded for any caller (a worker, a script), not as flags
LIBRARY_MESSAGES = ("pipeline", "agents", "evaluation", "queue")


def _raised_texts(path: Path) -> list[tuple[int, str]]:
    """(line, text) of the message of every ``raise X("...")`` in ``path`` (an f-string's fields as ``{}``)."""
    def text(node) -> str:
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return node.value
        if isinstance(node, ast.JoinedStr):
            return "".join(text(v) if isinstance(v, ast.Constant) else "{}" for v in node.values)
        if isinstance(node, ast.BinOp):
            return text(node.left) + text(node.right)
        return ""

    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call) and node.exc.args:
            out.append((node.lineno, text(node.exc.args[0])))
    return out


def _flags_named(message: str) -> list[str]:
    """The ``--flag`` words of a message outside its quoted commands (`` `capctl ... --exp 1` ``)."""
    import re

    return re.findall(r"(?<![\w-])--[a-z][\w-]*", re.sub(r"`[^`]*`", "", message))


def test_library_errors_name_no_cli_flag():
    """``--timesteps must be > 0`` is the CLI's to say (it names the flag where it checks it); the
    library says ``timesteps must be > 0``. A suggested command in backticks may carry its flags."""
    bad = [f"{_rel(p)}:{line}: {msg}" for d in LIBRARY_MESSAGES for p in sorted((CAPCTL / d).rglob("*.py"))
           for line, msg in _raised_texts(p) if _flags_named(msg)]
    assert not bad, "library errors worded as CLI flags:\n" + "\n".join(bad)


def test_the_flag_check_sees_a_flag(tmp_path):
    f = tmp_path / "m.py"
    f.write_text('def f(n):\n    raise UserError(f"--timesteps {n} must be > 0")\n'
                 '    raise UserError("make it: `capctl train expert --exp 1`")\n')
    assert [(line, _flags_named(msg)) for line, msg in _raised_texts(f)] == [(2, ["--timesteps"]), (3, [])]


LAYOUT_DOC = CAPCTL.parent / "docs" / "layout.md"


def _named_in(doc: str, rel: str) -> bool:
    """Whether ``docs/layout.md`` names the module ``rel`` (``store/repo.py``): by its path in
    backticks, or by its file name on a row that names its package (``cli/train.py``, ``imitation.py``).
    The migration revisions are named together ("one revision per schema version")."""
    if rel.startswith("store/migrations/versions/"):
        return "`store/migrations/`" in doc
    package, _, name = rel.rpartition("/")
    return any(f"`{rel}`" in row or f"`capctl/{rel}`" in row
               or (package and f"`{name}`" in row and f"{package}/" in row)
               for row in doc.splitlines())


def test_layout_doc_names_every_module():
    """The README points to docs/layout.md for "every module in a line": a module added without its
    line there is a module no reader finds."""
    doc = LAYOUT_DOC.read_text()
    unnamed = [_rel(p) for p in _modules() if p.name != "__init__.py" and not _named_in(doc, _rel(p))]
    assert not unnamed, "modules docs/layout.md does not name:\n" + "\n".join(unnamed)


def test_the_layout_check_sees_a_module_left_out():
    doc = "| `cli/train.py`, `imitation.py` | commands |\n| `store/repo.py` | repository |\n"
    assert _named_in(doc, "cli/imitation.py") and _named_in(doc, "store/repo.py")
    assert not _named_in(doc, "cli/bundle.py") and not _named_in(doc, "queue/repo.py")
