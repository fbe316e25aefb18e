"""Scenario validation: bad input gives one line naming the file and field, exit code 2."""

from __future__ import annotations

import copy
import subprocess
import sys

import pytest
import yaml
from typer.testing import CliRunner

from sutm.pipeline.cli import app
from sutm.pipeline.scenario import ScenarioError, load_scenario, parse_scenario
from tests.conftest import SCENARIOS

runner = CliRunner()


def base():
    return yaml.safe_load((SCENARIOS / "paper_quadrotor.yaml").read_text())


def fw_base():
    return yaml.safe_load((SCENARIOS / "paper_fixedwing.yaml").read_text())


def mutate(data, path, value):
    d = copy.deepcopy(data)
    node = d
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    last = keys[-1]
    if value is KeyError:
        del node[last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return d


CASES = [
    ("negative mass", "vehicle.mass", -1.5, "vehicle.mass", "greater than 0"),
    ("zero area", "vehicle.reference_area", 0.0, "vehicle.reference_area", "greater than 0"),
    ("string mass", "vehicle.mass", "heavy", "vehicle.mass", "number"),
    ("numeric string", "vehicle.mass", "1.5", "vehicle.mass", "number"),
    ("missing mass", "vehicle.mass", KeyError, "vehicle.mass", "missing"),
    ("unknown field", "vehicle.colour", "red", "vehicle.colour", "unknown field"),
    ("unknown top-level", "wheels", 4, "wheels", "unknown field"),
    ("negative sigma", "wind.gusts.sigma", [1.0, -1.0, 1.0], "wind.gusts.sigma", ">= 0"),
    ("zero length", "wind.gusts.length", [100.0, 0.0, 20.0], "wind.gusts.length", "> 0"),
    ("beta one", "beta", 1.0, "beta", "less than 1"),
    ("beta zero", "beta", 0.0, "beta", "greater than 0"),
    ("one waypoint", "plan.waypoints", [[0.0, 0.0, 0.0]], "plan.waypoints", "at least two"),
    ("nan", "vehicle.mass", float("nan"), "vehicle.mass", "finite"),
    ("inf", "plan.blend_time", float("inf"), "plan.blend_time", "finite"),
    ("times count", "plan.times", [0.0, 1.0], "plan.times", "one time per waypoint"),
    ("times order", "plan.times", [0.0, 5.0, 3.0, 9.0], "plan.times", "increasing"),
    ("lc_dt", "time.lc_dt", 0.015, "time.lc_dt", "even multiple"),
    ("unknown std state", "initial.std", {"q": 1.0}, "initial.std.q", "unknown state"),
    ("bad vehicle type", "vehicle.type", "blimp", "vehicle", "quadrotor"),
    ("bool for number", "vehicle.mass", True, "vehicle.mass", "number"),
    ("below the ground", "plan.waypoints.2", [110.0, 0.0, -0.5], "plan.waypoints[2]", "above the ground"),
    ("budget above the cap", "risk", {"max_collision_probability": 0.5}, "risk.max_collision_probability",
     "less than or equal to 0.1"),
    ("default budget above the cap", "beta", 0.8, "risk.max_collision_probability", "1 - beta = 0.2"),
]


@pytest.mark.parametrize("label,path,value,field,needle", CASES, ids=[c[0] for c in CASES])
def test_bad_field_is_named(label, path, value, field, needle):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(mutate(base(), path, value), "x.yaml")
    msg = str(exc.value)
    assert msg.startswith("x.yaml: ")
    assert exc.value.field == field, msg
    assert needle.lower() in msg.lower(), msg
    assert "\n" not in msg


def test_obstacle_problems_are_named():
    d = base()
    d["obstacles"] = [{"name": "a", "box": {"center": [0, 0], "size": [10, 10]}, "base": 10, "top": 5}]
    with pytest.raises(ScenarioError, match=r"obstacles\[0\]\.top"):
        parse_scenario(d, "x.yaml")
    d["obstacles"] = [{"name": "a", "polygon": [[0, 0], [10, 0], [2, 2], [0, 10]], "top": 5}]
    with pytest.raises(ScenarioError, match=r"obstacles\[0\]\.polygon.*convex"):
        parse_scenario(d, "x.yaml")
    d["obstacles"] = [{"name": "a", "polygon": [[0, 0], [10, 0], [0, 10]], "box": {"center": [0, 0], "size": [1, 1]},
                       "top": 5}]
    with pytest.raises(ScenarioError, match=r"obstacles\[0\].*exactly one"):
        parse_scenario(d, "x.yaml")


def test_fixed_wing_plan_needing_zero_airspeed_is_rejected():
    d = fw_base()
    d["plan"]["waypoints"][1] = list(d["plan"]["waypoints"][0])
    with pytest.raises(ScenarioError, match=r"plan\.waypoints\[1\]"):
        parse_scenario(d, "x.yaml")
    d = fw_base()
    d["plan"]["start_at_rest"] = True
    with pytest.raises(ScenarioError, match=r"V_des = 0"):
        parse_scenario(d, "x.yaml")


def test_bundled_scenarios_validate():
    for path in sorted(SCENARIOS.glob("*.yaml")):
        load_scenario(path)


def test_cli_validate_exit_codes(tmp_path):
    good = runner.invoke(app, ["validate", str(SCENARIOS / "paper_quadrotor.yaml")])
    assert good.exit_code == 0 and "OK" in good.output
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(mutate(base(), "vehicle.mass", -2.0)))
    res = runner.invoke(app, ["validate", str(bad)])
    assert res.exit_code == 2
    assert "vehicle.mass" in res.output and str(bad) in res.output
    malformed = tmp_path / "malformed.yaml"
    malformed.write_text("name: x\nvehicle: [unclosed\n")
    res = runner.invoke(app, ["validate", str(malformed)])
    assert res.exit_code == 2 and "malformed YAML at line" in res.output
    res = runner.invoke(app, ["validate", str(tmp_path / "missing.yaml")])
    assert res.exit_code == 2 and "file not found" in res.output


