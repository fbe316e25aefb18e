"""`sutm batch`: inputs, per-plan screening, resumability, fault tolerance, executors, conflicts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sutm.pipeline.batch import BatchOptions, run_batch
from sutm.pipeline.batch.conflicts import find_conflicts, volume_table
from sutm.pipeline.batch.inputs import BatchInputError, parse_start_time, plan_seed, read_inputs
from sutm.pipeline.batch.worker import ScreenOptions, screen_plan
from sutm.stages.volumes import tube_volumes

ROOT = Path(__file__).resolve().parents[1]
CITY = ROOT / "scenarios" / "city.yaml"


def _day(n, seed=0):
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_day", ROOT / "scripts" / "make_day.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.day_plans(n, seed)


def _jsonl(tmp_path, plans, name="plans.jsonl") -> Path:
    p = tmp_path / name
    p.write_text("".join(json.dumps(x) + "\n" for x in plans))
    return p


def _rows(path: Path) -> dict:
    rows = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        r.pop("seconds", None)
        rows[r["id"]] = r
    return rows


# --- inputs ------------------------------------------------------------------------------------

@pytest.mark.parametrize("line, field", [
    ("not json", "line 1"),
    ("[1, 2]", "line 1"),
    ('{"id": "a", "waypoints": [[0, 0], [1, 0]], "speed": 1, "colour": "red"}', "line 1: colour"),
    ('{"waypoints": [[0, 0], [1, 0]], "speed": 1}', "line 1: id"),
    ('{"id": "a/b", "waypoints": [[0, 0], [1, 0]], "speed": 1}', "line 1: id"),
    ('{"id": "a", "speed": 1}', "line 1: waypoints"),
    ('{"id": "a", "waypoints": [[0, 0], [1, 0]], "speed": NaN}', "line 1"),
    ('{"id": "a", "waypoints": [[0, 0], [1, 0]], "speed": 1, "start_time": "yesterday"}', "line 1: start_time"),
])
def test_bad_jsonl_is_one_line_error(tmp_path, line, field):
    p = tmp_path / "p.jsonl"
    p.write_text(line + "\n")
    with pytest.raises(BatchInputError) as e:
        read_inputs([p], CITY)
    msg = str(e.value)
    assert "\n" not in msg and str(p) in msg and field in msg


def test_duplicate_ids_and_missing_base(tmp_path):
    plan = {"id": "a", "waypoints": [[-180, 0], [180, 0]], "speed": 6}
    p = _jsonl(tmp_path, [plan, plan])
    with pytest.raises(BatchInputError, match="line 2: id.*unique"):
        read_inputs([p], CITY)
    with pytest.raises(BatchInputError, match="--base"):
        read_inputs([_jsonl(tmp_path, [plan], "q.jsonl")], None)


def test_an_invalid_base_stops_the_batch_in_one_line(tmp_path):
    """A base scenario with a problem no plan can override (beta 0) is exit 2 before any plan,
    not one ERROR row per plan; a vehicle problem is left to the plans' "vehicle" overrides."""
    import yaml

    from sutm.pipeline.scenario import ScenarioError

    data = yaml.safe_load(CITY.read_text())
    data["beta"] = 0.0
    bad = tmp_path / "bad_base.yaml"
    bad.write_text(yaml.safe_dump(data))
    plans = _jsonl(tmp_path, [{"id": "a", "waypoints": [[-180, 0], [180, 0]], "speed": 6}])
    with pytest.raises(ScenarioError) as e:
        read_inputs([plans], bad)
    assert e.value.field == "beta" and "\n" not in str(e.value)
    data["beta"] = 0.999
    data["vehicle"]["mass"] = -1.0  # a plan's "vehicle" may fix this one
    veh = tmp_path / "veh_base.yaml"
    veh.write_text(yaml.safe_dump(data))
    assert len(read_inputs([plans], veh).plans) == 1


@pytest.mark.parametrize("address, needle", [
    ("garbage", "expected a Dask scheduler address"),
    ("tcp://:8786", "expected a Dask scheduler address"),
    ("tcp://127.0.0.1:99999", "expected a Dask scheduler address"),
    ("tcp://127.0.0.1:1", "no Dask scheduler reachable"),
])
def test_a_bad_scheduler_address_fails_at_once_and_writes_nothing(tmp_path, address, needle):
    plans = _jsonl(tmp_path, [{"id": "a", "waypoints": [[-180, 0], [180, 0]], "speed": 6}])
    out = tmp_path / "out"
    t0 = time.perf_counter()
    with pytest.raises(BatchInputError, match="--scheduler") as e:
        run_batch([plans], BatchOptions(out_dir=out, scheduler=address), base=CITY)
    assert needle in str(e.value) and time.perf_counter() - t0 < 10.0
    assert not out.exists()


def test_batch_rows_use_the_scenarios_risk_budget(tmp_path):
    """The row's verdict is about the base's risk.max_collision_probability, not 1 - beta: with beta
    0.5 and a 0.1 % budget, a street plan that ~6 % of the runs fly into b23 was SAFE against 0.5."""
    import yaml

    data = yaml.safe_load(CITY.read_text())
    data["beta"] = 0.5
    data["risk"] = {"max_collision_probability": 1e-3}
    base = tmp_path / "strict.yaml"
    base.write_text(yaml.safe_dump(data))
    plans = _jsonl(tmp_path, [{"id": "d1", "waypoints": [[-180, 0], [180, 0]], "speed": 6.0}])
    run_batch([plans], BatchOptions(out_dir=tmp_path / "out", workers=1, mc_runs=400, conflicts=False), base=base)
    row = _rows(tmp_path / "out" / "results.jsonl")["d1"]
    assert row["verification"]["budget"] == pytest.approx(1e-3)
    assert row["verdict"] != "SAFE" and row["verification"]["collision_count"] > 0


def test_batch_rows_treat_the_ground_as_an_obstacle(tmp_path):
    """A plan 1.5 m above the ground in the city's gusts: the tube reaches below z = 0, so the row
    is UNSAFE naming the ground, with and without the Monte Carlo (which counts the runs there)."""
    import yaml

    data = yaml.safe_load(CITY.read_text())
    base = tmp_path / "base.yaml"
    base.write_text(yaml.safe_dump(data))
    plans = _jsonl(tmp_path, [{"id": "low", "waypoints": [[-180, 30], [180, 30]], "speed": 6.0, "altitude": 1.5},
                              {"id": "high", "waypoints": [[-180, 30], [180, 30]], "speed": 6.0, "altitude": 60.0}])
    for runs, out in ((0, "a"), (300, "b")):
        run_batch([plans], BatchOptions(out_dir=tmp_path / out, workers=1, mc_runs=runs, conflicts=False), base=base)
        rows = _rows(tmp_path / out / "results.jsonl")
        low, high = rows["low"], rows["high"]
        assert low["verdict"] == "UNSAFE" and any("ground" in r["message"] for r in low["verdict_reasons"]), low
        assert high["verdict"] != "UNSAFE" or not any("ground" in r["message"] for r in high["verdict_reasons"])
        if runs:
            assert low["verification"]["per_obstacle"]["ground"]["count"] > 0


