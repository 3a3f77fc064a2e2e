"""experiments.toml: the whole matrix parses, and bad files fail with one clear message."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from capctl.cli import app
from capctl.config import load_matrix
from capctl.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
TOML = ROOT / "experiments.toml"


def test_matrix_has_the_papers_table_1():
    m = load_matrix(TOML)
    ids = sorted({e.id for e in m.experiments})
    assert ids == list(range(1, 15))
    # experiment 11 has the three drift levels as variants; the default one is "11"
    keys = {e.key for e in m.experiments}
    assert {"11", "11:1e-2", "11:1e-3"} <= keys
    assert m.experiment("11:1e-4").key == "11"
    sig = {e.variant: dict(m.env_spec(e.key).perturbations[0].params)["sigma_deg_s_sqrt_s"]
           for e in m.experiments if e.id == 11}
    assert sig == {"1e-2": 0.01, "1e-3": 0.001, "1e-4": 0.0001}
    # the paper's budgets: 2M (exp 1, gyro), 4M (failures), 1M (exp 8); 45M in all
    budget = {e.key: e.timesteps for e in m.experiments if e.is_default_variant}
    assert budget["1"] == 2_000_000 and budget["8"] == 1_000_000 and budget["2"] == 4_000_000
    assert sum(budget.values()) == 45_000_000
    assert {e.eval_horizon_s for e in m.experiments} == {2500.0, 5000.0}


def test_sac_preset_is_appendix_a():
    a = load_matrix(TOML).algorithm("sac")
    assert (a.learning_rate_start, a.learning_rate_end, a.batch_size, a.buffer_size, a.learning_starts,
            a.train_freq, a.gradient_steps) == (1e-3, 1e-4, 64, 1_000_000, 1000, 1, 1)


def test_profiles_scale_budgets():
    m = load_matrix(TOML)
    e = m.experiment(2)
    assert m.profile("paper").budget(e.timesteps) == 4_000_000
    assert m.profile("smoke").budget(e.timesteps) < 10_000
    assert m.env_spec(2, profile="smoke").eval_horizon_s < e.eval_horizon_s


def test_an_experiments_own_budget_under_a_profile(tmp_path):
    """``[profiles.P.experiment_timesteps]``: one experiment's budget under a profile (its expert's and
    its GAIL learner's), the others keep the profile's; an expert trained at that budget with
    ``--timesteps`` before the entry existed has the config, and so the identity, of one trained
    under it (the entry adopts such a measured run with no retraining). Bad entries: one error
    with the line, at load."""
    from run_records import record

    from capctl import pipeline
    from capctl.pipeline.learners import learner_config
    from capctl.store import repo
    from capctl.store.db import Store

    own_entry = '[profiles.smoke.experiment_timesteps]\n"2" = 1200\n\n[profiles.smoke]\n'
    p = _broken(tmp_path, "[profiles.smoke]\n", own_entry)
    m = load_matrix(p)
    assert (m.budget("2", "smoke"), m.budget("3", "smoke"), m.budget("2", "quick")) == (1200, 600, 600_000)
    base = load_matrix(TOML)
    own = pipeline.expert_config(m, "2", "sac", None, 0, "smoke", None)
    assert own["total_timesteps"] == 1200
    assert own == pipeline.expert_config(base, "2", "sac", None, 0, "smoke", 1200)  # --timesteps 1200: one identity
    assert pipeline.expert_config(m, "3", "sac", None, 0, "smoke", None) == \
        pipeline.expert_config(base, "3", "sac", None, 0, "smoke", None)  # every other experiment unchanged
    st = Store(f"sqlite:///{tmp_path / 'capctl.db'}", results_dir=tmp_path)
    e = m.experiment("2")
    eid = repo.ensure_experiment(st, e.key, e.id, e.variant, e.description, e.perturbations)
    ro = repo.create_run(st, name="rollout", kind="rollout", experiment_id=eid, versions={}, git_commit=None, seed=0,
                         config=record(m, "rollout", "2", controller="pd"), algo=None, reward="refined",
                         profile="smoke")
    repo.end_run(st, ro, "finished")
    cfg, _ = learner_config(st, m, exp="2", method="gail", learner="sac", expert_buffer=None, seed=0, profile="smoke",
                            timesteps=None, rollout_run=ro)
    assert cfg["total_timesteps"] == 1200
    st.dispose()
    for i, (entry, pattern) in enumerate((('"99" = 1200', "experiment '99' is not in the matrix"),
                                          ('"2" = 0', "a positive integer"), ('"2" = "many"', "a positive integer"))):
        (tmp_path / f"bad{i}").mkdir()
        bad = _broken(tmp_path / f"bad{i}", "[profiles.smoke]\n",
                      f"[profiles.smoke.experiment_timesteps]\n{entry}\n\n[profiles.smoke]\n")
        with pytest.raises(ConfigError, match=pattern) as info:
            load_matrix(bad)
        assert re.search(r"experiments\.toml:\d+:", str(info.value)), str(info.value)


def _broken(tmp_path: Path, old: str, new: str) -> Path:
    text = TOML.read_text()
    assert old in text, old
    p = tmp_path / "experiments.toml"
    p.write_text(text.replace(old, new, 1))
    shutil.copytree(ROOT / "models", tmp_path / "models")
    return p


@pytest.mark.parametrize(
    ("old", "new", "pattern"),
    [
        ("frame_skip = 10", "frame_skip = 10\nframe_skp = 3", r"unknown key 'frame_skp'"),
        ("frame_skip = 10", 'frame_skip = "ten"', r"env\.frame_skip: expected an integer"),
        ('perturbations = ["x_fail"]', 'perturbations = ["x_fial"]', r"unknown perturbation preset 'x_fial'"),
        ("sigma_deg_s = 0.1", "sigma_deg_s = -0.1", r"sigma_deg_s: expected a number >= 0"),
        ("antenna_axis = [0.0, 1.0, 0.0]", "antenna_axis = [0.0, 0.0, 0.0]", r"zero vector"),
        ('kind = "gyro_noise"', 'kind = "gyro_nois"', r"unknown perturbation kind 'gyro_nois'"),
        ("schema = 1", "schema = [", r"invalid TOML"),
        ('model_selection = "best_validation"', 'model_selection = "best"',
         r"profiles\.quick\.model_selection: expected 'final' or 'best_validation'"),
        ("validation_seed = 7000001", "validation_seed = 20250703", r"would reuse the evaluation seeds"),
        # seven validation states from 20250694 reach the evaluation's seed 20250701; six do not
        ("validation_seed = 7000001", "validation_seed = 20250694\nvalidation_states = 7",
         r"would reuse the evaluation seeds"),
        ("validation_horizon_s = 300.0", "validation_horizon_s = 300.0\nvalidation_states = 0",
         r"profiles\.quick\.validation_states: expected a positive integer"),
        ("validation_horizon_s = 300.0", "validation_horizon_s = 300.0\nvalidation_every = -5",
         r"profiles\.quick\.validation_every: expected an integer >= 0"),
        ('observation = ["target_body"', 'observation = ["target_bdy"',
         r"env\.observation: expected a non-empty list"),
        ("init_near_target_fraction = 0.0", "init_near_target_fraction = 1.5", r"expected a number in \[0, 1\]"),
        ("rate_obs_scale_deg_s = 10.0", "rate_obs_scale_deg_s = 0", r"rate_obs_scale_deg_s: expected a number > 0"),
    ],
)
def test_bad_file_one_clear_error(tmp_path, old, new, pattern):
    p = _broken(tmp_path, old, new)
    with pytest.raises(ConfigError, match=pattern) as info:
        load_matrix(p)
    assert str(p) in str(info.value)


# issue 22, case 6: every hyperparameter and physical setting range-checked at load; inf and nan nowhere
@pytest.mark.parametrize(
    ("old", "new", "pattern"),
    [
        ("tau = 0.005                          #", "tau = 7 #", r"algorithms\.sac\.tau: expected a number in \(0, 1\]"),
        ("tau = 0.005                          #", "tau = 0.0 #",
         r"algorithms\.sac\.tau: expected a number in \(0, 1\]"),
        ("gamma = 0.99                         # SB3's default: the paper",
         "gamma = 1.5 # the paper", r"algorithms\.sac\.gamma: expected a number in \(0, 1\]"),
        ("gamma = 0.99                         # SB3's default: the paper",
         "gamma = 0.0 # the paper", r"algorithms\.sac\.gamma: expected a number in \(0, 1\]"),
        ("learning_rate_start = 1e-3           #", "learning_rate_start = 0.0 #",
         r"algorithms\.sac\.learning_rate_start: expected a number > 0"),
        ("learning_rate_start = 1e-3           #", "learning_rate_start = nan #",
         r"algorithms\.sac\.learning_rate_start: .*inf and nan are not allowed"),
        ("timesteps_scale = 1.0", "timesteps_scale = inf", r"timesteps_scale: .*inf and nan are not allowed"),
        ("eval_horizon_s = 20.0", "eval_horizon_s = inf", r"eval_horizon_s: .*inf and nan are not allowed"),
        ("sigma_deg_s = 0.1", "sigma_deg_s = inf", r"sigma_deg_s: .*inf and nan are not allowed"),
        ("sigma_deg_s_sqrt_s = 0.01", "sigma_deg_s_sqrt_s = nan", r"inf and nan are not allowed"),
        ("max_torque_nm = 0.1 ", "max_torque_nm = inf ", r"env\.max_torque_nm: .*inf and nan are not allowed"),
        ("disc_learning_rate = 3e-4", "disc_learning_rate = inf", r"imitation\.disc_learning_rate: .*not allowed"),
    ],
)
def test_out_of_range_or_non_finite_numbers_fail_at_load_with_their_line(tmp_path, old, new, pattern):
    p = _broken(tmp_path, old, new)
    line = next(i for i, s in enumerate(p.read_text().splitlines(), 1) if s.strip().startswith(new.split("#")[0]))
    with pytest.raises(ConfigError, match=pattern) as info:
        load_matrix(p)
    assert f"{p}:{line}:" in str(info.value), (str(info.value), line)


def test_env_spec_refuses_non_finite_numbers():
    spec = load_matrix(TOML).env_spec(1)
    for bad in (float("inf"), float("nan")):
        with pytest.raises(ConfigError, match="eval_horizon_s must be a finite number"):
            spec.with_overrides(eval_horizon_s=bad)


def test_error_names_the_line(tmp_path):
    p = _broken(tmp_path, "frame_skip = 10", 'frame_skip = "ten"')
    line = next(i for i, s in enumerate(p.read_text().splitlines(), 1) if s.startswith("frame_skip"))
    with pytest.raises(ConfigError, match=rf"experiments\.toml:{line}:"):
        load_matrix(p)


def test_cli_bad_config_exit_2_and_nothing_written(tmp_path):
    p = _broken(tmp_path, "frame_skip = 10", "frame_skip = 10\nbogus = 1")
    results = tmp_path / "results"
    r = CliRunner().invoke(app, ["--experiments", str(p), "--results", str(results),
                                 "train", "expert", "--exp", "1", "--profile", "smoke"])
    assert r.exit_code == 2, r.output
    assert "Error:" in r.output and "bogus" in r.output
    assert "Traceback" not in r.output
    assert not results.exists()


def test_cli_unknown_experiment_exit_2(tmp_path):
    r = CliRunner().invoke(app, ["--results", str(tmp_path / "r"), "evaluate", "--exp", "99"])
    assert r.exit_code == 2
    assert re.search(r"experiment 99 is not in experiments\.toml", r.output)
    assert not (tmp_path / "r").exists()


def test_cli_experiments_table():
    r = CliRunner().invoke(app, ["experiments"])
    assert r.exit_code == 0, r.output
    assert "x_fail" in r.output and "11:1e-2" in r.output


def test_experiments_fits_80_columns_and_shows_what_profiles_set(monkeypatch):
    """At 80 columns no cell is cut (rich marks a cut with an ellipsis) and each profile says what it
    changes besides budgets: the discount of the quick profile is visible."""
    monkeypatch.setenv("COLUMNS", "80")
    r = CliRunner().invoke(app, ["experiments"], terminal_width=80)
    assert r.exit_code == 0, r.output
    assert "…" not in r.output
    assert max(len(line) for line in r.output.splitlines()) <= 80
    assert "600k" in r.output and "4M" in r.output
    quick = next(line for line in r.output.splitlines() if line.startswith("│ quick"))
    assert "gamma 0.95" in quick


def test_six_validation_states_from_just_below_the_evaluation_seeds_are_allowed(tmp_path):
    """The seed check counts the profile's validation states: the seventh would take the evaluation's
    seed, the sixth does not (the error case is in ``test_bad_file_one_clear_error``)."""
    p = _broken(tmp_path, "validation_seed = 7000001", "validation_seed = 20250694\nvalidation_states = 6")
    assert load_matrix(p).profile("quick").validation_states == 6
