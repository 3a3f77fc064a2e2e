"""The simulator's spec and perturbation registry (``capctl.sim.spec``, ``capctl.sim.registry``),
and the one direction between them and the matrix reader (issue 21, item 4): the reader looks
perturbation kinds up in the simulator's registry, and the registered env is an experiment of the
matrix resolved on the reader's side."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium
import pytest

import capctl
import capctl.config
from capctl.config import load_matrix, make_env_spec
from capctl.errors import ConfigError
from capctl.sim import perturbations as pt
from capctl.sim.env import CapstoneAttitudeEnv
from capctl.sim.registry import (
    PERTURBATIONS,
    Param,
    PerturbationKind,
    PerturbationSpec,
    perturbation_kind,
    register_perturbation,
)
from capctl.sim.spec import SimSpec

pytestmark = pytest.mark.usefixtures("repo_cwd")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def test_kind():
    """A kind registered for one test only (taken off the registry afterwards)."""
    kind = register_perturbation(PerturbationKind(
        "gyro_noise_scaled", {"tenths": Param((int, float), True, lambda v: v > 0, "a number > 0")},
        lambda name, p, dt: pt.GyroNoise(sigma_deg_s=p["tenths"] / 10.0, name=name)))
    try:
        yield kind
    finally:
        PERTURBATIONS.pop(kind.name)


def test_a_kind_registered_in_sim_is_read_from_the_matrix_and_built(toml_copy, test_kind):
    m = load_matrix(toml_copy(append='\n[perturbations.noisy]\nkind = "gyro_noise_scaled"\ntenths = 3\n'))
    preset = m.perturbations["noisy"]
    assert preset == PerturbationSpec(name="noisy", kind="gyro_noise_scaled", params=(("tenths", 3.0),))
    built = preset.build(agent_dt=0.1)
    assert isinstance(built, pt.GyroNoise) and built.sigma_deg_s == pytest.approx(0.3) and built.name == "noisy"


def test_a_registered_kinds_parameters_are_checked_with_their_line(toml_copy, test_kind):
    path = toml_copy(append='\n[perturbations.noisy]\nkind = "gyro_noise_scaled"\ntenths = -1\n')
    line = path.read_text().splitlines().index("tenths = -1") + 1
    with pytest.raises(ConfigError) as exc:
        load_matrix(path)
    assert str(exc.value) == f"{path}:{line}: perturbations.noisy.tenths: expected a number > 0, got -1"
    with pytest.raises(ConfigError, match=r"unknown key 'sigma_deg_s'; allowed: description, kind, tenths"):
        load_matrix(toml_copy(append='\n[perturbations.noisy]\nkind = "gyro_noise_scaled"\nsigma_deg_s = 1\n'))


def test_unknown_kind_names_the_registered_ones(toml_copy):
    path = toml_copy(append='\n[perturbations.odd]\nkind = "solar_pressure"\n')
    line = path.read_text().splitlines().index('kind = "solar_pressure"') + 1
    with pytest.raises(ConfigError) as exc:
        load_matrix(path)
    assert str(exc.value) == (f"{path}:{line}: perturbations.odd.kind: unknown perturbation kind 'solar_pressure'; "
                              f"known: {', '.join(PERTURBATIONS)}")
    with pytest.raises(ConfigError, match="unknown perturbation kind 'solar_pressure'; known: gyro_noise, "):
        PerturbationSpec(name="odd", kind="solar_pressure").build(agent_dt=0.1)
    with pytest.raises(ConfigError, match="unknown perturbation kind"):
        perturbation_kind("solar_pressure")


def test_a_kind_is_registered_once():
    with pytest.raises(ValueError, match="'gyro_noise' is already registered"):
        register_perturbation(PERTURBATIONS["gyro_noise"])


def test_every_preset_of_the_matrix_builds_its_papers_piece(matrix):
    cls = {"gyro_noise": pt.GyroNoise, "gyro_bias": pt.GyroBias, "gyro_drift": pt.GyroDrift,
           "torque_failure": pt.TorqueFailure, "misalignment": pt.Misalignment}
    assert set(PERTURBATIONS) == set(cls) == set(capctl.config.PERTURBATION_KINDS)
    assert {p.kind for p in matrix.perturbations.values()} == set(cls)
    for preset in matrix.perturbations.values():
        built = preset.build(agent_dt=0.1)
        assert type(built) is cls[preset.kind] and built.name == preset.name
        if preset.kind == "gyro_drift":
            assert built.dt == 0.1 and built.sigma == dict(preset.params)["sigma_deg_s_sqrt_s"]


def test_a_misalignment_without_its_frame_is_refused_by_its_kind():
    old = PerturbationSpec(name="misalignment", kind="misalignment", params=(("euler_321_deg", (15.0, 18.0, 21.0)),))
    assert "recorded without its frame" in old.problem()
    with pytest.raises(ConfigError, match="recorded without its frame"):
        old.build(agent_dt=0.1)
    assert PerturbationSpec(name="x", kind="gyro_noise", params=(("sigma_deg_s", 0.1),)).problem() is None


def test_a_spec_takes_resolved_presets_not_names(spec1, matrix):
    with pytest.raises(ConfigError, match=r"perturbations must be resolved presets"):
        spec1.with_overrides(perturbations=["x_fail"])
    with pytest.raises(ConfigError, match=r"reward must be RewardWeights"):
        spec1.with_overrides(reward="previous")
    with pytest.raises(ConfigError, match=r"perturbations must be resolved presets"):
        CapstoneAttitudeEnv(spec1, perturbations=["x_fail"])
    s = spec1.with_overrides(perturbations=[matrix.perturbations["x_fail"]])
    assert s.perturbations == (matrix.perturbations["x_fail"],)


def test_the_registered_env_is_an_experiment_and_gymnasium_keeps_its_own_spec(matrix):
    env = gymnasium.make(capctl.ENV_ID, experiment=5)
    try:
        u = env.unwrapped
        assert isinstance(u, CapstoneAttitudeEnv) and isinstance(u.sim_spec, SimSpec)
        assert u.sim_spec == make_env_spec(5) == matrix.env_spec(5)
        assert u.spec.id == capctl.ENV_ID and u.spec.kwargs == {"experiment": 5}  # gymnasium's EnvSpec
    finally:
        env.close()
    direct = CapstoneAttitudeEnv(matrix.env_spec(5))
    try:  # made without gymnasium.make, it has no registration record (SB3's Monitor writes env_id None)
        assert direct.spec is None and direct.sim_spec == matrix.env_spec(5)
    finally:
        direct.close()


def test_the_reader_names_are_the_simulators():
    for name in capctl.config.__all__:
        assert getattr(capctl.config, name) is not None, name
    from capctl.sim import spec

    assert capctl.config.SimSpec is spec.SimSpec and capctl.config.env_spec_to_dict is spec.env_spec_to_dict
    assert capctl.config.PerturbationSpec is PerturbationSpec


def test_the_reader_imports_neither_mujoco_nor_the_env():
    code = ("import sys, capctl.config; "
            "assert not {'mujoco', 'torch', 'capctl.sim.env', 'capctl.config.env'} & set(sys.modules), "
            "sorted(m for m in sys.modules if m.startswith(('mujoco', 'capctl')))")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, env={**os.environ, "PYTHONPATH": REPO})
