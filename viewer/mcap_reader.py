"""Read one sutm run back from its MCAP file (the viewer's only input).

The run is read once, topic by topic, into numpy arrays (`RunData`); the viewer never imports
`sutm.stages`. Non-finite floats are stored as JSON null and come back as NaN. Time series are
read in both layouts: blocks of arrays per message (format 3) and one message per sample (1, 2). Optional topics
(Monte Carlo, tube and scan, replanning, the final plan) are None or empty when absent.

`load_run` raises `RunFileError` with a one-line message for a missing, unreadable, truncated,
corrupt (CRC) or foreign file, a non-regular file (FIFO, device, directory) or one above the
size cap (`runfile.read_run` does every check; the viewer never imports `sutm.stages`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sutm.pipeline import runfile  # the run-file contract; imports neither stages nor the pipeline
from sutm.pipeline.runfile import DATA_TOPICS, MCAP_MAGIC, PROFILE  # noqa: F401 - re-exported


class ViewerError(Exception):
    """Bad input to the viewer (file or address); the message is one line."""


class RunFileError(ViewerError):
    """A run file the viewer cannot open; the message is one line naming the file."""


def farray(values, shape_tail: tuple[int, ...] | None = None) -> np.ndarray:
    """Float array from JSON lists, null -> NaN; empty input -> shape (0, *shape_tail)."""
    if values is None:
        values = []
    a = np.array(values, dtype=float)
    if a.size == 0 and shape_tail is not None:
        return np.zeros((0, *shape_tail))
    return a


@dataclass
class Obstacle:
    name: str
    footprint: np.ndarray  # (K, 2) [m]
    z_min: float
    z_max: float
    is_box: bool = False


@dataclass
class Trajectory:
    """Nominal samples: t (K,), position (K, 3), desired position (K, 3)."""

    t: np.ndarray
    position: np.ndarray
    desired: np.ndarray


@dataclass
class Tube:
    t: np.ndarray           # (M,)
    center: np.ndarray      # (M, 3)
    semi_axes: np.ndarray   # (M, 3)
    quat_wxyz: np.ndarray   # (M, 4)
    violating: np.ndarray   # (M,) bool

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class Sigma:
    """Position standard deviation per axis over time."""

    t: np.ndarray       # (K,)
    sigma: np.ndarray   # (K, 3)


@dataclass
class ReplanIteration:
    m: int
    altitude: float
    obstacle_names: list[str]             # the N obstacles the planner buffers (a subset)
    buffers: np.ndarray                   # (N,)
    buffered_footprints: list[np.ndarray]  # N x (K, 2)
    path: np.ndarray                      # (P, 2)
    cost: float
    tree_edges: np.ndarray                # (E, 2, 2)
    tube: Tube | None
    clearance: np.ndarray                 # (N,)
    safe: bool | None = None


@dataclass
class RunData:
    path: Path
    scenario: dict
    obstacles: list[Obstacle]
    nominal: Trajectory
    lc: Sigma | None = None
    mc: Sigma | None = None
    mc_samples: np.ndarray | None = None   # (S, K', 3): the kept runs at mc_samples_t
    mc_samples_t: np.ndarray | None = None  # (K',) [s]: all output times, or (format 3, long flights) a thinned subset
    mc_summary: dict | None = None
    tube: Tube | None = None
    scan: dict | None = None
    summary: dict | None = None
    replan: list[ReplanIteration] = field(default_factory=list)
    replan_result: dict | None = None
    tube_final: Tube | None = None
    nominal_final: Trajectory | None = None
    scan_final: dict | None = None
    error: dict | None = None

    @property
    def name(self) -> str:
        return str(self.scenario.get("name", self.path.stem))

    @property
    def verdict(self) -> str:
        if self.error is not None:
            return "ERROR"
        if self.summary and self.summary.get("verdict"):
            return str(self.summary["verdict"])
        if self.replan_result and self.replan_result.get("verdict"):
            return str(self.replan_result["verdict"])
        scan = self.scan_final or self.scan
        if scan is not None and "safe" in scan:
            return "SAFE" if scan["safe"] else "UNSAFE"
        return "unknown"

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box (lo, hi) around everything the scene draws."""
        pts = [self.nominal.position, self.nominal.desired]
        for o in self.obstacles:
            fp = o.footprint
            pts.append(np.column_stack([fp, np.full(len(fp), o.z_min)]))
            pts.append(np.column_stack([fp, np.full(len(fp), o.z_max)]))
        for tube in (self.tube, self.tube_final):
            if tube is not None and len(tube):
                r = np.nanmax(tube.semi_axes, axis=1, keepdims=True)
                pts += [tube.center - r, tube.center + r]
        if self.nominal_final is not None:
            pts.append(self.nominal_final.position)
        for it in self.replan:
            if len(it.path):
                pts.append(np.column_stack([it.path, np.full(len(it.path), it.altitude)]))
        allp = np.concatenate([p.reshape(-1, 3) for p in pts if p.size])
        allp = allp[np.all(np.isfinite(allp), axis=1)]
        if not len(allp):
            return np.zeros(3), np.ones(3)
        return allp.min(axis=0), allp.max(axis=0)


