"""``capctl export`` and ``capctl import``: results bundles (docs/bundles.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from capctl.cli.app import app, bundle_in_use, console, int_list, results_dir, store
from capctl.errors import UserError


def _mb(n: int) -> str:
    return f"{n / 2**20:.2f} MB"


def _kinds(d: dict[str, int]) -> str:
    return ", ".join(f"{n} {k}" for k, n in sorted(d.items())) or "none"


@app.command("export")
def export_cmd(
    out: Annotated[Path, typer.Option("--out", "-o", help="bundle directory (created, or extended if a bundle)")],
    profile: Annotated[str | None, typer.Option("--profile", "-p", help="only runs of this profile")] = None,
    exp: Annotated[str | None, typer.Option("--exp", "-e", help="only these experiments (e.g. 1,2,11:1e-2)")] = None,
    run: Annotated[str | None, typer.Option("--run", "-r", help="only these runs (ids, e.g. 3,7)")] = None,
    queued: Annotated[bool, typer.Option("--queued", help="only runs the queue's done jobs made (a campaign's, "
                                                          "not what was trained beside it by hand)")] = False,
) -> None:
    """Write finished runs (with their evaluations and what they depend on) as a results bundle."""
    from capctl.store import bundle

    if run is not None and (profile is not None or exp is not None or queued):
        raise UserError("give either --run IDS or --profile/--exp/--queued filters, not both")
    ids = int_list(run, "--run") if run is not None else None
    if ids is not None and not ids:
        raise UserError("--run needs at least one run id")
    exps = [e.strip() for e in exp.split(",") if e.strip()] if exp is not None else None
    if exps is not None and not exps:
        raise UserError("--exp needs at least one experiment")
    rep = bundle.export_bundle(store(create=False), out, profile=profile, exps=exps, run_ids=ids, queued=queued)
    m = rep.merge
    console.print(f"bundle {rep.out}: {m.n_added} run(s) added ({_kinds(m.added)}), {m.matched} already there; "
                  f"{m.files_written} file(s) written ({_mb(m.bytes_written)})", highlight=False, soft_wrap=True)
    console.print(f"it holds {_kinds(rep.runs)}: {rep.files} files ({_mb(rep.file_bytes)}) and {bundle.DB_FILE} "
                  f"({_mb(rep.db_bytes)}); largest file {_mb(rep.largest_file)}", highlight=False, soft_wrap=True)
    if rep.left_out:
        console.print("left out: " + ", ".join(f"{k} ({n} file(s), {_mb(b)})"
                                               for k, (n, b) in sorted(rep.left_out.items())),
                      highlight=False, soft_wrap=True)


@app.command("import")
def import_cmd(
    bundle_dir: Annotated[Path, typer.Argument(help="a bundle directory (written by capctl export)",
                                               show_default=False)],
    db: Annotated[str | None, typer.Option("--db", help="SQLAlchemy URL of the database to merge into "
                                                        "(default: capctl's --db / CAPCTL_DB / <results>)")] = None,
) -> None:
    """Merge a results bundle into a database; its files go to the results directory (--results)."""
    from capctl.store import bundle

    bundle.open_bundle(bundle_dir).dispose()  # not a bundle: one line, before the target is created
    into = bundle_in_use(db)
    if into is not None and into.resolve() != bundle_dir.resolve():
        # a bundle grows through an export, which keeps its bundle.json in step (importing into itself
        # adds nothing, and is left as the no-op it is)
        raise UserError(f"{into} is a results bundle: one bundle is merged into another by exporting it there, "
                        f"which keeps its bundle.json in step: `capctl --results {bundle_dir} export --out {into}`; "
                        f"nothing was written")
    target = store(url=db, announce=False, writes=False)  # its line of success names the database
    try:
        rep = bundle.import_bundle(target, bundle_dir)
    finally:
        target.dispose()
    console.print(f"imported {bundle_dir} into {target.url}: {rep.n_added} run(s) added ({_kinds(rep.added)}), "
                  f"{rep.matched} already there; {rep.files_written} file(s) copied to {results_dir()} "
                  f"({_mb(rep.bytes_written)})", highlight=False, soft_wrap=True)
    if rep.n_added:
        new = sorted(rep.id_map.items())
        console.print("run ids (bundle -> here): " + ", ".join(f"{a}->{b}" for a, b in new),
                      highlight=False, soft_wrap=True)
