"""Plant math: eqs. 1, 3, 4 and the integrator."""

import dataclasses

import numpy as np
import pytest

from loadshare.bridge.scenario import load_scenario
from loadshare.plant.dynamics import Plant, PlantParams, PlantState, state_derivative


@pytest.fixture
def nominal(scenario_dir):
    return load_scenario(scenario_dir / "paper-nominal.toml")


def test_torque_sign_follows_r_cross_f():
    p = PlantParams(n=1, force_n=2.0, inertia_kgm2=(4.0, 5.0, 6.0))
    # AM at +x pushing +z: torque r × F = (0, −xF, 0) → ω̇_y < 0; at +y: (yF, 0, 0).
    _, wd, _, _ = state_derivative(p, np.array([1.0, 0, 0, 0]), np.zeros(3), np.array([[1.0, 0, 0]]), np.zeros((1, 3)), np.zeros((1, 3)))
    np.testing.assert_allclose(wd, [0.0, -2.0 / 5.0, 0.0])
    _, wd, _, _ = state_derivative(p, np.array([1.0, 0, 0, 0]), np.zeros(3), np.array([[0.0, 3.0, 0]]), np.zeros((1, 3)), np.zeros((1, 3)))
    np.testing.assert_allclose(wd, [6.0 / 4.0, 0.0, 0.0])


def test_quaternion_kinematics_eq4_constant_rate():
    # Constant ω about x for 1 s rotates by |ω| rad about x.
    p = PlantParams(n=1, force_n=0.0, inertia_kgm2=(1.0, 1.0, 1.0))
    s = PlantState(0.0, np.array([1.0, 0, 0, 0]), np.array([0.5, 0, 0]), np.zeros((1, 3)), np.zeros((1, 3)))
    plant = Plant(p, s, 0.001)
    plant.advance(np.zeros((1, 3)), 1000)
    np.testing.assert_allclose(plant.state.q, [np.cos(0.25), np.sin(0.25), 0, 0], atol=1e-12)
    assert plant.state.t == pytest.approx(1.0)


def test_fast_path_equals_general_rk4(nominal):
    for gyro in (False, True):
        sc = dataclasses.replace(nominal, payload=dataclasses.replace(nominal.payload, gyroscopic=gyro, initial_omega_radps=(0.1, -0.2, 0.3)))
        a, b = Plant.from_scenario(sc), Plant.from_scenario(sc)
        rng = np.random.default_rng(0)
        for _ in range(100):
            u = rng.normal(size=(sc.n, 3))
            a.advance(u, 10)
            for _ in range(10):
                b.step(u)
        np.testing.assert_allclose(a.state.q, b.state.q, atol=1e-13)
        np.testing.assert_allclose(a.state.omega, b.state.omega, atol=1e-13)
        np.testing.assert_allclose(a.state.r, b.state.r, atol=1e-13)


def test_rk4_is_fourth_order(nominal):
    sc = dataclasses.replace(nominal, payload=dataclasses.replace(nominal.payload, initial_omega_radps=(0.3, -0.2, 0.1), gyroscopic=True))
    u = np.random.default_rng(1).normal(size=(sc.n, 3)) * 0.1

    def final(dt):
        p = Plant.from_scenario(sc)
        p.dt = dt
        for _ in range(int(round(1.0 / dt))):
            p.step(u)
        return np.concatenate([p.state.q, p.state.omega])

    ref = final(0.0005)
    e1 = np.abs(final(0.1) - ref).max()
    e2 = np.abs(final(0.05) - ref).max()
    assert 13 < e1 / e2 < 19  # halving h divides the error by ~16


def test_velocity_lag_approaches_command(nominal):
    sc = dataclasses.replace(nominal, plant=dataclasses.replace(nominal.plant, velocity_lag_s=0.05))
    p = Plant.from_scenario(sc)
    u = np.tile([1.0, -2.0, 0.0], (sc.n, 1))
    p.advance(u, 50)  # one τ
    np.testing.assert_allclose(p.state.v, u * (1 - np.exp(-1)), rtol=1e-6)
    p.advance(u, 1000)
    np.testing.assert_allclose(p.state.v, u, atol=1e-6)


