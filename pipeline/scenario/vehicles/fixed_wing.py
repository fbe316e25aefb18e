"""Scenario schema of the fixed-wing (appendix B): fields, gains, parameter vector, gust channels,
and the plan checks its controller needs (V_des > 0, no +-90 deg pitch, corners within the bank limit)."""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import Field

from sutm.stages.models import fixedwing
from sutm.stages.trajectory import build_desired_trajectory, corner_feasibility

from ..fields import AirDensity, Gain, Mass, Strict, num, VehicleBase


class FixedWingGains(Strict):
    """Inner/outer-loop gains of appendix B."""

    kappa_mu: Gain = Field(1.0, description="bank per heading error, mu = kappa_mu (psi_des - psi) [-]")
    kappa_cl: Gain = Field(1.0, description="lift coefficient per flight-path error [1/rad]")
    kappa_t1: Gain = Field(5.0, description="thrust lag rate [1/s]")
    kappa_t2: Gain = Field(2.0, description="thrust per airspeed error [N s/m]")
    kappa_h: Gain = Field(0.3, description="altitude loop gain [1/s]")
    kappa_eta: Gain = Field(0.3, description="lateral position gain kappa [1/s]")
    lambda_f: Annotated[list[Gain], Field(min_length=2, max_length=2)] = Field(
        [0.5, 0.5], description="lateral loop Lambda_f diagonal [1/s]")


class FixedWingVehicle(VehicleBase):
    type: Literal["fixed_wing"]
    mass: Mass = Field(description="vehicle mass [kg]")
    air_density: AirDensity = Field(1.225, description="air density rho [kg/m^3]")
    wing_area: num(gt=0, le=1e3) = Field(description="wing area S [m^2]")
    cd0: num(ge=0, le=10.0) = Field(description="zero-lift drag coefficient C_D0 [-]")
    k_induced: num(ge=0, le=10.0) = Field(description="drag-polar factor K in C_D = C_D0 + K C_L^2 [-]")
    gravity: num(gt=0, le=100.0) = Field(9.80665, description="gravitational acceleration [m/s^2]")
    max_bank: num(ge=math.radians(5.0), le=math.radians(75.0)) = Field(
        math.radians(30.0), description="bank limit mu_max [rad], 5-75 deg (0.0873-1.309 rad); the bank "
        "command kappa_mu (psi_des - psi) is smoothly saturated at +-mu_max")
    gains: FixedWingGains = FixedWingGains()


def params(v: FixedWingVehicle, sigma, length, mean_wind, airspeed_floor: float) -> np.ndarray:
    """The model's flat parameter vector (SI); sigma, length per channel u, v, w."""
    g = v.gains
    return fixedwing.pack_params(v.mass, v.air_density, v.wing_area, v.cd0, v.k_induced, g.kappa_mu,
                                 g.kappa_cl, g.kappa_t1, g.kappa_t2, g.kappa_h, g.kappa_eta, g.lambda_f,
                                 sigma, length, mean_wind, airspeed_floor, v.gravity, v.max_bank)


def mil_spec_channels(d: dict) -> tuple[np.ndarray, np.ndarray]:
    """MIL-F-8785C parameters on the body channels u, v, w as they are."""
    return (np.array([d["sigma_u"], d["sigma_v"], d["sigma_w"]]),
            np.array([d["L_u"], d["L_v"], d["L_w"]]))


def check_plan(s, pts: np.ndarray, ct: np.ndarray, fail) -> None:
    """The fixed-wing's controller divides by V_des and by cos(gamma): its desired air-relative
    velocity must stay >= 1 m/s and flatter than ~78 deg on every leg and through every blended corner."""
    if s.plan.start_at_rest:
        fail("plan.start_at_rest", "a fixed-wing cannot start or end at rest (V_des = 0)")
    if s.plan.end_at_rest:
        fail("plan.end_at_rest", "a fixed-wing cannot start or end at rest (V_des = 0)")
    v = np.diff(pts, axis=0) / np.diff(ct)[:, None]
    vair = v - np.asarray(s.wind.mean)
    horiz = np.linalg.norm(vair[:, :2], axis=1)
    speed = np.linalg.norm(vair, axis=1)
    if np.any(speed < 1.0):
        i = int(np.argmax(speed < 1.0))
        fail(f"plan.waypoints[{i + 1}]", f"expected a leg airspeed of at least 1 m/s for the fixed-wing "
                                         f"(V_des = 0; got {speed[i]:.3g} m/s)")
    if np.any(horiz < 0.2 * speed):
        i = int(np.argmax(horiz < 0.2 * speed))
        fail(f"plan.waypoints[{i + 1}]", "expected a fixed-wing leg flatter than ~78 deg (the controller is "
                                         f"singular at +-90 deg pitch; got {math.degrees(math.asin(min(1.0, abs(vair[i, 2]) / speed[i]))):.1f} deg)")
    if len(vair) >= 2:
        # inside corner j's window the desired velocity is (1 - S) v_{j-1} + S v_j, S in [0, 1]
        S = np.linspace(0.0, 1.0, 65)[None, :, None]
        blend = (1.0 - S) * vair[:-1, None, :] + S * vair[1:, None, :]  # (corners, 65, 3)
        bs = np.linalg.norm(blend, axis=2)
        bh = np.linalg.norm(blend[..., :2], axis=2)
        slow = bs.min(axis=1) < 1.0
        if np.any(slow):
            j = int(np.argmax(slow))
            fail(f"plan.waypoints[{j + 1}]", f"expected the fixed-wing's blended turn at this waypoint to keep "
                                             f"an airspeed of at least 1 m/s (V_des = 0 mid-turn; got "
                                             f"{bs[j].min():.3g} m/s: the plan reverses direction)")
        steep = np.any(bh < 0.2 * bs, axis=1)
        if np.any(steep):
            j = int(np.argmax(steep))
            fail(f"plan.waypoints[{j + 1}]", "expected the fixed-wing's blended turn at this waypoint flatter "
                                             "than ~78 deg (the controller is singular at +-90 deg pitch)")
    if s.plan.corners != "planner":  # fillet arcs keep the bank limit by construction
        check_corners(s, pts, ct, fail)


def check_corners(s, pts: np.ndarray, ct: np.ndarray, fail) -> None:
    """Every blended corner of the declared plan within the bank limit: its peak horizontal
    acceleration 1.5 |dv_h| / w needs tan(mu) = a / g <= tan(max_bank) (`corner_feasibility`)."""
    traj = build_desired_trajectory(pts, ct, s.plan.blend_time, False, False)
    bad = corner_feasibility(traj, s.vehicle.max_bank, s.vehicle.gravity)
    if bad:
        c = max(bad, key=lambda b: b.bank_needed)
        fail(f"plan.waypoints[{c.index}]",
             f"expected a corner the fixed-wing can fly at its speed: it turns {math.degrees(c.turn_angle):.0f}° "
             f"in a {traj.widths[c.index]:.2f} s blend, a peak acceleration of {c.acceleration:.2f} m/s^2 that "
             f"needs a bank of {math.degrees(c.bank_needed):.0f}° (max_bank {math.degrees(c.bank_max):.0f}°); "
             f"lengthen plan.blend_time, fly slower or split the turn "
             f"(got {len(bad)} such corner{'s' if len(bad) > 1 else ''})")
