"""Scenario schema of the quadrotor (appendix A): fields, gains, parameter vector, gust channels."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from sutm.stages.models import quadrotor

from ..fields import AirDensity, Mass, Strict, num, vec3, VehicleBase


class QuadrotorGains(Strict):
    """Dynamic-extension controller gains (A3-A5), diagonal; scalar or per axis [1/s]."""

    k_q: list[float] = Field((1.0, 1.0, 1.0), description="K_q, error-to-sliding-variable gain [1/s]")
    k_a: list[float] = Field((1.0, 1.0, 1.0), description="K_a, velocity-error gain [1/s]")
    lambda_q: list[float] = Field((1.0, 1.0, 1.0), description="Lambda_q, sliding-variable gain [1/s]")

    @field_validator("k_q", "lambda_q", mode="before")
    @classmethod
    def _pos(cls, v):
        return vec3(v, 0.0, 1e3, True, "gain")

    @field_validator("k_a", mode="before")
    @classmethod
    def _nonneg(cls, v):
        return vec3(v, 0.0, 1e3, False, "gain")


class QuadrotorVehicle(VehicleBase):
    type: Literal["quadrotor"]
    mass: Mass = Field(description="vehicle mass [kg]")
    air_density: AirDensity = Field(1.225, description="air density rho [kg/m^3]")
    reference_area: num(gt=0, le=1e3) = Field(description="drag reference area S [m^2]")
    drag_coefficient: num(ge=0, le=100.0) = Field(description="drag coefficient C_D [-]")
    max_acceleration: num(gt=0, le=100.0) = Field(
        4.9, description="largest commanded acceleration |r_des''| of a replanned path [m/s^2] (0.5 g): "
        "its corner blends are widened until they stay within it")
    gains: QuadrotorGains = QuadrotorGains()


def params(v: QuadrotorVehicle, sigma, length, mean_wind, airspeed_floor: float) -> np.ndarray:
    """The model's flat parameter vector (SI); sigma, length per inertial axis x, y, z."""
    return quadrotor.pack_params(v.mass, v.air_density, v.reference_area, v.drag_coefficient,
                                 v.gains.k_q, v.gains.k_a, v.gains.lambda_q, sigma, length,
                                 mean_wind, airspeed_floor)


def mil_spec_channels(d: dict) -> tuple[np.ndarray, np.ndarray]:
    """MIL-F-8785C u/v/w parameters onto the model's gust channels: the longitudinal (first-order)
    channel replicated on the inertial axes, u parameters on x and y, w parameters on z."""
    return (np.array([d["sigma_u"], d["sigma_u"], d["sigma_w"]]),
            np.array([d["L_u"], d["L_u"], d["L_w"]]))
