"""The report directory of ``capctl report --all --out DIR``: every table (markdown and csv), every
figure the database supports, ``index.md`` and ``missing.md`` (what is lacking, and the commands that
make it).

Reads the store alone, as every report (no torch, no MuJoCo, no typer). The suggested commands are
written as the reports make them (``capctl train expert ...``); ``localize`` rewrites each one (the
CLI adds its global options, so a command reaches the same database).
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Sequence
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

from capctl.config import Matrix
from capctl.errors import CapctlError
from capctl.report.tables import Missing
from capctl.store.db import Store

__all__ = ["write_all", "missing_summary", "localized", "exp_spec", "missing_md"]

#: the options ``capctl queue --missing`` takes to select a report (what it can queue by itself)
QUEUE_MISSING_OPTIONS = frozenset({"--missing", "--table", "--baseline", "--ablation", "--exp", "--profile"})

Localize = Callable[[str], str]


def _same(cmd: str) -> str:
    return cmd


def localized(missing: Sequence[Missing], localize: Localize = _same) -> list[Missing]:
    """The missing entries with each command rewritten by ``localize``."""
    return [replace(m, commands=tuple(localize(c) for c in m.commands)) for m in missing]


def exp_spec(keys) -> str:
    """Experiment keys as ``capctl queue --exp`` reads them: runs of integers as ranges (``2-14,11:1e-2``)."""
    nums = sorted({int(k) for k in keys if str(k).isdigit()})
    parts, i = [], 0
    while i < len(nums):
        j = i
        while j + 1 < len(nums) and nums[j + 1] == nums[j] + 1:
            j += 1
        parts.append(str(nums[i]) if j == i else f"{nums[i]}-{nums[j]}" if j > i + 1 else f"{nums[i]},{nums[j]}")
        i = j + 1
    return ",".join(parts + [k for k in dict.fromkeys(keys) if not str(k).isdigit()])


def _args(selectors: dict[str, str | None], keep=lambda opt: True) -> list[str]:
    return [opt if val is None else f"{opt} {val}" for opt, val in selectors.items() if keep(opt)]


def missing_summary(missing: Sequence[Missing], selectors: dict[str, str | None], profile: str | None,
                    ablation: str | None = None, *, localize: Localize = _same,
                    queue_options: Collection[str] = QUEUE_MISSING_OPTIONS) -> str:
    """One line: how many runs are missing, the command that lists them and the one that queues them.

    ``selectors``: the report's own options (``{"--table": "3"}``, ``{"--baseline": None}``), to
    print the same report with ``--missing``; ``capctl queue`` gets those of them it knows
    (``queue_options``; without ``--missing`` among them, the experiments to queue by ``--exp``)."""
    n = len(missing)
    prof = [f"--profile {profile}"] if profile else []
    listing = localize(" ".join(["capctl report", *_args(selectors), *prof, "--missing"]))
    head = f"{n} run{'s' if n != 1 else ''} missing: `{listing}` lists them, "
    if "--missing" in queue_options:  # the queue makes exactly what a report lacks
        queue = localize(" ".join(["capctl queue --missing", *_args(selectors, lambda o: o in queue_options),
                                   *prof]))
        return head + f"`{queue}` queues them"
    abl = [f"--ablations {ablation}"] if ablation else []
    queue = localize(" ".join(["capctl queue --exp", exp_spec([m.exp for m in missing]), *abl, *prof]))
    return head + f"`{queue}` then `{localize('capctl run')}` makes them"


def missing_md(mi: Missing) -> str:
    """One missing run as a markdown list item, with the commands that make it."""
    cmds = ", then ".join(f"`{c}`" for c in mi.commands)
    return f"- experiment {mi.exp}, {mi.row}: {mi.reason}" + (f": {cmds}" if cmds else "")


def frame_selectors(name: str) -> dict[str, str | None]:
    """A report frame's name (``table3``, ``baseline``, ``ablation-algo``) as the report's options."""
    if name.startswith("table"):
        return {"--table": name[len("table"):]}
    if name.startswith("ablation-"):
        return {"--ablation": name[len("ablation-"):]}
    return {f"--{name}": None}


def _frame_ablation(name: str) -> str | None:
    return name[len("ablation-"):] if name.startswith("ablation-") else None


def write_all(st: Store, m: Matrix, outdir: Path, profile: str | None, *, localize: Localize = _same,
              queue_options: Collection[str] = QUEUE_MISSING_OPTIONS, note: str | None = None) -> Path:
    """Every table (markdown + csv), every figure the database supports, ``outdir/missing.md`` and
    ``outdir/index.md`` (returned). ``profile=None``: the reports' default profile. ``note``: a line
    that ``missing.md`` says under its title (where the commands' runs go, of a results bundle's report)."""
    from capctl import __version__
    from capctl.report import bars, curves, figbase, groups, tables, traces

    cat = tables.Catalog(st, m)
    prof, how = tables.resolve_profile(cat, profile)
    tdir, fdir = outdir / "tables", outdir / "figures"
    tdir.mkdir(parents=True, exist_ok=True)
    fdir.mkdir(parents=True, exist_ok=True)

    frames = [tables.table1(m)] + [tables.paper_table(cat, m, n, profile=prof, paper=True)
                                   for n in sorted(tables.PAPER_TABLES)]
    frames.append(tables.baseline_table(cat, m, profile=prof))
    frames += [tables.ablation_table(cat, m, kind, profile=prof) for kind in tables.ABLATIONS]

    lines = ["# capctl report", "",
             f"Database `{st.url}`, experiments `{m.path.name}`, {how}; capctl {__version__}, "
             f"written {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}.", "",
             "Every number is a mean over the six evaluation initial states (RMS, max, min in deg; duty cycle = "
             "fraction of T within 10 deg). Tables 2-6 print the paper's value and the difference "
             "(measured - paper) beside each measured one. What the tables and figures still lack, and the "
             "commands that make it: [missing.md](missing.md).", "", "## Tables", ""]
    eval_ids: list[int] = []
    todo = ["# Missing runs", "", f"What the report under `{outdir}` lacks ({how}), and the commands that make it.",
            ""] + ([note, ""] if note else [])
    for df in frames:
        name = df.attrs["name"]
        missing = localized(df.attrs.get("missing", []), localize)
        full = df.copy()
        full.attrs.update(df.attrs)
        full.attrs["missing"] = missing
        rows_only = df.copy()
        rows_only.attrs.update(df.attrs)
        rows_only.attrs["missing"] = []
        (tdir / f"{name}.md").write_text(tables.render(full, "markdown"), encoding="utf-8")
        (tdir / f"{name}.csv").write_text(tables.render(df, "csv"), encoding="utf-8")
        lines += [f"### {df.attrs['title']}", "", tables.render(rows_only, "markdown").split("\n", 2)[2].rstrip(),
                  ""]
        if missing:  # the rows first, then one line on what is missing; the list in missing.md
            line = missing_summary(missing, frame_selectors(name), prof, _frame_ablation(name), localize=localize,
                                   queue_options=queue_options)
            lines += [f"_{line}: [the list](missing.md#{name})_", ""]
            todo += [f'<a id="{name}"></a>', "", f"## {df.attrs['title']}", ""]
            todo += [missing_md(mi) for mi in missing] + [""]
        lines += [f"[csv](tables/{name}.csv) · [markdown](tables/{name}.md)", ""]
        if "evals" in df.columns:
            for cell in df["evals"]:
                eval_ids += [int(x) for x in str(cell).split() if x.isdigit()]

    figures: list[tuple[str, figbase.Figure]] = []
    skipped: list[str] = []
    for of in bars.SETS:  # the tables at a glance first
        try:
            figures.append(("At a glance: the tables as bars", bars.bars_figure(cat, m, of, prof, fdir)))
        except tables.NothingToReport:
            skipped.append(f"bars ({of})")
    for eid in dict.fromkeys(eval_ids):
        try:
            figures.append(("Evaluations: alpha(t) from the six initial states",
                            traces.trace_figure(cat, m, eid, fdir)))
        except CapctlError as exc:  # its trace is missing or changed: the report says so and goes on
            skipped.append(f"trace of evaluation run {eid} ({exc})")
    for group in groups.GROUPS:
        lacking = []
        for role in groups.ROLES:
            try:
                figures.append(("Experiment groups", groups.group_figure(cat, m, group, role, prof, fdir)))
            except tables.NothingToReport:
                lacking.append(role)
        if lacking:
            skipped.append(f"group {group} ({', '.join(lacking)})")
    curve_sets: list[tuple[str | None, list[str]]] = [(None, list(tables.LEARNER_EXPERIMENTS))]
    curve_sets += [(kind, list(tables.ABLATIONS[kind][0])) for kind in ("algo", "learner", "expert-buffer")]
    for abl, keys in curve_sets:
        try:
            figures.append(("Learning curves", curves.curves_figure(cat, m, keys, prof, abl, out_dir=fdir, band=True)))
        except tables.NothingToReport:
            skipped.append(f"curves ({abl or 'learner vs expert'})")

    lines += ["## Figures", ""]
    section = None
    fig_todo: list[str] = []
    for sec, fig in figures:
        if sec != section:
            lines += [f"### {sec}", ""]
            section = sec
        png = fig.paths[0].relative_to(outdir).as_posix()
        pdf = fig.paths[1].relative_to(outdir).as_posix() if len(fig.paths) > 1 else None
        lines += [f"![{fig.title}]({png})", "", f"_{fig.title}_" + (f" ([pdf]({pdf}))" if pdf else ""), ""]
        if fig.missing:
            n = len(fig.missing)
            lines += [f"_Not drawn: {n} panel{'s' if n != 1 else ''} or line{'s' if n != 1 else ''} whose runs are "
                      f"missing ([the list](missing.md#figures))._", ""]
            fig_todo += [f"### {fig.title}", ""] + [missing_md(mi) for mi in localized(fig.missing, localize)] + [""]
    if not figures:
        lines += ["_No figure yet: no evaluated run in this profile._", ""]
    if skipped:
        lines += [f"_Not drawn for want of any evaluated or trained run: {'; '.join(skipped)}._", ""]
    if fig_todo:
        todo += ['<a id="figures"></a>', "", "## Figures", ""] + fig_todo
    (outdir / "missing.md").write_text("\n".join(todo).rstrip() + "\n", encoding="utf-8")
    index = outdir / "index.md"
    index.write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")
    written = [tdir / f"{df.attrs['name']}.{ext}" for df in frames for ext in ("md", "csv")]
    written += [p for _, fig in figures for p in fig.paths] + [outdir / "missing.md", index]
    _prune(outdir, written)
    return index


MANIFEST = "manifest.txt"


def _prune(outdir: Path, written: list[Path]) -> None:
    """Remove what the last report into ``outdir`` wrote and this one did not (a figure of an
    experiment group that has since grown, say), then record what this one wrote in
    ``outdir/manifest.txt``. Only files a report listed there are ever removed."""
    manifest = outdir / MANIFEST
    now = sorted({p.relative_to(outdir).as_posix() for p in written})
    before = manifest.read_text(encoding="utf-8").split("\n")[2:] if manifest.is_file() else []
    for rel in set(before) - set(now):
        p = outdir / rel
        if rel and ".." not in Path(rel).parts and p.is_file():
            p.unlink()
    manifest.write_text("# the files `capctl report --all` wrote here; the next one removes those it no longer "
                        "writes\n\n" + "\n".join(now) + "\n", encoding="utf-8")
