"""A report frame as text: the terminal (rich), Markdown, LaTeX or CSV.

Markdown and LaTeX carry the frame's title, notes and missing-run list (``df.attrs``); CSV is the data only.
"""

from __future__ import annotations

import io
import math
from typing import Any

import pandas as pd

from capctl.errors import UserError
from capctl.report.catalog import METRICS

__all__ = ["FORMATS", "render", "rich_table", "missing_lines"]

FORMATS = ("rich", "markdown", "latex", "csv")

_TEXT_COLUMNS = ("exp", "row", "description", "perturbations", "presets", "runs", "evals")


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _cells(df: pd.DataFrame, pm: str = "±") -> tuple[list[str], list[list[str]]]:
    """Display columns and cells: 4 decimals, signed diffs, mean ± std folded into one cell."""
    cols = [c for c in df.columns if not c.endswith(" std")]
    out = []
    for _, r in df.iterrows():
        cells = []
        for c in cols:
            v = r[c]
            if _is_num(v) and isinstance(v, float) and math.isnan(v):
                cells.append("-")
            elif c.endswith(" diff") and _is_num(v):
                cells.append(f"{v:+.4f}")
            elif c in METRICS or c.endswith(" paper"):
                s = r.get(f"{c} std", math.nan) if c in METRICS else math.nan
                cells.append(f"{v:.4f}" + (f" {pm} {s:.4f}" if _is_num(s) and not math.isnan(s) else ""))
            elif c == "T (s)" and _is_num(v):
                cells.append(f"{v:g}")
            elif c == "paper timesteps" and _is_num(v):
                cells.append(f"{int(v):,}")
            else:
                cells.append(str(v))
        out.append(cells)
    return cols, out


def missing_lines(df: pd.DataFrame) -> list[str]:
    return [str(m) for m in df.attrs.get("missing", [])]


def rich_table(df: pd.DataFrame):
    """A rich Table of a report frame (the title is the frame's).

    For the terminal the published value and the difference go under the measured one in the same
    cell, and the run and evaluation ids share a column, so that a ``--paper`` table fits 80 columns.
    """
    from rich import box
    from rich.table import Table
    from rich.text import Text

    cols, cells = _cells(df)
    paper = any(c.endswith(" paper") for c in cols)
    # the title as it is written (Text, not markup: "[imitation] ..." is a section of experiments.toml)
    t = Table(title=Text(df.attrs.get("title", "")), title_justify="left", box=box.SIMPLE_HEAD, collapse_padding=True,
              caption="each metric: measured / paper / measured - paper" if paper else None, caption_justify="left")
    idx = {c: i for i, c in enumerate(cols)}
    shown = [c for c in cols if not (c.endswith(" paper") or c.endswith(" diff") or c in ("runs", "evals"))]
    ids = "runs" in idx and "evals" in idx
    for c in shown:  # numbers never wrap nor get cut; the row label and the ids wrap at spaces
        text = c in _TEXT_COLUMNS and c != "exp"
        t.add_column("n" if c == "n_seeds" else c, justify="left" if c in _TEXT_COLUMNS else "right",
                     no_wrap=not text, overflow="fold")
    if ids:
        t.add_column("run/eval", justify="left", overflow="fold")
    for row in cells:
        out = []
        for c in shown:
            cell = Text(row[idx[c]].replace(" ± ", "\n± ") if c in METRICS else row[idx[c]])  # std: its own line
            if paper and c in METRICS:
                cell.append(f"\n{row[idx[c + ' paper']]}", style="dim")
                cell.append(f"\n{row[idx[c + ' diff']]}", style="dim italic")
            out.append(cell)
        if ids:
            runs, evals = row[idx["runs"]], row[idx["evals"]]
            out.append(Text(f"{runs}/{evals}" if " " not in runs + evals else f"{runs} / {evals}"))  # wraps at spaces
        t.add_row(*out)
    return t


def _md_escape(s: str) -> str:
    return s.replace("|", "\\|")


def _markdown(df: pd.DataFrame) -> str:
    cols, cells = _cells(df)
    lines = [f"**{_md_escape(df.attrs.get('title', ''))}**", ""] if df.attrs.get("title") else []
    align = ["---" if c in _TEXT_COLUMNS else "---:" for c in cols]
    lines.append("| " + " | ".join(_md_escape(c) for c in cols) + " |")
    lines.append("| " + " | ".join(align) + " |")
    for row in cells:
        lines.append("| " + " | ".join(_md_escape(c) for c in row) + " |")
    if not cells:
        lines.append("")
        lines.append("_No row yet: every run this table needs is missing._")
    for note in df.attrs.get("notes", []):
        lines += ["", f"_{_md_escape(note)}_"]
    miss = df.attrs.get("missing", [])
    if miss:
        lines += ["", "Missing runs:", ""]
        for m in miss:
            cmds = ", then ".join(f"`{c}`" for c in m.commands)
            lines.append(f"- experiment {m.exp}, {m.row}: {m.reason}" + (f": {cmds}" if cmds else ""))
    return "\n".join(lines) + "\n"


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                  "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def _tex(s: str) -> str:
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in s)


def _latex(df: pd.DataFrame) -> str:
    cols, cells = _cells(df, pm="PLUSMINUS")
    spec = "|".join("l" if c in _TEXT_COLUMNS else "r" for c in cols)
    head = [_tex(c).replace("(deg)", r"($^\circ$)") for c in cols]
    lines = [r"\begin{table}[htb]", r"    \centering", rf"    \begin{{tabular}}{{{spec}}}", r"        \hline",
             "        " + " & ".join(head) + r" \\", r"        \hline"]
    for row in cells:
        lines.append("        " + " & ".join(_tex(c).replace("PLUSMINUS", r"$\pm$") for c in row) + r" \\")
    lines += [r"        \hline", r"    \end{tabular}"]
    if df.attrs.get("title"):
        lines.append(rf"    \caption{{{_tex(df.attrs['title'])}}}")
    if df.attrs.get("name"):
        lines.append(rf"    \label{{tab:capctl-{df.attrs['name']}}}")
    lines.append(r"\end{table}")
    for note in df.attrs.get("notes", []):
        lines.append(f"% {note}")
    for m in df.attrs.get("missing", []):
        lines.append(f"% missing: {m}")
    return "\n".join(lines) + "\n"


def render(df: pd.DataFrame, fmt: str = "rich") -> str:
    """The frame as text: ``rich`` (the terminal table, plain), ``markdown``, ``latex`` or ``csv``.

    Markdown and LaTeX carry the title, notes and the missing-run list (LaTeX as comments); CSV is
    the data only, full precision, one line per row, with the std columns where there are several seeds.
    """
    if fmt == "csv":
        return df.to_csv(index=False)
    if fmt == "markdown":
        return _markdown(df)
    if fmt == "latex":
        return _latex(df)
    if fmt == "rich":
        from rich.console import Console

        buf = io.StringIO()
        con = Console(file=buf, width=240, force_terminal=False, color_system=None)
        con.print(rich_table(df))
        for note in df.attrs.get("notes", []):
            con.print(note, highlight=False)
        for line in missing_lines(df):
            con.print(f"missing: {line}", highlight=False, soft_wrap=True)
        return buf.getvalue()
    raise UserError(f"unknown format {fmt!r}; known: {', '.join(FORMATS)}")