def test_start_time_parsing():
    assert parse_start_time("1970-01-01T00:01:00Z", "f", "x") == 60.0
    assert parse_start_time("1970-01-01T00:00:01.5Z", "f", "x") == 1.5
    assert parse_start_time(12.5, "f", "x") == 12.5
    for bad in ("2026-12-15 08:00:00", "2026-12-15T08:00:00+02:00", True, None, float("inf")):
        with pytest.raises(BatchInputError):
            parse_start_time(bad, "f", "x")


def test_plan_seed_depends_on_batch_seed_and_id_only():
    assert plan_seed(1, "a") == plan_seed(1, "a")
    assert len({plan_seed(1, "a"), plan_seed(2, "a"), plan_seed(1, "b")}) == 3
    assert 0 <= plan_seed(2**63 - 1, "x") < 2**63


# --- per-plan screening ---------------------------------------------------------------------------

def test_screen_plan_matches_a_single_run_and_is_honest(tmp_path):
    """A JSONL plan identical to the city's declared plan screens exactly like the city scenario:
    same clearance; UNSAFE (b23); and a clear plan is UNVERIFIED without a Monte Carlo, never SAFE."""
    from sutm.pipeline.run import prepare, tube_and_scan
    from sutm.pipeline.scenario import load_scenario
    from sutm.stages.lc import propagate_covariance
    from sutm.stages.nominal import simulate_nominal

    s, text = load_scenario(CITY)
    prep = prepare(s, text, str(CITY))
    nom = simulate_nominal(prep.model, prep.params, prep.desired, prep.grid)
    _tube, scan = tube_and_scan(prep, nom, propagate_covariance(prep.model, prep.params, nom, prep.P0))
    plans = [{"id": "declared", "waypoints": [[-180.0, 0.0], [180.0, 0.0]], "speed": 6.0},
             {"id": "north", "waypoints": [[-180.0, 60.0], [180.0, 60.0]], "speed": 6.0}]
    inp = read_inputs([_jsonl(tmp_path, plans)], CITY)
    row, vols, intent = screen_plan(inp.plans[0], inp.bases, ScreenOptions())
    assert intent is None  # city.yaml has no origin
    assert row["verdict"] == "UNSAFE" and row["critical_obstacle"] == "b23"
    assert row["min_clearance_m"] == pytest.approx(float(np.nanmin(scan.clearance)), rel=1e-12)
    assert [v["obstacle"] for v in row["violations"]] == ["b23"]
    assert row["lc_risk"]["entry_bound_max_obstacle"] == "b23" and row["lc_risk"]["entry_bound_any"] > 0.01
    row2, _, _ = screen_plan(inp.plans[1], inp.bases, ScreenOptions())
    assert row2["verdict"] == "UNVERIFIED" and row2["min_clearance_m"] > 0
    assert {r["code"] for r in row2["verdict_reasons"]} == {"tube_clear", "mc_not_run"}
    assert row2["verification"] is None and 0.0 <= row2["lc_risk"]["entry_bound_any"] < 1e-3


def test_screen_plan_with_monte_carlo_gives_clopper_pearson_figures(tmp_path):
    """--mc-runs: the verdict rule's verification figures; 300 clean runs cannot certify 1e-3."""
    from sutm.stages.risk import cp_upper

    plans = [{"id": "north", "waypoints": [[-180.0, 60.0], [-60.0, 60.0]], "speed": 6.0}]
    inp = read_inputs([_jsonl(tmp_path, plans)], CITY)
    row, _, _ = screen_plan(inp.plans[0], inp.bases, ScreenOptions(mc_runs=300))
    v = row["verification"]
    assert v["runs"] == 300 and v["collision_count"] == 0 and v["upper95"] == pytest.approx(cp_upper(0, 300))
    assert row["verdict"] == "UNVERIFIED" and "mc_too_few_runs" in {r["code"] for r in row["verdict_reasons"]}


def test_batch_monte_carlo_uses_the_k_sigma_divergence_rule(tmp_path, monkeypatch):
    """A batch row's Monte Carlo stops runs by the same k-sigma rule against the plan's LC as
    `sutm run` (it knew only non-finite states), so a diverging run blocks SAFE there too."""
    from sutm.stages import mc as mc_mod

    seen = []
    real = mc_mod.run_monte_carlo

    def spy(*a, **kw):
        r = real(*a, **kw)
        seen.append(r)
        return r

    monkeypatch.setattr(mc_mod, "run_monte_carlo", spy)
    plans = [{"id": "north", "waypoints": [[-180.0, 60.0], [-60.0, 60.0]], "speed": 6.0}]
    inp = read_inputs([_jsonl(tmp_path, plans)], CITY)
    screen_plan(inp.plans[0], inp.bases, ScreenOptions(mc_runs=64))
    assert len(seen) == 1 and "sqrt(trace Sigma_LC(t))" in seen[0].divergence_rule
    assert seen[0].ground_window is not None


def test_numerical_fault_is_an_error_row_naming_stage_and_time(tmp_path, monkeypatch):
    from sutm.stages.checks import NumericalFault
    from sutm.stages.evaluate import PlanEvaluator

    def boom(self, nominal):
        raise NumericalFault("lc", 12.5, "the covariance became NaN/inf")

    monkeypatch.setattr(PlanEvaluator, "propagate", boom)
    plans = [{"id": "p", "waypoints": [[-180.0, 60.0], [180.0, 60.0]], "speed": 6.0}]
    inp = read_inputs([_jsonl(tmp_path, plans)], CITY)
    row, vols, _ = screen_plan(inp.plans[0], inp.bases, ScreenOptions())
    assert row["verdict"] == "ERROR" and vols is None
    assert row["error"]["stage"] == "lc" and row["error"]["t_s"] == 12.5 and "12.5" in row["error"]["message"]