def read_messages(path: Path) -> tuple[dict[str, list[dict]], str]:
    """All sutm data messages by topic (decoded JSON, in log-time order) and the format version,
    read and verified through the run-file contract (`sutm.pipeline.runfile.read_run`)."""
    try:
        contents = runfile.read_run(path)
    except runfile.RunFileError as exc:
        raise RunFileError(str(exc)) from None
    by_topic: dict[str, list[dict]] = {}
    try:
        for topic in DATA_TOPICS:
            msgs = contents.topics.get(topic)
            if msgs:
                by_topic[topic] = [runfile.decode_json(data) for _t, data in sorted(msgs, key=lambda m: m[0])]
    except (ValueError, UnicodeDecodeError) as exc:
        raise RunFileError(f"{_one_line(path)}: corrupt sutm run (a message is not valid JSON: "
                           f"{_one_line(exc)})") from None
    return by_topic, contents.format_version


_one_line = runfile.one_line


def _is_block(msgs: list[dict]) -> bool:
    """Format 3 writes a series as blocks of arrays ({"t": [..], ...}); earlier formats one sample a message."""
    return bool(msgs) and isinstance(msgs[0].get("t"), list)


def _series(msgs: list[dict], key: str, tail: tuple[int, ...], fill=None) -> np.ndarray:
    """One field of a series over all its messages, (K, *tail) (NaN where a message lacks it)."""
    if _is_block(msgs):
        parts = []
        for m in msgs:
            k = len(m["t"])
            v = m.get(key)
            parts.append(farray(v, tail).reshape(k, *tail) if v is not None and k else np.full((k, *tail), np.nan))
        return np.concatenate(parts) if parts else np.zeros((0, *tail))
    rows = [m.get(key) if m.get(key) is not None else (fill if fill is not None else [np.nan] * int(np.prod(tail)))
            for m in msgs]
    return farray(rows, tail).reshape(len(msgs), *tail)


def _times(msgs: list[dict]) -> np.ndarray:
    if _is_block(msgs):
        return np.concatenate([farray(m["t"]) for m in msgs]) if msgs else np.zeros(0)
    return farray([m["t"] for m in msgs])


def _trajectory(msgs: list[dict], position_index: list[int]) -> Trajectory:
    t = _times(msgs)
    if _is_block(msgs):
        state = np.concatenate([farray(m["state"]).reshape(len(m["t"]), -1) for m in msgs])
    else:
        state = farray([m["state"] for m in msgs])
    pos = state[:, position_index] if state.ndim == 2 and state.size else np.zeros((len(t), 3))
    desired = _series(msgs, "desired", (9,))
    des = desired[:, :3] if desired.ndim == 2 and desired.shape[1] >= 3 else np.full((len(t), 3), np.nan)
    return Trajectory(t=t, position=pos, desired=des)


def _tube(msgs: list[dict]) -> Tube:
    if _is_block(msgs):
        viol = np.concatenate([np.array([bool(v) for v in (m.get("violating") or [False] * len(m["t"]))], bool)
                               for m in msgs])
        return _tube_arrays(_times(msgs), _series(msgs, "center", (3,)), _series(msgs, "semi_axes", (3,)),
                            _series(msgs, "quat_wxyz", (4,)), viol)
    return _tube_arrays(
        [m["t"] for m in msgs], [m["center"] for m in msgs], [m["semi_axes"] for m in msgs],
        [m["quat_wxyz"] for m in msgs], [bool(m.get("violating")) for m in msgs])


def _tube_arrays(t, center, semi_axes, quat, violating) -> Tube:
    t = farray(t)
    n = len(t)
    center = farray(center, (3,)).reshape(n, 3)
    semi = farray(semi_axes, (3,)).reshape(n, 3)
    quat = farray(quat, (4,)).reshape(n, 4)
    viol = np.array([bool(v) for v in (violating if violating is not None else [False] * n)], dtype=bool)
    if len(viol) != n:
        viol = np.zeros(n, bool)
    return Tube(t=t, center=center, semi_axes=semi, quat_wxyz=quat, violating=viol)