def test_bad_input_in_a_real_process_prints_one_line_and_no_traceback(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(mutate(base(), "wind.gusts.length", [1.0, -3.0, 2.0])))
    out_dir = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "sutm.pipeline.cli", "run", str(bad), "--out", str(out_dir)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "wind.gusts.length" in lines[0] and "Traceback" not in proc.stderr
    assert not out_dir.exists() or not any(out_dir.iterdir())


def test_vehicle_registry_matches_the_models_and_builds_the_union():
    from sutm.pipeline.scenario import VEHICLES
    from sutm.stages.models import MODELS

    assert set(VEHICLES) == set(MODELS)
    for name, v in VEHICLES.items():
        assert v.model.model_fields["type"].annotation.__args__ == (name,)
    d = base()
    d["vehicle"]["type"] = "blimp"
    with pytest.raises(ScenarioError) as e:
        parse_scenario(d, "x.yaml")
    assert e.value.field == "vehicle" and all(repr(n) in e.value.message for n in VEHICLES), e.value
    del d["vehicle"]["type"]
    with pytest.raises(ScenarioError) as e:
        parse_scenario(d, "x.yaml")
    assert e.value.field == "vehicle.type" and "'quadrotor' or 'fixed_wing'" in e.value.message, e.value


def test_summary_stores_numbers_not_rows():
    from sutm.pipeline.run import RunOutputs
    from sutm.pipeline.scenario import prepare
    from sutm.pipeline.summary import summarize

    s, text = load_scenario(SCENARIOS / "paper_quadrotor.yaml")
    out = RunOutputs(extra={"verdict": "SAFE"})
    summary = summarize(prepare(s, text, "q.yaml"), out, "q.mcap")
    assert "report_lines" not in summary and summary["verdict"] == "SAFE"
    assert summary["duration_s"] > 0 and summary["scenario"] == "paper_quadrotor"


