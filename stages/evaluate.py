"""The plan-evaluation seam: desired trajectory -> nominal -> LC -> tube -> scan, in one place.

`PlanEvaluator` is built once per run from the vehicle, its parameters, P0, the time grid (dt
[s], LC substeps), beta and the check interval, and turns any desired trajectory into a
`FlightCheck`. Both the declared plan (pipeline) and every candidate of the replanner go through
it, so both get the same numerical-fault checks: a NaN/inf or a genuinely indefinite covariance
raises one `NumericalFault(stage, t, what)` naming the sub-stage and the time. The steps are
public too (`simulate`, `propagate`, `tube`, `scan`) so the pipeline can time and record each.
`rescan` scans an existing tube against other obstacles without re-simulating.

Propagation (issue 20): `propagation="linear"` (default) is the paper's LC (`stages/lc.py`),
`"sigma_point"` the statistically linearized propagation of mean and covariance
(`stages/sigma_point.py`, rule `sigma_point`); its tube is centred on the propagated mean, not on
the nominal. Both pass the same finite/PSD checks, and the replanner gets whichever was chosen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .checks import LC_FULL_REL_TOL, PSD_REL_TOL, NumericalFault, check_finite, check_psd
from .geometry import ObstacleSet
from .lc import LCResult, propagate_covariance
from .sigma_point import SigmaPointResult, SigmaPointSettings, propagate_sigma_point
from .models import VehicleModel
from .nominal import NominalResult, TimeGrid, simulate_nominal
from .scan import ScanResult, scan_tube
from .trajectory import DesiredTrajectory
from .tube import TubeResult, compute_tube

PROPAGATION_METHODS = ("linear", "sigma_point")


@dataclass(frozen=True)
class FlightCheck:
    """One propagated and scanned plan; `scan` is against the obstacles it was evaluated with."""

    desired: DesiredTrajectory
    nominal: NominalResult
    lc: LCResult | SigmaPointResult  # the selected propagation's result
    tube: TubeResult
    scan: ScanResult

    @property
    def waypoints(self) -> np.ndarray:
        """(P, 3) waypoints of the desired trajectory [m]."""
        return self.desired.waypoints


@dataclass(frozen=True)
class PlanEvaluator:
    """Propagate and scan plans of one vehicle. dt [s] nominal step; lc_substeps (even) per LC step;
    beta in (0, 1); check_every: tube check interval in LC steps (>= 1); propagation: one of
    PROPAGATION_METHODS; sigma_point: the rule when propagation == "sigma_point"."""

    model: VehicleModel
    params: np.ndarray
    P0: np.ndarray
    dt: float
    lc_substeps: int
    beta: float
    check_every: int = 1
    propagation: str = "linear"
    sigma_point: SigmaPointSettings = SigmaPointSettings()

    def __post_init__(self):
        if self.propagation not in PROPAGATION_METHODS:
            raise ValueError(f"propagation must be one of {', '.join(PROPAGATION_METHODS)} (got {self.propagation!r})")
        if self.propagation == "sigma_point":
            self.sigma_point.weights(len(self.sigma_point.states(self.model)))  # raises on a bad rule

    def grid_for(self, desired: DesiredTrajectory) -> TimeGrid:
        """The smallest grid covering the trajectory's duration."""
        return TimeGrid.covering(desired.t_end - desired.t_start, self.dt, self.lc_substeps)

    def simulate(self, desired: DesiredTrajectory, grid: TimeGrid | None = None) -> NominalResult:
        """Stage nominal, checked finite."""
        nominal = simulate_nominal(self.model, self.params, desired, self.grid_for(desired) if grid is None else grid)
        check_finite("nominal", nominal.t_fine, nominal.x_fine, "the nominal state")
        return nominal

    def propagate(self, nominal: NominalResult) -> LCResult | SigmaPointResult:
        """Stage lc (the selected propagation), checked finite and positive semi-definite
        (position block at PSD_REL_TOL)."""
        if self.propagation == "sigma_point":
            lc = propagate_sigma_point(self.model, self.params, nominal, self.P0, self.sigma_point)
            check_finite("lc", lc.t, lc.x, "the propagated mean")
        else:
            lc = propagate_covariance(self.model, self.params, nominal, self.P0)
        check_finite("lc", lc.t, lc.P, "the covariance")
        check_psd("lc", lc.t, lc.position_cov, "the position covariance", PSD_REL_TOL)
        check_psd("lc", lc.t, lc.P, "the covariance", LC_FULL_REL_TOL)
        return lc

    def tube(self, nominal: NominalResult, lc: LCResult | SigmaPointResult) -> TubeResult:
        """Stage tube: the beta-ellipsoids at every check_every-th LC time, centred on the nominal
        (linear) or on the propagated mean (sigma_point)."""
        if isinstance(lc, SigmaPointResult):
            pos = lc.position_mean
        else:
            pos = nominal.x[:, list(self.model.position_index)]
        try:
            return compute_tube(lc.t, pos, lc.position_cov, self.beta, check_every=self.check_every)
        except ValueError as exc:  # unreachable after `propagate`'s checks unless called with other data
            raise NumericalFault("tube", float("nan"), str(exc)) from None

    def scan(self, tube: TubeResult, obstacles: ObstacleSet) -> ScanResult:
        """Stage scan: the checked ellipsoids against the obstacles near the tube (`scan.scan_tube`)."""
        scan = scan_tube(tube, obstacles)
        bad = np.flatnonzero(np.isnan(scan.pair_c2star))  # a NaN c*^2 compares as "no violation": never pass
        if len(bad):
            k, i = scan.pair_t[bad[0]], scan.pair_obstacle[bad[0]]
            raise NumericalFault("scan", float(scan.t[k]), f"c*^2 of obstacle {scan.names[i]} became NaN")
        i = np.flatnonzero(np.isnan(scan.clearance))
        if len(i):
            raise NumericalFault("scan", float("nan"), f"the clearance of obstacle {scan.names[i[0]]} is NaN")
        return scan

    def evaluate(self, desired: DesiredTrajectory, obstacles: ObstacleSet) -> FlightCheck:
        """desired -> nominal -> LC -> tube -> scan against `obstacles`."""
        nominal = self.simulate(desired)
        lc = self.propagate(nominal)
        tube = self.tube(nominal, lc)
        return FlightCheck(desired, nominal, lc, tube, self.scan(tube, obstacles))

    def rescan(self, check: FlightCheck, obstacles: ObstacleSet) -> FlightCheck:
        """The same flight scanned against `obstacles` (no re-simulation: nominal, LC, tube reused)."""
        return FlightCheck(check.desired, check.nominal, check.lc, check.tube, self.scan(check.tube, obstacles))
