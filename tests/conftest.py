"""Shared fixtures for the simulator tests.

Everything here is real: the repository's ``experiments.toml``, the MJCF model and MuJoCo. The
helpers that compute reference values (rotations, Hamilton products) are written independently
of ``capctl.sim.quaternion`` (scipy or plain numpy), so a convention bug there cannot hide
itself in the tests.
"""

from __future__ import annotations

import math
import os
import pwd
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from capctl.config import Matrix, load_matrix
from capctl.config.env import experiment_env
from capctl.control.pd import RateCommandController
from capctl.sim.env import CapstoneAttitudeEnv
from capctl.sim.spec import SimSpec
from capctl.sim.task import load_model

REPO_ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS_TOML = REPO_ROOT / "experiments.toml"
#: The paper's inertia, kg m^2 (the reference physics uses this, not the model's numbers).
J_PAPER = np.array([0.482, 1.094, 1.100])
DEG = math.pi / 180.0


# --------------------------------------------------------------------------- environment
@pytest.fixture
def repo_cwd(monkeypatch: pytest.MonkeyPatch) -> None:
    """Run from the repository root with the default experiments file (``CAPCTL_EXPERIMENTS`` unset).

    The simulator test modules use it for every test (``pytestmark``); it is not autouse so the
    other test modules sharing this conftest keep their own environment.
    """
    monkeypatch.delenv("CAPCTL_EXPERIMENTS", raising=False)
    monkeypatch.chdir(REPO_ROOT)


@pytest.fixture(scope="session")
def matrix() -> Matrix:
    """The repository's ``experiments.toml``, loaded the default way (``load_matrix()``)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("CAPCTL_EXPERIMENTS", raising=False)
        mp.chdir(REPO_ROOT)
        m = load_matrix()
    assert m.path == EXPERIMENTS_TOML.resolve()
    return m


@pytest.fixture(scope="session")
def spec1(matrix: Matrix) -> SimSpec:
    """Experiment 1: the clean simulator (no perturbation at all)."""
    spec = matrix.env_spec(1)
    assert spec.perturbations == ()
    return spec


@pytest.fixture(scope="session")
def model(spec1: SimSpec):
    return load_model(spec1)


@pytest.fixture(scope="session")
def inertia(model) -> np.ndarray:
    """The principal inertia the model really uses (``body_inertia`` of the satellite body)."""
    return np.array(model.body_inertia[1], dtype=float)


@pytest.fixture
def make_env() -> Iterator[Callable[..., CapstoneAttitudeEnv]]:
    """Factory ``make_env(experiment=None (= 1), **kwargs)``; every env made is closed afterwards."""
    made: list[CapstoneAttitudeEnv] = []

    def _make(experiment: int | str | None = None, **kwargs) -> CapstoneAttitudeEnv:
        env = experiment_env(experiment, **kwargs)
        made.append(env)
        return env

    yield _make
    for env in made:
        env.close()


@pytest.fixture
def pd_for(inertia: np.ndarray) -> Callable[[SimSpec], RateCommandController]:
    """The PD (rate-command) baseline for a spec, with the model's inertia."""

    def _pd(spec: SimSpec) -> RateCommandController:
        return RateCommandController(
            inertia=tuple(float(j) for j in inertia),
            antenna_axis=spec.antenna_axis,
            max_torque_nm=spec.max_torque_nm,
            obs_rate_scale_deg_s=spec.rate_obs_scale_deg_s,
            observation=spec.observation,
        )

    return _pd


@pytest.fixture
def toml_copy(tmp_path: Path) -> Callable[..., Path]:
    """A copy of ``experiments.toml`` in ``tmp_path`` with edits: ``toml_copy([(old, new)], append="")``.

    The model path is made absolute so that the copy is valid apart from the edits; each ``old``
    must occur exactly once (so an edit can never silently miss).
    """

    def _copy(replacements: list[tuple[str, str]] = (), append: str = "", name: str = "experiments.toml") -> Path:
        text = EXPERIMENTS_TOML.read_text(encoding="utf-8")
        model_line = 'model = "models/capstone.xml"'
        assert text.count(model_line) == 1
        text = text.replace(model_line, f'model = "{(REPO_ROOT / "models" / "capstone.xml").as_posix()}"')
        for old, new in replacements:
            assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times in experiments.toml"
            text = text.replace(old, new)
        path = tmp_path / name
        path.write_text(text + append, encoding="utf-8")
        return path

    return _copy