def test_a_level_plan_below_the_ground_is_rejected():
    """z is up and the ground is z = 0: plan.altitude -10 flew under the city's buildings (through
    the ground, which no obstacle represents) and was scanned clear."""
    d = yaml.safe_load((SCENARIOS / "city.yaml").read_text())
    d["plan"]["altitude"] = -10.0
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d, "x.yaml")
    assert exc.value.field == "plan.altitude" and "above the ground" in str(exc.value)
    d["plan"]["altitude"] = 0.0  # on the ground is allowed (the city's roofs are all above it)
    parse_scenario(d, "x.yaml")


def test_start_time_messages_show_the_value_once_and_an_unquoted_timestamp_is_read():
    import datetime as dt

    for bad, needle in (("2026-13-01T14:00:00Z", "RFC 3339"), ("2026-06-01T14:00:00+02:00", "ending in Z"),
                        (dt.date(2026, 6, 1), "date and time"),
                        (dt.datetime(2026, 6, 1, 14, tzinfo=dt.timezone(dt.timedelta(hours=2))), "ending in Z")):
        with pytest.raises(ScenarioError) as exc:
            parse_scenario(mutate(base(), "plan.start_time", bad), "x.yaml")
        msg = str(exc.value)
        assert exc.value.field == "plan.start_time" and needle in msg and msg.count("(got ") == 1, msg
    # YAML reads an unquoted 2026-06-01T14:00:00Z as a datetime: taken as the text it was written as
    d = base()
    d["plan"]["start_time"] = yaml.safe_load("t: 2026-06-01T14:00:00.250Z")["t"]
    s = parse_scenario(d, "x.yaml")
    assert s.plan.start_time == "2026-06-01T14:00:00.250000Z"


@pytest.mark.parametrize("text, value", [("6_0", 60), ("1:30", 90), ("010", 8), ("0b11", 3), ("1_000.5", 1000.5)])
def test_yaml_1_1_only_numbers_are_rejected_not_misread(tmp_path, text, value):
    """speed: 6_0 was read as 60 m/s and 1:30 as 90 (YAML 1.1's digit separators and base 60):
    such a plain scalar is now a one-line error naming the field and what YAML 1.1 makes of it."""
    src = (SCENARIOS / "paper_quadrotor.yaml").read_text()
    p = tmp_path / "odd.yaml"
    p.write_text(src.replace("mass: 1.5", f"mass: {text}") if "mass: 1.5" in src else src + f"\nseed: {text}\n")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p)
    msg = str(exc.value)
    assert exc.value.field in ("vehicle.mass", "seed") and f"YAML 1.1 reads as {value!r}" in msg and "\n" not in msg


def test_yaml_1_2_exponent_floats_are_numbers(tmp_path):
    """6e1 is the float 60 in YAML 1.2 (YAML 1.1 has no such float: it was the text '6e1')."""
    src = (SCENARIOS / "paper_quadrotor.yaml").read_text()
    assert "mass: 1.5" in src
    p = tmp_path / "exp.yaml"
    p.write_text(src.replace("mass: 1.5", "mass: 15e-1"))
    s, _ = load_scenario(p)
    assert s.vehicle.mass == 1.5


@pytest.mark.parametrize("ch", ["\u200b", "\u00ad", "\u200d", "\u2060", "\ufeff", "\u200e"])
def test_obstacle_names_with_invisible_format_characters_are_rejected(ch):
    """'b\\u200b01' printed as b01 in a verdict: a name with an invisible format character is a
    one-line error; visible non-ASCII names stay allowed."""
    d = yaml.safe_load((SCENARIOS / "city.yaml").read_text())
    d["obstacles"][0]["name"] = f"b{ch}01"
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d, "x.yaml")
    assert exc.value.field == "obstacles[0].name" and "invisible" in str(exc.value)
    d["obstacles"][0]["name"] = "bâtiment-é"
    parse_scenario(d, "x.yaml")