def test_plan_against_a_geodetic_base_gets_a_valid_intent(tmp_path):
    from sutm.pipeline.utm.intent import validate_intent

    plans = [{"id": "g1", "waypoints": [[-180.0, -10.0], [70.0, -10.0]], "speed": 8.0,
              "start_time": "2026-06-01T15:00:00Z"}]
    inp = read_inputs([_jsonl(tmp_path, plans)], ROOT / "scenarios" / "geodetic_city.yaml")
    row, vols, intent = screen_plan(inp.plans[0], inp.bases, ScreenOptions())
    assert row["error"] is None and validate_intent(intent) is None
    assert intent["volumes"][0]["time_start"]["value"].startswith("2026-06-01T14:59:")  # start minus the pad
    assert len(intent["volumes"]) == len(vols)  # the same volumes, in WGS84


def _geo_copy(tmp_path: Path, name: str = "geo") -> Path:
    """A copy of geodetic_city.yaml with its GeoJSON in <dir>/data/, returned as the base path."""
    import shutil

    d = tmp_path / name
    (d / "data").mkdir(parents=True)
    shutil.copy(ROOT / "scenarios" / "geodetic_city.yaml", d / "geodetic_city.yaml")
    shutil.copy(ROOT / "scenarios" / "data" / "downtown.geojson", d / "data" / "downtown.geojson")
    return d / "geodetic_city.yaml"


def _add_block_on_path(geojson: Path) -> None:
    """A 60 m block at local x = -145..-135, y = -15..-5 (the plans' path y = -10), in lat/lng."""
    from sutm.pipeline.scenario import load_scenario

    s, _ = load_scenario(geojson.parent.parent / "geodetic_city.yaml")
    frame = s.origin.frame
    ring = []
    for x, y in ((-145, -15), (-135, -15), (-135, -5), (-145, -5), (-145, -15)):
        lat, lng, _h = frame.to_geodetic(np.array([float(x), float(y), 0.0]))
        ring.append([float(lng), float(lat)])
    doc = json.loads(geojson.read_text())
    doc["features"].append({"type": "Feature", "properties": {"building": "yes", "height": 60.0},
                            "geometry": {"type": "Polygon", "coordinates": [ring]}})
    geojson.write_text(json.dumps(doc))


def test_a_geojson_base_is_part_of_its_key_and_read_beside_the_base(tmp_path):
    """Found in a hostile review (two false SAFEs): a base's key hashed only its YAML, which
    names the GeoJSON file but not what is in it, so a resumed batch (and a Dask worker's base
    cache) kept rows made before a building was added on the path; and a plan with its own
    "vehicle" re-parsed the base with the plans file as its label, so it read a GeoJSON of the
    same name beside the plans file. The base's buildings are now inlined as obstacles when the
    base is read: the key covers them and every plan flies against the base's own city."""
    import shutil

    base = _geo_copy(tmp_path)
    plans_dir = tmp_path / "plans"
    (plans_dir / "data").mkdir(parents=True)
    shutil.copy(base.parent / "data" / "downtown.geojson", plans_dir / "data" / "downtown.geojson")  # stale copy
    plans = [{"id": "g1", "waypoints": [[-180.0, -10.0], [-100.0, -10.0]], "speed": 8.0},
             {"id": "g2", "waypoints": [[-180.0, -10.0], [-100.0, -10.0]], "speed": 8.0, "vehicle": {"radius": 0.3}}]
    src = _jsonl(plans_dir, plans)
    out = tmp_path / "out"
    before = read_inputs([src], base)
    (b0,) = before.bases.values()
    assert "buildings" not in b0.data and len(b0.data["obstacles"]) == 30  # inlined
    first = run_batch([src], BatchOptions(out_dir=out, workers=1, conflicts=False), base=base)
    assert first.counts.get("UNSAFE", 0) == 0  # the path is clear in the original city
    _add_block_on_path(base.parent / "data" / "downtown.geojson")
    (b1,) = read_inputs([src], base).bases.values()
    assert b1.key != b0.key
    rep = run_batch([src], BatchOptions(out_dir=out, workers=1, conflicts=False), base=base)
    assert rep.rescreened == 2 and rep.skipped == 0
    rows = _rows(out / "results.jsonl")
    assert rows["g1"]["verdict"] == "UNSAFE" and rows["g1"]["critical_obstacle"] == "feature28"
    assert rows["g2"]["verdict"] == "UNSAFE" and rows["g2"]["critical_obstacle"] == "feature28"  # not the stale copy


def test_default_screening_volumes_are_padded_by_the_vehicle_radius(tmp_path):
    """The task-batched screening path built volumes with the 1 m margin whatever vehicle.radius:
    two simultaneous passes 13 m apart with 5 m airframes did not conflict without --mc-runs and
    did with it. Both paths now pad by max(1 m, radius + 0.5 m) (`worker.plan_volumes`)."""
    import yaml as _yaml

    d = _yaml.safe_load(CITY.read_text())
    d["vehicle"]["radius"] = 5.0
    d["obstacles"] = []
    base = tmp_path / "base_r5.yaml"
    base.write_text(_yaml.safe_dump(d, sort_keys=False))
    plans = [{"id": "a", "waypoints": [[-150.0, -150.0], [150.0, -150.0]], "speed": 6.0},
             {"id": "b", "waypoints": [[-150.0, -137.0], [150.0, -137.0]], "speed": 6.0}]
    src = _jsonl(tmp_path, plans)
    fast = run_batch([src], BatchOptions(out_dir=tmp_path / "fast", workers=1), base=base)
    ref = run_batch([src], BatchOptions(out_dir=tmp_path / "ref", workers=1, mc_runs=2), base=base)
    assert fast.conflicts == ref.conflicts == 1
    d["vehicle"]["radius"] = 0.0
    base.write_text(_yaml.safe_dump(d, sort_keys=False))
    assert run_batch([src], BatchOptions(out_dir=tmp_path / "r0", workers=1), base=base).conflicts == 0