def _sigma(msgs: list[dict]) -> Sigma:
    return Sigma(t=_times(msgs), sigma=_series(msgs, "position_sigma", (3,)))


def _iteration(msg: dict, all_names: list[str]) -> ReplanIteration:
    tube = msg.get("tube")
    tube_obj = None
    if isinstance(tube, dict) and tube.get("t") is not None:
        tube_obj = _tube_arrays(tube.get("t"), tube.get("center"), tube.get("semi_axes"),
                                tube.get("quat_wxyz"), tube.get("violating"))
    fps = [farray(fp, (2,)).reshape(-1, 2) for fp in (msg.get("buffered_footprints") or [])]
    edges = farray(msg.get("tree_edges"), (2, 2))
    edges = edges.reshape(-1, 2, 2) if edges.size else np.zeros((0, 2, 2))
    path = farray(msg.get("path"), (2,))
    path = path.reshape(-1, path.shape[-1])[:, :2] if path.size else np.zeros((0, 2))
    buffers = farray(msg.get("buffers"))
    clearance = farray(msg.get("clearance"))
    names = [str(n) for n in msg.get("obstacle_names") or all_names[:len(fps)]]
    safe = msg.get("safe")
    return ReplanIteration(
        m=int(msg.get("m", 0)), altitude=float(msg.get("altitude") or 0.0), obstacle_names=names,
        buffers=buffers, buffered_footprints=fps, path=path,
        cost=float("nan") if msg.get("cost") is None else float(msg["cost"]),
        tree_edges=edges, tube=tube_obj, clearance=clearance, safe=None if safe is None else bool(safe))


def load_run(path: str | os.PathLike) -> RunData:
    """Read a run's MCAP file once; raise RunFileError (one line) if it cannot be used."""
    path = Path(path)
    by_topic, _ = read_messages(path)
    if "/sutm/scenario" not in by_topic:
        raise RunFileError(f"{_one_line(path)}: not a sutm run (no /sutm/scenario message)")
    if not by_topic.get("/sutm/nominal"):
        raise RunFileError(f"{_one_line(path)}: incomplete sutm run (no /sutm/nominal messages)")
    try:
        return _build(path, by_topic)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise RunFileError(f"{_one_line(path)}: malformed sutm run ({type(exc).__name__}: {_one_line(exc)})") from None


def _build(path: Path, by_topic: dict[str, list[dict]]) -> RunData:
    scenario = by_topic["/sutm/scenario"][0]
    pidx = [int(i) for i in scenario.get("position_index") or [0, 1, 2]]
    obstacles = [Obstacle(name=str(o["name"]), footprint=farray(o["footprint"], (2,)).reshape(-1, 2),
                          z_min=float(o.get("z_min") or 0.0), z_max=float(o["z_max"]),
                          is_box=bool(o.get("is_box", False)))
                 for o in scenario.get("obstacles") or []]

    def once(topic):
        msgs = by_topic.get(topic)
        return msgs[-1] if msgs else None

    run = RunData(path=path, scenario=scenario, obstacles=obstacles,
                  nominal=_trajectory(by_topic["/sutm/nominal"], pidx))
    if by_topic.get("/sutm/lc"):
        run.lc = _sigma(by_topic["/sutm/lc"])
    if by_topic.get("/sutm/mc/stats"):
        run.mc = _sigma(by_topic["/sutm/mc/stats"])
    samples = once("/sutm/mc/samples")
    if samples is not None and samples.get("positions"):
        pos = farray(samples["positions"])
        if pos.ndim == 3 and pos.shape[2] == 3:
            run.mc_samples = pos
            ts = farray(samples.get("t"))
            run.mc_samples_t = ts if ts.shape == (pos.shape[1],) else None
    run.mc_summary = once("/sutm/mc/summary")
    if by_topic.get("/sutm/tube"):
        run.tube = _tube(by_topic["/sutm/tube"])
    run.scan = once("/sutm/scan")
    run.summary = once("/sutm/summary")
    names = [o.name for o in obstacles]
    run.replan = sorted((_iteration(m, names) for m in by_topic.get("/sutm/replan/iteration", [])),
                        key=lambda it: it.m)
    run.replan_result = once("/sutm/replan/result")
    if by_topic.get("/sutm/tube_final"):
        run.tube_final = _tube(by_topic["/sutm/tube_final"])
    if by_topic.get("/sutm/nominal_final"):
        run.nominal_final = _trajectory(by_topic["/sutm/nominal_final"], pidx)
    run.scan_final = once("/sutm/scan_final")
    run.error = once("/sutm/error")
    return run
