"""Pipeline-side vehicle registry: one schema module per vehicle, keyed like `sutm.stages.models.MODELS`.

An entry names the pydantic model of the `vehicle:` mapping (its `type` literal is the key), the
builder of the model's parameter vector, the mapping of MIL-F-8785C u/v/w parameters onto the
model's gust channels, and optional extra plan checks (whether a plan starts and ends at rest by
default is the model's `rest_default`, in `sutm.stages.models`). The scenario's vehicle union, its union tags and the "expected one of" wording are
built from this table, so a new vehicle is one module here plus one line below.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from pydantic import BaseModel

from sutm.stages.models import MODELS

from . import fixed_wing, quadrotor


@dataclass(frozen=True)
class VehicleSchema:
    name: str                      # the `vehicle.type` value and the key of MODELS
    model: type[BaseModel]         # schema of the `vehicle:` mapping
    params: Callable               # (vehicle, sigma (3,), length (3,), mean wind (3,), floor) -> params
    mil_spec_channels: Callable    # MIL-F-8785C dict -> (sigma (3,), length (3,)) per model channel
    check_plan: Callable | None = None  # (scenario, waypoints (N,3), corner times, fail) -> None


VEHICLES: dict[str, VehicleSchema] = {v.name: v for v in (
    VehicleSchema("quadrotor", quadrotor.QuadrotorVehicle, quadrotor.params, quadrotor.mil_spec_channels),
    VehicleSchema("fixed_wing", fixed_wing.FixedWingVehicle, fixed_wing.params, fixed_wing.mil_spec_channels,
                  fixed_wing.check_plan),
)}

if set(VEHICLES) != set(MODELS):  # a model without a schema (or the reverse) is a programming error
    raise ImportError(f"vehicle schemas {sorted(VEHICLES)} do not match the models {sorted(MODELS)}")

QuadrotorVehicle = quadrotor.QuadrotorVehicle
FixedWingVehicle = fixed_wing.FixedWingVehicle


def expected_types() -> str:
    """"'quadrotor' or 'fixed_wing'" (for messages)."""
    names = [repr(n) for n in VEHICLES]
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]
