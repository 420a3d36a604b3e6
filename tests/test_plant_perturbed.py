"""The plant as a car the controller was not told about: its preset's tyres,
mass and inertia scaled (``[vehicle_scale]``), and its wheels off the angle
the EPS reports (``[eps] angle_offset_rad``)."""

import math
from dataclasses import replace

import pytest

from hil.control.model import discretise, lateral_error_model
from hil.control.vehicle import SEDAN
from hil.tables import ConfigError
from hil.wire.matrix import CanMatrix
from plant.emulator import Emulator
from plant.eps import ActuatorParams
from plant.scenario import BUILTIN, Scenario, load_scenario, scenario_from_dict, scenario_to_dict
from plant.vehicles import VehicleScale


def test_a_scaled_car_is_its_preset_scaled_and_round_trips_through_a_file(tmp_path):
    scale = VehicleScale(cf=1.3, cr=0.7, mass=1.2, inertia=0.8)
    p = scale.apply(SEDAN)
    assert (p.cf_n_per_rad, p.cr_n_per_rad) == pytest.approx((1.3 * SEDAN.cf_n_per_rad, 0.7 * SEDAN.cr_n_per_rad))
    assert (p.mass_kg, p.yaw_inertia_kgm2) == pytest.approx((1.2 * SEDAN.mass_kg, 0.8 * SEDAN.yaw_inertia_kgm2))
    path = tmp_path / "car.toml"
    path.write_text(
        "[vehicle_scale]\ncf = 1.3\ncr = 0.7\nmass = 1.2\ninertia = 0.8\n[eps]\nangle_offset_rad = -0.008\n"
    )
    sc = load_scenario(str(path))
    assert sc.vehicle_scale == scale and sc.eps.angle_offset_rad == -0.008
    assert scenario_from_dict(scenario_to_dict(sc), "again") == sc


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[vehicle_scale]\ncf = 0.4\n", r"vehicle_scale\] cf must be in 0.5..2"),
        ("[vehicle_scale]\nmass = nan\n", "mass must be in 0.5..2"),
        ("[vehicle_scale]\nwheels = 4.0\n", "wheels"),
        ("[eps]\nangle_offset_rad = 0.06\n", "angle_offset_rad must be in -0.05..0.05"),
        ('model = "nonlinear"\nvehicle = "bmw_320i"\n[vehicle_scale]\ncf = 1.2\n', "cf and cr must be equal"),
    ],
)
def test_bad_perturbations_are_named(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_scenario(str(path))


def drift(scenario: Scenario, steps: int = 300) -> Emulator:
    """The plant with nobody steering: the EPS holds its angle at zero."""
    emu = Emulator(scenario, CanMatrix(), keep_series=False)
    for _ in range(steps):
        emu.frames(lockstep=False)
        emu.advance()
    return emu


def test_an_offset_wheel_turns_a_car_nobody_steers_and_a_straight_one_does_not():
    base = replace(BUILTIN["lane_change"], requests=(), duration_s=3.0)
    straight = drift(base)
    assert straight.vehicle.pose().yaw_rate_rps == 0.0
    off = drift(replace(base, eps=ActuatorParams(angle_offset_rad=0.005)))
    pose = off.vehicle.pose()
    assert off.eps.angle == 0.0 and off.eps.road_wheel_rad == 0.005
    # Steady state of the linear sedan at 30 m/s: r = V / (l + K_us V^2) * delta.
    expected = 30.0 / (SEDAN.wheelbase_m + SEDAN.understeer_gradient_rad_per_mps2 * 30.0**2) * 0.005
    assert pose.yaw_rate_rps == pytest.approx(expected, rel=0.02)


def test_the_linear_plant_runs_the_scaled_car():
    scale = VehicleScale(cf=0.7, cr=1.3)
    emu = Emulator(replace(BUILTIN["lane_change"], vehicle_scale=scale), CanMatrix(), keep_series=False)
    model = discretise(lateral_error_model(scale.apply(SEDAN), 30.0, 10.0), emu.dt)
    assert emu.vehicle.params == scale.apply(SEDAN)
    assert emu.vehicle._model(30.0)[1].Phi == pytest.approx(model.Phi)


def test_the_nonlinear_plant_scales_mass_inertia_and_both_tyres():
    pytest.importorskip("vehiclemodels")
    sc = replace(BUILTIN["curvy_road"], vehicle_scale=VehicleScale(cf=1.2, cr=1.2, mass=0.9, inertia=1.1))
    emu = Emulator(sc, CanMatrix(), keep_series=False)
    plain = Emulator(BUILTIN["curvy_road"], CanMatrix(), keep_series=False)
    assert emu.vehicle.p.m == pytest.approx(0.9 * plain.vehicle.p.m)
    assert emu.vehicle.p.I_z == pytest.approx(1.1 * plain.vehicle.p.I_z)
    assert emu.vehicle.p.tire.p_ky1 == pytest.approx(1.2 * plain.vehicle.p.tire.p_ky1)
    # A fresh plant is not touched by another's scaling (the library's parameters are per call).
    assert Emulator(BUILTIN["curvy_road"], CanMatrix(), keep_series=False).vehicle.p.tire.p_ky1 == pytest.approx(
        plain.vehicle.p.tire.p_ky1
    )
    assert math.isfinite(emu.vehicle.p.m)