def test_quaternion_stays_unit(nominal):
    p = Plant.from_scenario(dataclasses.replace(nominal, payload=dataclasses.replace(nominal.payload, initial_omega_radps=(2.0, -1.0, 3.0))))
    p.advance(np.zeros((nominal.n, 3)), 5000)
    assert np.linalg.norm(p.state.q) == pytest.approx(1.0, abs=1e-14)


def test_advance_rejects_wrong_shape(nominal):
    with pytest.raises(ValueError):
        Plant.from_scenario(nominal).advance(np.zeros((3, 3)), 1)


@pytest.mark.parametrize("lag", [0.0, 0.05])
def test_held_payload_keeps_its_attitude_while_the_ams_move(nominal, lag):
    sc = dataclasses.replace(nominal, payload=dataclasses.replace(nominal.payload, initial_omega_radps=(0.1, -0.2, 0.3)),
                             plant=dataclasses.replace(nominal.plant, velocity_lag_s=lag))
    p = Plant.from_scenario(sc, held=True)
    free = Plant.from_scenario(sc)
    q0, r0 = p.state.q.copy(), p.state.r.copy()
    assert p.held and np.all(p.state.omega == 0)  # supported: at rest
    u = np.random.default_rng(2).normal(size=(sc.n, 3))
    p.advance(u, 1000)  # 1 s; the COM offset would tilt a free payload
    free.advance(u, 1000)
    assert np.all(p.state.q == q0) and np.all(p.state.omega == 0)
    assert np.abs(free.state.q - q0).max() > 1e-3
    if lag == 0.0:
        np.testing.assert_allclose(p.state.r, r0 + u, atol=1e-12)  # every AM moved with its command
    else:
        # v = u (1 − e^(−t/τ)) from rest: r = r0 + u (T − τ (1 − e^(−T/τ)))
        np.testing.assert_allclose(p.state.r, r0 + u * (1.0 - lag * (1.0 - np.exp(-1.0 / lag))), atol=1e-9)
    assert p.release() is True and np.all(p.state.omega == np.array([0.1, -0.2, 0.3]))
    assert not p.held and p.release() is False
    q1 = p.state.q.copy()
    p.advance(np.zeros((sc.n, 3)), 10)
    assert np.abs(p.state.q - q1).max() > 0  # released: the attitude evolves


def test_release_without_spin_changes_nothing(nominal):
    p = Plant.from_scenario(nominal, held=True)
    s0 = p.state.copy()
    assert p.release() is False
    assert np.all(p.state.omega == s0.omega) and np.all(p.state.q == s0.q)


def _free_formation(scenario_dir):
    return load_scenario(scenario_dir / "free-formation.toml")


def test_ground_start_and_contact(scenario_dir):
    sc = _free_formation(scenario_dir)
    air = Plant.from_scenario(sc)
    p = Plant.from_scenario(sc, on_ground=True)
    height = float(-sc.payload.position_ned_m[2])
    assert p.params.ground_m == height
    np.testing.assert_allclose(p.state.r[:, 2], -height)  # level attitude: body z is up
    np.testing.assert_allclose(p.state.r[:, :2], air.state.r[:, :2])  # below the scenario positions
    up = np.tile([0.0, 0.0, 1.0], (sc.n, 1))
    second = int(round(1.0 / sc.plant.dt_s))
    p.advance(up * 2.0, second)  # climb 2 m/s for 1 s
    np.testing.assert_allclose(p.state.r[:, 2], -height + 2.0, atol=1e-9)
    p.advance(-up * 1.0 + [0.5, 0.0, 0.0], 3 * second)  # descend 3 m while moving north
    np.testing.assert_allclose(p.state.r[:, 2], -height, atol=1e-12)  # landed, not below the ground
    assert np.all(p.state.v[:, 2] == 0) and np.all(p.state.v[:, 0] == 0.5)
    np.testing.assert_allclose(p.state.r[:, 0], air.state.r[:, 0] + 1.5, atol=1e-9)


def test_ground_start_needs_no_payload(nominal):
    with pytest.raises(ValueError, match="payload"):
        Plant.from_scenario(nominal, on_ground=True)