def test_batch_directory_hazards(tmp_path):
    """A re-screened plan that now has no intent loses its old intent file; a foreign results.jsonl
    is refused, never truncated; a results.jsonl that is a directory is an input error; a second
    batch cannot write into a directory whose lock another holds; a torn results line leaves one
    volumes row per plan."""
    import fcntl

    from sutm.pipeline.batch.inputs import BatchInputError

    base = _geo_copy(tmp_path)
    out = tmp_path / "out"
    good = [{"id": "g1", "waypoints": [[-180.0, -10.0], [-100.0, -10.0]], "speed": 8.0}]
    run_batch([_jsonl(tmp_path, good)], BatchOptions(out_dir=out, workers=1), base=base)
    assert (out / "intents" / "g1_intent.json").exists()
    bad = [{**good[0], "speed": -8.0}]
    run_batch([_jsonl(tmp_path, bad, "bad.jsonl")], BatchOptions(out_dir=out, workers=1), base=base)
    assert _rows(out / "results.jsonl")["g1"]["verdict"] == "ERROR" and not (out / "intents" / "g1_intent.json").exists()
    # torn last results line: the plan is screened again, one volumes row per plan remains
    src = _jsonl(tmp_path, _day(4, seed=2), "day.jsonl")
    out2 = tmp_path / "out2"
    run_batch([src], BatchOptions(out_dir=out2, workers=1), base=CITY)
    lines = (out2 / "results.jsonl").read_bytes().splitlines(keepends=True)
    (out2 / "results.jsonl").write_bytes(b"".join(lines[:-1]) + lines[-1][:30])
    run_batch([src], BatchOptions(out_dir=out2, workers=1), base=CITY)
    ids = [json.loads(x)["id"] for x in (out2 / "volumes.jsonl").read_text().splitlines()]
    assert len(ids) == len(set(ids))
    # a foreign file is refused and left as it was
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    text = "name,value\na,1\nb,2\n"
    (foreign / "results.jsonl").write_text(text)
    with pytest.raises(BatchInputError, match="not a batch output file"):
        run_batch([src], BatchOptions(out_dir=foreign, workers=1), base=CITY)
    assert (foreign / "results.jsonl").read_text() == text
    odd = tmp_path / "odd"
    (odd / "results.jsonl").mkdir(parents=True)
    with pytest.raises(BatchInputError, match="regular file"):
        run_batch([src], BatchOptions(out_dir=odd, workers=1), base=CITY)
    # another batch holds the directory's lock
    with open(out2 / ".sutm-batch.lock", "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(BatchInputError, match="no other sutm batch"):
            run_batch([src], BatchOptions(out_dir=out2, workers=1), base=CITY)
    assert run_batch([src], BatchOptions(out_dir=out2, workers=1), base=CITY).skipped == 4  # released


def test_bad_plan_values_become_error_rows(tmp_path):
    plans = [{"id": "neg", "waypoints": [[-180.0, 0.0], [180.0, 0.0]], "speed": -6.0},
             {"id": "inside", "waypoints": [[-30.0, 21.75], [180.0, 0.0]], "speed": 6.0},
             {"id": "zero", "waypoints": [[0.0, 0.0], [0.0, 0.0]], "speed": 6.0},
             {"id": "veh", "waypoints": [[0.0, 0.0], [60.0, 0.0]], "speed": 6.0, "vehicle": {"mass": "heavy"}}]
    inp = read_inputs([_jsonl(tmp_path, plans)], CITY)
    for p in inp.plans:
        row, vols, _ = screen_plan(p, inp.bases, ScreenOptions())
        assert row["verdict"] == "ERROR" and vols is None, row
        assert row["error"]["stage"] == "input" and "\n" not in row["error"]["message"]


# --- the batch, embedded executor ------------------------------------------------------------------

def test_batch_resume_and_torn_line(tmp_path):
    plans = _day(12, seed=3)
    src = _jsonl(tmp_path, plans)
    out = tmp_path / "out"
    rep = run_batch([src], BatchOptions(out_dir=out, workers=1, chunk=5), base=CITY)
    assert rep.done == 12 and rep.skipped == 0 and sum(rep.counts.values()) == 12
    first = _rows(out / "results.jsonl")
    # a crash mid-write leaves a torn last line: it is cut and that plan screened again
    text = (out / "results.jsonl").read_bytes()
    lines = text.splitlines(keepends=True)
    (out / "results.jsonl").write_bytes(b"".join(lines[:-1]) + lines[-1][:20])
    rep2 = run_batch([src], BatchOptions(out_dir=out, workers=1, chunk=5), base=CITY)
    assert rep2.skipped == 11 and rep2.done == 1
    assert _rows(out / "results.jsonl") == first
    rep3 = run_batch([src], BatchOptions(out_dir=out, workers=1), base=CITY)
    assert rep3.skipped == 12 and rep3.done == 0
    assert json.loads((out / "batch.json").read_text())["total"] == 12


def test_resume_never_reuses_a_row_made_from_other_inputs(tmp_path):
    """Found in a hostile review: re-running into the same DIR skipped every plan id already there,
    so a plan edited to fly through a building kept its old row (a stale SAFE or UNVERIFIED).
    Rows now carry the SHA-256 of their inputs (plan, base, start time, --mc-runs, --seed); only a
    matching row is reused, a changed plan is screened again, the files are compacted to one row
    per plan, and the conflict check ignores the stale plan's old volumes."""
    from sutm.pipeline.batch.report import summary_lines

    plans = _day(6, seed=7)
    src = _jsonl(tmp_path, plans)
    out = tmp_path / "out"
    run_batch([src], BatchOptions(out_dir=out, workers=1), base=CITY)
    first = _rows(out / "results.jsonl")
    assert all(len(r["input_sha256"]) == 64 for r in first.values())
    # the same inputs: everything reused
    again = run_batch([src], BatchOptions(out_dir=out, workers=1), base=CITY)
    assert again.skipped == 6 and again.done == 0 and again.rescreened == 0
    # plan 0 now flies straight through building b23 (the city's pushed-in block)
    edited = [dict(p) for p in plans]
    edited[0] = {k: v for k, v in edited[0].items() if k not in ("waypoints", "altitude", "speed", "times")}
    edited[0].update(waypoints=[[-150.0, 0.0], [150.0, 0.0]], altitude=40.0, speed=6.0)
    src2 = _jsonl(tmp_path, edited, "edited.jsonl")
    rep = run_batch([src2], BatchOptions(out_dir=out, workers=1), base=CITY)
    assert rep.done == 1 and rep.skipped == 5 and rep.rescreened == 1
    rows = _rows(out / "results.jsonl")
    pid = plans[0]["id"]
    assert rows[pid]["verdict"] == "UNSAFE" and rows[pid]["input_sha256"] != first[pid]["input_sha256"]
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 6 and len({json.loads(x)["id"] for x in lines}) == 6  # compacted: one row per plan
    vol_ids = [json.loads(x)["id"] for x in (out / "volumes.jsonl").read_text().splitlines()]
    assert len(vol_ids) == len(set(vol_ids))
    assert any("screened again" in line for line in summary_lines(rep))
    # rows made by other code (an upgrade, a local fix) are screened again too
    import sutm.pipeline.batch as batch_mod

    real = batch_mod.code_digest
    try:
        batch_mod.code_digest = lambda: "another sutm"
        other = run_batch([src2], BatchOptions(out_dir=tmp_path / "other", workers=1), base=CITY)
        assert other.done == 6
        again_other = run_batch([src2], BatchOptions(out_dir=tmp_path / "other", workers=1), base=CITY)
        assert again_other.skipped == 6
    finally:
        batch_mod.code_digest = real
    assert run_batch([src2], BatchOptions(out_dir=tmp_path / "other", workers=1), base=CITY).rescreened == 6
    # another --mc-runs is another input: every plan is screened again
    rep2 = run_batch([src2], BatchOptions(out_dir=out, workers=1, mc_runs=64, conflicts=False), base=CITY)
    assert rep2.done == 6 and rep2.rescreened == 6
    # and the check with conflicts afterwards ignores the volumes of the screening-only rows
    rep3 = run_batch([src2], BatchOptions(out_dir=out, workers=1, mc_runs=64), base=CITY)
    assert rep3.done == 0 and rep3.conflicts_missing == sum(
        1 for r in _rows(out / "results.jsonl").values() if r["verdict"] != "ERROR")


def test_no_conflicts_builds_no_volumes_and_a_later_check_names_the_plans_left_out(tmp_path):
    """--no-conflicts skips the volumes (only the conflict check reads them): the rows are the same
    as with them, volumes.jsonl holds nothing; a later run with the check into the same DIR skips
    every plan, checks none of them and says how many it left out (never a silent "0 conflicts")."""
    from sutm.pipeline.batch.report import summary_lines

    plans = _day(8, seed=5)
    src = _jsonl(tmp_path, plans)
    with_vol = run_batch([src], BatchOptions(out_dir=tmp_path / "a", workers=1), base=CITY)
    out = tmp_path / "b"
    rep = run_batch([src], BatchOptions(out_dir=out, workers=1, conflicts=False), base=CITY)
    assert rep.done == 8 and rep.conflicts_file == ""
    assert _rows(out / "results.jsonl") == _rows(tmp_path / "a" / "results.jsonl")  # timings aside
    assert (tmp_path / "a" / "volumes.jsonl").read_text().strip() and not (out / "volumes.jsonl").read_text().strip()
    screened = sum(1 for r in _rows(out / "results.jsonl").values() if r["verdict"] != "ERROR")
    assert with_vol.conflicts_missing == 0 and screened >= 1
    rep2 = run_batch([src], BatchOptions(out_dir=out, workers=1), base=CITY)
    assert rep2.skipped == 8 and rep2.conflicts == 0 and rep2.conflicts_missing == screened
    assert any(f"{screened} plans screened with --no-conflicts" in line for line in summary_lines(rep2))


def test_batch_cli_summary_and_exit_codes(tmp_path):
    src = _jsonl(tmp_path, _day(6, seed=5))
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "sutm.pipeline.cli", "batch", str(src), "--base", str(CITY),
                        "--out", str(out), "--workers", "1"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "verdicts:" in r.stdout and "results:" in r.stdout and "fleet conflicts" in r.stdout
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"id": 1}\n')
    r = subprocess.run([sys.executable, "-m", "sutm.pipeline.cli", "batch", str(bad), "--base", str(CITY),
                        "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "line 1: id" in r.stderr


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


@pytest.mark.slow
def test_local_worker_killed_mid_batch_gives_identical_results(tmp_path):
    src = _jsonl(tmp_path, _day(60, seed=11))
    ref = run_batch([src], BatchOptions(out_dir=tmp_path / "ref", workers=2, chunk=10, conflicts=False), base=CITY)
    assert ref.restarts == 0
    killed = []

    def killer():
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            lines = (tmp_path / "k" / "results.jsonl")
            if lines.exists() and lines.read_text().count("\n") >= 10:
                kids = [k for k in _children(os.getpid()) if "spawn" in Path(f"/proc/{k}/cmdline").read_text()]
                if kids:
                    os.kill(kids[0], signal.SIGKILL)
                    killed.append(kids[0])
            time.sleep(0.05)

    th = threading.Thread(target=killer)
    th.start()
    rep = run_batch([src], BatchOptions(out_dir=tmp_path / "k", workers=2, chunk=10, conflicts=False), base=CITY)
    th.join()
    assert killed and rep.restarts >= 1
    assert _rows(tmp_path / "k" / "results.jsonl") == _rows(tmp_path / "ref" / "results.jsonl")


def test_local_executor_survives_a_worker_killed_at_any_moment():
    """A worker killed mid-stream loses no task and yields every result exactly once: once with the
    pool noticed broken before the generator resumes (the next submit is the first to see it; that
    submit used to raise BrokenProcessPool out of the batch) and once racing the next wait."""
    from sutm.pipeline.batch.executors import LocalExecutor
    from tests._executor_tasks import FakeTask, lost_fake, run_fake, split_fake

    tasks = [FakeTask((2 * i, 2 * i + 1), 0.01) for i in range(120)]
    want = sorted(run_fake(FakeTask(t.plans, 0.0)) for t in tasks)
    for kill_after, settle in ((10, 0.5), (40, 0.0)):
        ex = LocalExecutor(2)
        got, killed = [], []
        for res in ex.run_tasks(run_fake, tasks, split_fake, lost_fake):
            got.append(res)
            if len(got) == kill_after:
                kids = [k for k in _children(os.getpid()) if "spawn" in Path(f"/proc/{k}/cmdline").read_text()]
                os.kill(max(kids), signal.SIGKILL)
                killed.append(max(kids))
                time.sleep(settle)
        assert killed and ex.restarts >= 1
        assert sorted(got) == want


@pytest.mark.slow
def test_dask_cluster_matches_embedded_and_survives_a_killed_worker(tmp_path):
    distributed = pytest.importorskip("distributed")
    src = _jsonl(tmp_path, _day(200, seed=21))
    run_batch([src], BatchOptions(out_dir=tmp_path / "local", workers=2, conflicts=True), base=CITY)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, protocol="tcp") as cluster:
        rep = run_batch([src], BatchOptions(out_dir=tmp_path / "dask", scheduler=cluster.scheduler_address,
                                            chunk=20), base=CITY)
        assert rep.done == 200 and "Dask" in rep.executor
        assert _rows(tmp_path / "dask" / "results.jsonl") == _rows(tmp_path / "local" / "results.jsonl")
        assert (tmp_path / "dask" / "conflicts.jsonl").read_text() == (tmp_path / "local" / "conflicts.jsonl").read_text()
        # kill one worker process mid-batch: the scheduler reschedules its tasks; results identical
        client = distributed.Client(cluster.scheduler_address, set_as_default=False)
        pids = client.run(os.getpid)
        done = []

        def killer():
            deadline = time.time() + 120
            f = tmp_path / "dask2" / "results.jsonl"
            while time.time() < deadline:
                if f.exists() and f.read_text().count("\n") >= 40:
                    for victim in sorted(pids.values()):  # one that is still alive (a worker the nanny
                        try:                             # restarted has a new pid)
                            os.kill(victim, signal.SIGKILL)
                        except ProcessLookupError:
                            continue
                        done.append(victim)
                        return
                    return
                time.sleep(0.05)

        th = threading.Thread(target=killer)
        th.start()
        rep2 = run_batch([src], BatchOptions(out_dir=tmp_path / "dask2", scheduler=cluster.scheduler_address,
                                             chunk=20), base=CITY)
        th.join()
        client.close()
        assert done, "the worker was not killed mid-batch"
        assert rep2.done == 200
        assert _rows(tmp_path / "dask2" / "results.jsonl") == _rows(tmp_path / "local" / "results.jsonl")


# --- volumes and conflicts -------------------------------------------------------------------------

def test_tube_volumes_contain_every_ellipse_of_their_segment():
    import shapely

    rng = np.random.default_rng(0)
    c = np.sqrt(16.2662)
    th = np.linspace(0, 2 * np.pi, 200)
    for _ in range(20):
        n = int(rng.integers(2, 120))
        t = np.cumsum(rng.uniform(0.05, 0.5, n))
        centre = np.column_stack([np.cumsum(rng.normal(1, 2, n)), np.cumsum(rng.normal(0, 2, n)),
                                  40 + rng.normal(0, 1, n)])
        L = rng.normal(0, 2, (n, 3, 3))
        cov = L @ np.swapaxes(L, 1, 2) + 1e-6 * np.eye(3)
        v = tube_volumes(t, centre, cov, c)
        assert v.index[0, 0] == 0 and v.index[-1, 1] == n - 1 and np.all(v.index[1:, 0] == v.index[:-1, 1])
        for k, (a, b) in enumerate(v.index):
            poly = shapely.Polygon(v.polygons[k])
            assert v.t0[k] <= t[a] and v.t1[k] >= t[b]
            for i in range(a, b + 1):
                w, V = np.linalg.eigh(cov[i, :2, :2])
                pts = centre[i, :2] + (np.stack([np.cos(th), np.sin(th)], 1) * (c * np.sqrt(w))) @ V.T
                assert np.all(shapely.contains_xy(poly.buffer(1e-9), pts[:, 0], pts[:, 1]))
                sz = c * np.sqrt(cov[i, 2, 2])
                assert v.z_lo[k] <= centre[i, 2] - sz and v.z_hi[k] >= centre[i, 2] + sz


def _vol(t0, t1, x0, y0, size=10.0, z=(30, 50)):
    sq = np.array([[x0, y0], [x0 + size, y0], [x0 + size, y0 + size], [x0, y0 + size]], float)
    return {"t0": [t0], "t1": [t1], "z_lo": [z[0]], "z_hi": [z[1]], "polygons": [sq]}


def test_conflicts_space_time_cases():
    a = _vol(0, 60, 0, 0)
    crossing = _vol(10, 70, 5, 5)
    tab = volume_table([("a", 0.0, a), ("b", 0.0, crossing)])
    (c,) = find_conflicts(tab)
    assert (c.a, c.b) == ("a", "b") and c.t_start == 10 and c.t_end == 60 and c.overlap_area_m2 == pytest.approx(25)
    assert find_conflicts(volume_table([("a", 0.0, a), ("b", 3600.0, crossing)])) == []  # an hour later
    assert find_conflicts(volume_table([("a", 0.0, a), ("b", 0.0, _vol(0, 60, 0, 0, z=(60, 80)))])) == []
    assert find_conflicts(volume_table([("a", 0.0, a), ("b", 0.0, _vol(0, 60, 10.02, 0))])) == []  # 2 cm apart
    assert len(find_conflicts(volume_table([("a", 0.0, a), ("b", 0.0, _vol(0, 60, 9.995, 0))]))) == 1


def test_conflicts_match_brute_force():
    rng = np.random.default_rng(4)
    items = []
    for k in range(80):
        t0 = rng.uniform(0, 500)
        items.append((f"p{k}", 0.0, _vol(t0, t0 + rng.uniform(5, 60), rng.uniform(0, 200), rng.uniform(0, 200),
                                          rng.uniform(5, 30), (rng.uniform(0, 40), rng.uniform(45, 90)))))
    got = {(c.a, c.b) for c in find_conflicts(volume_table(items), max_pairs=50)}
    import shapely

    want = set()
    for i in range(len(items)):
        for j in range(i + 1, len(items)):
            a, b = items[i][2], items[j][2]
            if a["t0"][0] <= b["t1"][0] and b["t0"][0] <= a["t1"][0] and a["z_lo"][0] <= b["z_hi"][0] \
                    and b["z_lo"][0] <= a["z_hi"][0] \
                    and shapely.Polygon(a["polygons"][0]).intersects(shapely.Polygon(b["polygons"][0])):
                want.add((items[i][0], items[j][0]))
    assert got == want and len(want) > 5


def test_tube_volumes_overlap_and_contain_the_tube():
    t = np.arange(0, 30.01, 0.1)
    center = np.stack([2.0 * t, np.zeros_like(t), np.full_like(t, 40.0)], axis=1)
    cov = np.tile(np.diag([0.5, 0.3, 0.2]), (len(t), 1, 1)) * (1 + t[:, None, None] / 10)
    v = tube_volumes(t, center, cov, np.sqrt(16.2662))
    assert len(v) == 3 and v.t0[0] < 0 and v.t1[-1] > 30.0  # 10 s (20 m) per segment; times padded
    assert np.all(v.t1[:-1] > v.t0[1:])  # consecutive windows overlap
    import shapely

    polys = [shapely.Polygon(p) for p in v.polygons]
    assert all(polys[i].intersects(polys[i + 1]) for i in range(len(polys) - 1))
    assert np.all(v.z_lo <= 40 - np.sqrt(16.2662 * 0.2)) and np.all(v.z_hi >= 40 + np.sqrt(16.2662 * 0.2))


# --- the fast path (pipeline/batch/fast.py) against the reference path ------------------------------

def _fast_vs_reference_plans():
    plans = _day(24, seed=11)
    plans.append({"id": "declared", "waypoints": [[-180.0, 0.0], [180.0, 0.0]], "speed": 6.0})  # UNSAFE (b23)
    plans.append({"id": "high", "waypoints": [[-180.0, 60.0], [180.0, 60.0]], "speed": 7.0, "altitude": 150.0})
    plans.append({"id": "bad", "waypoints": [[-180.0, 0.0], [180.0, 0.0]], "speed": -6.0})  # ERROR (input)
    return plans


def _strip(row):
    r = dict(row)
    r.pop("seconds", None)
    risk = dict(r.pop("lc_risk", None) or {})
    return r, risk


@pytest.mark.parametrize("step", ["exact", "screening"])
def test_fast_path_equals_reference_path(tmp_path, step):
    """The task-batched path gives the reference path's rows: with the exact nominal step every
    field (volumes too) is identical and the LC risk figure equal to round-off plus the reported
    far-pair bound; with the screening step the verdicts, violations and critical buildings are the
    same and the clearances within 1e-4 m. The sample holds UNSAFE, UNVERIFIED and ERROR plans and one
    above every roof (no building near: the adaptive scan must still find the critical one)."""
    from sutm.pipeline.batch.fast import screen_plans

    inp = read_inputs([_jsonl(tmp_path, _fast_vs_reference_plans())], CITY)
    opts = ScreenOptions(nominal_step=step)
    ref = [screen_plan(p, inp.bases, opts) for p in inp.plans]
    got = screen_plans(list(inp.plans), inp.bases, opts)
    verdicts = {}
    for (ra, va, _), (rb, vb, _) in zip(ref, got):
        a, risk_a = _strip(ra)
        b, risk_b = _strip(rb)
        verdicts[a["verdict"]] = verdicts.get(a["verdict"], 0) + 1
        if a["verdict"] == "ERROR":
            assert a == b and va is None and vb is None
            continue
        assert risk_b["far_bound"] <= 1e-15 and risk_a["far_bound"] == 0.0
        assert risk_b["entry_bound_any"] == pytest.approx(risk_a["entry_bound_any"], rel=1e-9 if step == "exact" else 1e-2,
                                                          abs=1e-14)
        if risk_a["entry_bound_max"] > 1e-12:
            assert risk_b["entry_bound_max_obstacle"] == risk_a["entry_bound_max_obstacle"]
        if step == "exact":
            assert a == b, a["id"]
            for x, y in zip(va.as_row()[:4], vb.as_row()[:4]):
                assert np.array_equal(x, y)
            assert all(np.array_equal(p, q) for p, q in zip(va.polygons, vb.polygons))
        else:
            for k in ("verdict", "critical_obstacle", "verdict_reasons"):
                if k != "verdict_reasons" or a["verdict"] != "UNSAFE":  # UNSAFE reasons quote the metres
                    assert a[k] == b[k], (a["id"], k)
            assert [v["obstacle"] for v in a["violations"]] == [v["obstacle"] for v in b["violations"]]
            assert abs(a["min_clearance_m"] - b["min_clearance_m"]) <= 1e-4
    assert verdicts.get("UNSAFE", 0) >= 1 and verdicts.get("UNVERIFIED", 0) >= 10 and verdicts.get("ERROR") == 1
    declared = next(r for r, _, _ in got if r["id"] == "declared")
    assert declared["verdict"] == "UNSAFE" and declared["critical_obstacle"] == "b23"


def test_clearance_lower_bounds_never_exceed_the_scan():
    """The bound that decides which buildings the fast scan skips is below the certified clearance
    of the full scan for every building, on random tubes through the city (independent: the scan)."""
    from sutm.pipeline.batch import worker as W
    from sutm.pipeline.batch.fast import clearance_bounds, scan_near
    from sutm.stages.scan import REG_REL
    from sutm.stages.tube import compute_tube

    plans = [{"id": "x", "waypoints": [[-180.0, 0.0], [180.0, 0.0]], "speed": 6.0}]
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        inp = read_inputs([_jsonl(Path(d), plans)], CITY)
        ctx = W._context(inp.plans[0], inp.bases)
    ev = ctx.evaluator
    rng = np.random.default_rng(3)
    for trial in range(12):
        n = 60
        t = np.arange(n) * 0.5
        a, b = rng.uniform(-200, 200, 3), rng.uniform(-200, 200, 3)
        a[2], b[2] = rng.uniform(5, 130, 2)
        centre = a + (b - a) * np.linspace(0, 1, n)[:, None]
        G = rng.normal(0, rng.uniform(0.2, 2.0), (n, 3, 3))
        tube = compute_tube(t, centre, G @ np.swapaxes(G, 1, 2), 0.999)
        full = ev.scan(tube, ctx.obstacles)
        tr = np.trace(tube.cov, axis1=1, axis2=2)
        r = np.sqrt(np.max(tube.semi_axes, axis=1) ** 2 + tube.c2 * REG_REL * np.maximum(tr, 1.0))
        A, b = np.concatenate([a for a, _ in ctx.halfspaces]), np.concatenate([bb for _, bb in ctx.halfspaces])
        first = np.cumsum([0] + [len(bb) for _, bb in ctx.halfspaces[:-1]])
        face_sep = np.maximum.reduceat(A @ tube.center.T - b[:, None], first, axis=0)  # (O, M), numpy
        lb = np.min(face_sep - r[None, :], axis=1)  # the bounding-ball bound
        fin = np.isfinite(full.clearance)
        assert np.all(lb[fin] <= full.clearance[fin] + 1e-9)
        # the support-function bound the fast path uses: below the clearance, above the ball bound
        sep, lb2 = clearance_bounds(tube, ctx)
        assert np.all(lb2[fin] <= full.clearance[fin] + 1e-9) and np.all(lb2 >= lb - 1e-9)
        assert np.allclose(sep.T, face_sep, rtol=0, atol=1e-9)
        sub, chosen = scan_near(ev, tube, ctx)
        names = [ctx.obstacles.names[i] for i in chosen]
        k_full = int(np.nanargmin(np.where(fin, full.clearance, np.inf)))
        k_sub = int(np.nanargmin(np.where(np.isfinite(sub.clearance), sub.clearance, np.inf)))
        assert names[k_sub] == full.names[k_full] and sub.clearance[k_sub] == full.clearance[k_full]
        assert sub.safe == full.safe
        viol = {full.names[i] for i in np.flatnonzero(full.violation.any(axis=0))}
        assert viol == {names[i] for i in np.flatnonzero(sub.violation.any(axis=0))}


def test_tube_volumes_equal_the_reference_construction():
    """The vectorized construction (hull candidates pruned, one shapely pass) gives the reference's
    volumes bit for bit, a single instant and a zero initial covariance included."""
    from sutm.stages.volumes import tube_volumes_reference

    rng = np.random.default_rng(8)
    c = np.sqrt(16.2662)
    for trial in range(25):
        n = [1, 2, 3, 50, 300][trial % 5]
        t = np.cumsum(rng.uniform(0.05, 0.3, n))
        centre = np.column_stack([np.cumsum(rng.normal(1, 1, n)), np.cumsum(rng.normal(0, 1, n)),
                                  40 + rng.normal(0, 0.2, n)])
        L = rng.normal(0, rng.uniform(0.05, 2), (n, 3, 3))
        cov = L @ np.swapaxes(L, 1, 2)
        if trial % 2:
            cov[0] = 0.0
        va, vb = tube_volumes_reference(t, centre, cov, c), tube_volumes(t, centre, cov, c)
        for x, y in zip(va.as_row()[:4], vb.as_row()[:4]):
            assert np.array_equal(x, y)
        assert np.array_equal(va.index, vb.index) and len(va.polygons) == len(vb.polygons)
        assert all(np.array_equal(p, q) for p, q in zip(va.polygons, vb.polygons))


def test_volume_instants_kernel_equals_the_numpy_form():
    """The compiled per-instant k-gons, half-heights and time pads equal the numpy broadcasting form
    they replaced: the k-gon vertices bit for bit, the pads to round-off (einsum's order), on random
    tubes with a standing start (zero speed), a zero covariance and far-away coordinates."""
    import math

    from sutm.stages.volumes import VolumeConfig, _instants

    rng = np.random.default_rng(12)
    cfg = VolumeConfig()
    for trial in range(30):
        n = int(rng.integers(1, 200))
        t = np.cumsum(rng.uniform(0.05, 0.3, n))
        centre = np.column_stack([np.cumsum(rng.normal(1, 1, n)), np.cumsum(rng.normal(0, 1, n)),
                                  40 + rng.normal(0, 0.2, n)]) + rng.normal(0, 1e4) * (trial % 3 == 0)
        if n > 2 and trial % 2:
            centre[1] = centre[0]  # zero speed at the start
        L = rng.normal(0, rng.uniform(0.05, 2), (n, 3, 3))
        cov = L @ np.swapaxes(L, 1, 2)
        if trial % 4 == 1:
            cov[0] = 0.0
        c = float(rng.uniform(1, 5))
        _, _, _, _, _, pts, vhalf, pad = _instants(t, centre, cov, c, cfg, None, None, None)
        S = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        Lxy = np.linalg.cholesky(S[:, :2, :2] + np.eye(2) * 1e-12 * max(1.0, float(np.abs(S).max())))
        k = cfg.sides
        ang = 2 * np.pi * (np.arange(k) + 0.5) / k
        unit = np.column_stack([np.cos(ang), np.sin(ang)]) / math.cos(math.pi / k)
        want = centre[:, None, :2] + c * (Lxy[:, None, :, 0] * unit[None, :, None, 0]
                                          + Lxy[:, None, :, 1] * unit[None, :, None, 1])
        assert np.array_equal(pts, want)
        assert np.array_equal(vhalf, c * np.sqrt(np.maximum(S[:, 2, 2], 0.0)))
        vel = np.gradient(centre, t, axis=0) if n > 1 else np.zeros_like(centre)
        speed = np.linalg.norm(vel[:, :2], axis=1)
        along = np.where(speed[:, None] > 1e-9, vel[:, :2] / np.maximum(speed, 1e-9)[:, None], 0.0)
        sig = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", along, S[:, :2, :2], along), 0.0))
        assert np.allclose(pad, np.minimum(c * sig / np.maximum(speed, cfg.v_min), cfg.max_time_pad_s),
                           rtol=1e-12, atol=1e-300)


def test_hull_candidates_vectorized_equal_the_per_group_loop():
    """The hull-candidate pruning vectorized over groups keeps exactly the points the per-group
    loop keeps: groups of 0-8 points, ties in the extreme directions (rounded coordinates), all
    points equal (no live edge), coordinates up to 1e4 m away."""
    from sutm.stages.volumes import _hull_candidates, _hull_candidates_loop

    rng = np.random.default_rng(3)
    for trial in range(300):
        G = int(rng.integers(1, 40))
        sizes = rng.integers(0, 60, G) * rng.integers(0, 2, G) + rng.integers(1, 5, G) * 16 * rng.integers(0, 2, G)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        flat = rng.normal(0, 1, (int(sizes.sum()), 2)) * rng.uniform(1e-3, 1e4) + rng.normal(0, 1e4)
        if trial % 7 == 0:
            flat = np.round(flat, 0)
        if trial % 11 == 0 and len(flat):
            flat[:] = flat[0]
        assert np.array_equal(_hull_candidates(flat, starts, sizes), _hull_candidates_loop(flat, starts, sizes))


def test_hull_superset_keeps_every_hull_vertex():
    """The monotone-chain pass after the octagon test keeps every convex hull vertex of each group
    (GEOS's hull of all points, independent), on random groups, rounded coordinates (ties in x and
    collinear runs), all points equal, points on a line, and far-away coordinates; and it drops
    points strictly inside (it is no weaker than the octagon test alone)."""
    import shapely

    from sutm.stages.volumes import _hull_candidates, _hull_superset

    rng = np.random.default_rng(5)
    for trial in range(300):
        G = int(rng.integers(1, 12))
        sizes = rng.integers(1, 80, G)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        flat = rng.normal(0, 1, (int(sizes.sum()), 2)) * rng.uniform(1e-3, 1e3) + rng.normal(0, 1e4)
        if trial % 5 == 0:
            flat = np.round(flat, 0)
        if trial % 13 == 0:
            flat[:] = flat[0]
        if trial % 17 == 0:  # collinear
            flat[:, 1] = 3.0 * flat[:, 0] - 7.0
        keep = _hull_superset(flat, starts, sizes)
        assert np.all(keep <= _hull_candidates(flat, starts, sizes))
        for s0, n in zip(starts, sizes):
            q = flat[s0:s0 + n]
            hull = shapely.convex_hull(shapely.multipoints(q))
            verts = {tuple(v) for v in shapely.get_coordinates(hull)}
            kept = {tuple(v) for v in q[keep[s0:s0 + n]]}
            assert verts <= kept, (trial, verts - kept)
            # and the hull of what is kept is the hull of the group
            assert shapely.equals_exact(shapely.convex_hull(shapely.multipoints(q[keep[s0:s0 + n]])), hull, 0.0)


def test_a_plan_id_with_a_final_newline_is_rejected(tmp_path):
    """Found by the fuzz suite: the id check used re.match with '$', which also matches before a
    final newline, so "p1\\n" was an id (it broke the summary table and would have named an intent
    file with a newline). The whole id must match now."""
    from sutm.pipeline.batch.inputs import BatchInputError

    src = _jsonl(tmp_path, [{"id": "p1\n", "waypoints": [[-180.0, 0.0], [180.0, 0.0]], "speed": 6.0}])
    with pytest.raises(BatchInputError, match="id"):
        read_inputs([src], CITY)
    assert not (tmp_path / "out").exists()
