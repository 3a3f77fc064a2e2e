"""Figures fit for a paper, on a synthetic results database (rows written through capctl.store.repo,
no training): the alpha(t) trace shows the transient and the hold, the threshold's colour is no
state's, the legend sits outside the data; curve figures say what they draw and can draw seeds as
mean and band. Fast: nothing is simulated."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from capctl.cli import app

ROOT = Path(__file__).resolve().parents[1]


def _matrix():
    from capctl.config import load_matrix

    return load_matrix(ROOT / "experiments.toml")


def synthetic_db(results: Path) -> dict[str, int]:
    """Experts (seeds 0-2) and GAIL-SAC learners (seeds 0-2) of experiment 1 with learning curves, their
    evaluations at T = 20 s, and PD evaluations of experiments 2-4 at T = 2500 s, all at the smoke
    profile, each evaluation with a trace artifact. Duty cycles: expert seed s 0.9 - 0.2 s, learner
    seed s 0.5 + 0.1 s, PD 0 (each the mean of six states'); RMS 22 + s."""
    from run_records import record

    from capctl.store import repo
    from capctl.store.db import Store

    m = _matrix()
    st = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    ids: dict[str, int] = {}
    rng = np.random.default_rng(0)

    def exp_id(key):
        e = m.experiment(key)
        return repo.ensure_experiment(st, e.key, e.id, e.variant, e.description, e.perturbations)

    def run(kind, key, name, seed=None, parent=None, **cfg):
        config = record(m, kind, key, t=cfg.pop("t", 20.0), parent=parent, seed=seed, **cfg)  # as the pipeline does
        rid = repo.create_run(st, name=name, kind=kind, experiment_id=exp_id(key), config=config, versions={},
                              git_commit=None, seed=seed, algo="sac", reward="refined", profile="smoke",
                              parent_run_id=parent)
        repo.end_run(st, rid, "finished")
        return rid

    def evaluation(key, parent, horizon, label, controller=None, duty=0.0):
        rid = run("evaluation", key, f"{m.experiment(key).label}__eval__{label}", parent=parent,
                  horizon_s=horizon, controller=controller, t=horizon)
        t = np.arange(0.0, horizon + 1e-9, 1.0 if horizon > 100 else 0.1)
        start = np.array([85.9, 115.3, 34.1, 56.0, 149.1, 128.2])[:, None]
        alpha = 21.5 + (start - 21.5) * np.exp(-t[None, :] / 15.0) + 0.3 * np.sin(t[None, :] / 40.0)
        d = results / "runs" / f"{rid}"
        d.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(d / "trace.npz", time_s=t, alpha_deg=alpha.astype(np.float32))
        repo.add_artifact(st, rid, "trace", d / "trace.npz")
        repo.add_eval_results(st, rid, [{"state_index": i, "initial_error_deg": float(start[i, 0]),
                                         "rms_deg": 22.0 + seed_of(parent), "duty_cycle": duty + 0.01 * (i - 2.5),
                                         "max_deg": float(start[i, 0]),
                                         "min_deg": 21.0, "episode_return": 0.0} for i in range(6)])
        return rid

    seeds: dict[int, int] = {}

    def seed_of(parent):
        return seeds.get(parent, 0)

    for seed in (0, 1, 2):
        ex = run("expert", "1", f"exp01__sac__refined__seed{seed}__smoke", seed=seed, algo={"kind": "sac"},
                 reward="refined")
        steps = list(range(100, 2001, 100))
        repo.add_metrics(st, ex, [(s, "train/episode_reward", -500 + s / 10 + 20 * rng.standard_normal())
                                  for s in steps])
        ids[f"expert{seed}"] = ex
        seeds[ex] = seed
        ids[f"expert{seed}_eval"] = evaluation("1", ex, 20.0, f"run{ex}", duty=0.9 - 0.2 * seed)
        ln = run("learner", "1", f"exp01__gail-sac__bufall__seed{seed}__smoke", seed=seed, method="gail",
                 learner="sac", expert_buffer=None, expert_run=ex)
        repo.add_metrics(st, ln, [(s, "train/true_episode_reward", -520 + s / 12 + 20 * rng.standard_normal())
                                  for s in steps])
        ids[f"learner{seed}"] = ln
        seeds[ln] = seed
        ids[f"learner{seed}_eval"] = evaluation("1", ln, 20.0, f"run{ln}", duty=0.5 + 0.1 * seed)
    for key in ("2", "3", "4"):
        ids[f"pd{key}"] = evaluation(key, None, 2500.0, "pd", controller="pd")
    st.dispose()
    return ids


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> tuple[Path, dict[str, int]]:
    results = tmp_path_factory.mktemp("figures") / "results"
    results.mkdir()
    return results, synthetic_db(results)


def _cli(results: Path, *args: str):
    r = CliRunner().invoke(app, ["--results", str(results), *args])
    assert r.exit_code == 0, r.output
    return r


def _figure(output: str) -> Path:
    return Path(re.search(r"figure: (\S+\.png)", output.replace("\n", "")).group(1))


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and path.with_suffix(".pdf").stat().st_size > 1000
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_threshold_colour_is_no_states():
    from matplotlib.colors import to_rgb

    from capctl.report.figures import STATE_COLORS, THRESHOLD_COLOR

    thr = np.array(to_rgb(THRESHOLD_COLOR))
    assert min(np.abs(np.array(to_rgb(c)) - thr).sum() for c in STATE_COLORS[:6]) > 0.6


def test_a_long_trace_has_a_transient_and_a_hold_panel(tmp_path):
    """Over T = 2500 s the first panel shows the first 300 s at full range, the second the hold with its
    own angle axis; the legend is below the axes (outside every panel), the title inside the figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from capctl.report import figures

    t = np.arange(0.0, 2500.0 + 1e-9, 1.0)
    alpha = np.stack([21.5 + (a - 21.5) * np.exp(-t / 15.0) for a in (85.9, 115.3, 34.1, 56.0, 149.1, 128.2)])
    fig = plt.figure(layout="constrained")
    axes, handles, labels = figures.draw_trace(fig, t, alpha)
    assert len(axes) == 2
    assert axes[0].get_xlim() == (0.0, 300.0) and axes[1].get_xlim() == (300.0, 2500.0)
    assert axes[0].get_ylim()[1] >= 149.1 and axes[1].get_ylim()[1] < 30  # the hold at 21.5 deg is visible
    assert labels[-1].endswith("10 deg") and len(labels) == 7
    plt.close(fig)

    short = figures.draw_trace(plt.figure(), t[:21], alpha[:, :21])[0]
    assert len(short) == 1  # 20 s: one panel
    plt.close("all")

    # the written figure: the legend below every axes, the title above them
    paths = figures.plot_trace(t, alpha, tmp_path / "long", title="Experiment 5: x_fail + misalignment "
                               "+ no_gyro_error\nPD controller, evaluation run 1, T = 2500 s")
    assert [p.name for p in paths] == ["long.png", "long.pdf"]
    w, h = _png_size(paths[0])
    assert w > h


def test_legend_is_outside_the_data(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from capctl.report import figures

    t = np.arange(0.0, 2500.0 + 1e-9, 1.0)
    alpha = np.stack([21.5 + (a - 21.5) * np.exp(-t / 15.0) for a in (85.9, 115.3, 34.1, 56.0, 149.1, 128.2)])
    fig = figures.trace_figure(t, alpha, title="Experiment 5: x_fail + misalignment + no_gyro_error\n"
                                                "PD controller, evaluation run 1, T = 2500 s " + "x" * 60)
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    plt.close(fig)
    (legend,) = fig.legends
    lb = legend.get_window_extent(r)
    for ax in fig.axes:
        ab = ax.get_window_extent(r)
        assert lb.y1 <= ab.y0 + 1, "the legend overlaps an axes"
    title = fig._suptitle.get_window_extent(r)
    assert title.x0 >= 0 and title.x1 <= fig.bbox.width  # not cut at the right edge
    assert all(title.y0 >= ax.get_window_extent(r).y1 - 1 for ax in fig.axes)


def test_trace_and_group_figures_show_transient_and_hold(synth, tmp_path):
    results, ids = synth
    r = _cli(results, "plot", "trace", "--run", str(ids["pd2"]), "--out", str(tmp_path))
    p = _figure(r.output)
    assert p.name == "exp02_pd_trace.png"
    w, h = _png_size(p)
    assert w >= 1100  # two panels side by side
    r = _cli(results, "plot", "trace", "--exp-group", "single-failure", "--role", "pd", "--profile", "quick",
             "--out", str(tmp_path))
    p = _figure(r.output)
    assert p.name == "group_single-failure_pd_quick_trace.png"
    w, h = _png_size(p)
    assert h > w  # three experiments stacked


def test_curves_say_what_they_draw_and_draw_bands(synth, tmp_path):
    from capctl.report import plots
    from capctl.store.db import Store

    results, ids = synth
    st = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results, create=False)
    m = _matrix()
    # the learner ablation with only GAIL-SAC runs: the title says GAIL-PPO has no curve, not "SAC vs PPO"
    fig = plots.curves_figure(st, m, ["1"], "smoke", "learner", out_dir=tmp_path)
    assert "GAIL-SAC (GAIL-PPO: no curve yet)" in fig.title and "GAIL-SAC vs GAIL-PPO" not in fig.title
    # ten experiments asked, one drawn: the title and the file name name the one
    fig = plots.curves_figure(st, m, ["1", "2", "3", "4", "5", "6", "7", "8", "10", "11"], "smoke",
                              out_dir=tmp_path)
    assert "experiment 1 (9 of the 10 asked for have no curve yet)" in fig.title
    assert fig.paths[0].name == "curves_learner-vs-expert_smoke_exp01.png"
    # three seeds per series: mean and band
    band = plots.curves_figure(st, m, ["1"], "smoke", out_dir=tmp_path, band=True)
    assert "mean and ±1 std band over seeds" in band.title and band.paths[0].name.endswith("_band.png")
    r = _cli(results, "plot", "curves", "--exp", "1", "--profile", "smoke", "--band", "--out", str(tmp_path))
    assert _figure(r.output) == band.paths[0]
    r = _cli(results, "plot", "runs", "--run", f"{ids['expert0']},{ids['expert1']},{ids['expert2']}",
             "--metric", "train/episode_reward", "--band", "--out", str(tmp_path))
    assert _figure(r.output).name.endswith("_band.png")
    st.dispose()


def test_band_is_the_mean_and_sample_std():
    from capctl.report.plots import _band

    s = np.array([0, 10, 20])
    grid, mu, sd = _band([(s, np.array([0.0, 1.0, 2.0])), (s, np.array([2.0, 3.0, 4.0]))], n=3)
    assert list(grid) == [0, 10, 20] and list(mu) == [1.0, 2.0, 3.0]
    assert sd == pytest.approx([np.sqrt(2)] * 3)


def test_every_evaluation_writes_its_figure(tmp_path):
    """The pipeline's evaluate() writes the trace figure itself (what queued evaluations take), and
    --no-plot writes none."""
    from capctl import pipeline
    from capctl.store.db import Store

    results = tmp_path / "results"
    m = _matrix()
    st = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    out = pipeline.evaluate(st, m, exp="1", controller="pd", profile="smoke")
    png = results / "figures" / "exp01_pd_trace.png"
    assert png.is_file() and png.with_suffix(".pdf").is_file()
    out2 = pipeline.evaluate(st, m, exp="2", controller="pd", profile="smoke", figure=False)
    assert not (results / "figures" / "exp02_pd_trace.png").exists() and not out2.reused
    assert out.run_id != out2.run_id
    st.dispose()


def test_a_figure_saved_twice_is_the_same_bytes(tmp_path):
    """A regenerated report bundle changes only where its figures do: no creation date in the PDF."""
    from capctl.report import figures

    t = np.arange(0.0, 100.0, 1.0)
    alpha = np.stack([10 + 50 * np.exp(-t / 15.0)])
    a = figures.plot_trace(t, alpha, tmp_path / "a", title="one")
    b = figures.plot_trace(t, alpha, tmp_path / "b", title="one")
    for x, y in zip(a, b, strict=True):
        assert x.read_bytes() == y.read_bytes(), x.name


def test_bars_are_the_tables_rows_each_seed_and_the_papers_value(synth, tmp_path):
    """The bars figure takes its rows from the tables: a bar is the seeds' mean, each seed's value is
    kept (a dot), the paper's value of Tables 2-6 rides beside, and a row with no run is missing, not 0."""
    from capctl.report import bars, tables
    from capctl.store.db import Store

    results, ids = synth
    st = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results, create=False)
    try:
        data = bars.bar_data(st, _matrix(), "tables", "smoke")
        table2 = tables.paper_table(st, _matrix(), 2, profile="smoke", paper=True)
        quick = bars.bar_data(st, _matrix(), "tables", "quick")  # the PD evaluations at T = 2500 s only
    finally:
        st.dispose()
    assert data.exps[:2] == ["1", "8"] and data.series == ["PD controller", "SAC expert", "GAIL-SAC learner"]
    ex, ln = data.bars[("1", "SAC expert")], data.bars[("1", "GAIL-SAC learner")]
    assert ex.values["duty cycle"] == pytest.approx([0.9, 0.7, 0.5])
    assert ln.values["duty cycle"] == pytest.approx([0.5, 0.6, 0.7]) and ex.values["RMS"] == pytest.approx([22, 23, 24])
    row = table2.set_index("row").loc["expert"]
    assert ex.mean("duty cycle") == pytest.approx(row["duty cycle"])
    assert ex.paper["duty cycle"] == row["duty cycle paper"]
    assert ("1", "PD controller") not in data.bars and ("5", "SAC expert") not in data.bars
    assert any(mi.exp == "5" and mi.row == "expert" for mi in data.missing)
    assert set(quick.bars) == {("2", "PD controller"), ("3", "PD controller"), ("4", "PD controller")}
    assert quick.bars[("2", "PD controller")].values["duty cycle"] == pytest.approx([0.0])  # a zero, not a gap

    r = _cli(results, "plot", "bars", "--profile", "smoke", "--out", str(tmp_path))
    p = _figure(r.output)
    assert p.name == "bars_tables_smoke.png"
    w, h = _png_size(p)
    assert w > h  # ten experiments side by side
    assert "panels or lines not drawn" in r.output and "experiment 5" in r.output.replace("\n", " ")


def test_bars_of_an_ablation_and_clear_errors(synth, tmp_path):
    results, _ids = synth
    r = _cli(results, "plot", "bars", "--of", "learner", "--profile", "smoke", "--out", str(tmp_path))
    assert _figure(r.output).name == "bars_learner_smoke.png"
    bad = CliRunner().invoke(app, ["--results", str(results), "plot", "bars", "--of", "tables2"])
    assert bad.exit_code == 2 and "unknown --of 'tables2'" in bad.output
    from capctl.store.db import Store

    empty = tmp_path / "empty"
    empty.mkdir()
    Store(f"sqlite:///{empty / 'capctl.db'}", results_dir=empty).dispose()  # a database with no run
    none = CliRunner().invoke(app, ["--results", str(empty), "plot", "bars", "--of", "algo", "--profile", "smoke"])
    assert none.exit_code == 1 and "no bar to draw for algo" in none.output, none.output
    assert "train expert --exp 2 --algo ddpg" in none.output.replace("\n", " ")