@pytest.fixture
def rollout() -> Callable:
    """``rollout(env, actions, seed=..., options=...)`` -> (obs list, rewards, terminated, truncated, infos).

    ``obs[0]`` / ``infos[0]`` are the reset's; entry ``k`` is after action ``k - 1``.
    """

    def _rollout(env, actions, seed=None, options=None):
        obs, info = env.reset(seed=seed, options=options)
        all_obs, infos, rewards, terms, truncs = [obs], [info], [], [], []
        for a in actions:
            obs, r, term, trunc, info = env.step(a)
            all_obs.append(obs)
            rewards.append(r)
            terms.append(term)
            truncs.append(trunc)
            infos.append(info)
        return all_obs, rewards, terms, truncs, infos

    return _rollout


# --------------------------------------------------------------------------- results databases
@pytest.fixture
def results(tmp_path: Path) -> Path:
    """A results directory in the test's temp dir (not created: the first command makes it)."""
    return tmp_path / "results"


@pytest.fixture
def store(results: Path):
    """The SQLite results database of ``results``."""
    from capctl.store.db import Store

    s = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    yield s
    s.dispose()


# --------------------------------------------------------------------------- PostgreSQL
def _pg_bin(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    for d in sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True):
        if (d / name).exists():
            return str(d / name)
    return None


@pytest.fixture(scope="module")
def pg_url():
    """A throwaway PostgreSQL cluster on a unix socket, one per test module (skips where none can start)."""
    pytest.importorskip("psycopg", reason="psycopg is not installed (pip install -e '.[test]')")
    initdb, pg_ctl = _pg_bin("initdb"), _pg_bin("pg_ctl")
    if not initdb or not pg_ctl:
        pytest.skip("no PostgreSQL server binaries (initdb, pg_ctl) on this machine")
    root = Path(tempfile.mkdtemp(prefix="capctl-pg-"))
    data, sock = root / "data", root / "sock"
    sock.mkdir()
    prefix: list[str] = []
    if os.geteuid() == 0:  # initdb refuses to run as root
        try:
            user = pwd.getpwnam("postgres")
        except KeyError:
            user = pwd.getpwnam("nobody")
        os.chown(root, user.pw_uid, user.pw_gid)
        os.chown(sock, user.pw_uid, user.pw_gid)
        root.chmod(0o755)
        prefix = ["runuser", "-u", user.pw_name, "--"]
    run = lambda *a: subprocess.run([*prefix, *a], check=True, capture_output=True, text=True, timeout=120)  # noqa
    try:
        run(initdb, "-D", str(data), "-U", "capctl", "--auth=trust", "-E", "UTF8")
        run(pg_ctl, "-D", str(data), "-w", "-l", str(root / "log"), "-o",
            f"-k {sock} -c listen_addresses='' -c fsync=off", "start")
    except (subprocess.CalledProcessError, FileNotFoundError) as exc:
        shutil.rmtree(root, ignore_errors=True)
        pytest.skip(f"could not start a PostgreSQL server: {getattr(exc, 'stderr', exc)}")
    try:
        yield f"postgresql+psycopg://capctl@/postgres?host={sock}"
    finally:
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-m", "immediate", "stop"], capture_output=True)
        shutil.rmtree(root, ignore_errors=True)


# --------------------------------------------------------------------------- independent helpers
def rot(q_wxyz: np.ndarray) -> Rotation:
    """scipy rotation of a (w, x, y, z) quaternion (or a batch of them)."""
    return Rotation.from_quat(np.asarray(q_wxyz, dtype=float), scalar_first=True)


def rotation_angle_between(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Angle (rad) of ``q1^-1 (x) q2``, computed with scipy."""
    return (rot(q1).inv() * rot(q2)).magnitude()


def pointing_angle(q_wxyz: np.ndarray, antenna_body: np.ndarray, target_inertial: np.ndarray) -> float:
    """Angle (rad) between the body antenna axis seen in the inertial frame and the target."""
    a = rot(q_wxyz).apply(np.asarray(antenna_body, float) / np.linalg.norm(antenna_body))
    t = np.asarray(target_inertial, float) / np.linalg.norm(target_inertial)
    return float(math.atan2(np.linalg.norm(np.cross(a, t)), float(a @ t)))
