"""What a user sees in a terminal (issue 15): the stage progress on a TTY, plain lines in pipes,
the summary naming each plan, its verdict and every output path, -h and --version, Ctrl-C.

The TTY tests run the real `sutm` under a pseudo-terminal (the pty module), as a shell would."""

from __future__ import annotations

import fcntl
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import time
from importlib.metadata import version

import pytest

from sutm.pipeline import report
from tests.conftest import SCENARIOS

ENTRY = [sys.executable, "-m", "sutm.pipeline.entry"]
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def _pty_run(args: list[str], cols: int = 160, interrupt_when: str | None = None, timeout: float = 900):
    """Run `sutm ARGS` on a fresh pseudo-terminal (stdin, stdout, stderr); return (exit code, output).
    interrupt_when: type Ctrl-C (the terminal sends SIGINT) once the output contains this text."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, cols, 0, 0))
    env = {**os.environ, "TERM": "xterm-256color", "COLUMNS": str(cols)}
    env.pop("NO_COLOR", None)
    proc = subprocess.Popen(ENTRY + args, stdin=slave, stdout=slave, stderr=slave, env=env, start_new_session=True,
                            preexec_fn=lambda: fcntl.ioctl(0, termios.TIOCSCTTY, 0))
    os.close(slave)
    chunks, sent = [], False
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r, _, _ = select.select([master], [], [], 0.2)
        if r:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
        if interrupt_when and not sent and interrupt_when in b"".join(chunks).decode("utf-8", "replace"):
            time.sleep(0.3)
            os.write(master, b"\x03")
            sent = True
        if proc.poll() is not None and not r:
            break
    code = proc.wait(timeout=60)
    os.close(master)
    return code, b"".join(chunks).decode("utf-8", "replace")


def _screen_lines(text: str) -> list[str]:
    """The output's lines without escape sequences; a carriage return starts the line over."""
    return [ANSI.sub("", line).split("\r")[-1] for line in text.replace("\r\n", "\n").split("\n")]


def test_help_and_version_exit_0():
    for args in (["-h"], ["--help"], ["run", "-h"], ["view", "-h"], ["--version"]):
        p = subprocess.run(ENTRY + args, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, (args, p.stderr)
    assert p.stdout.strip() == f"sutm {version('sutm')}"
    text = subprocess.run(ENTRY + ["run", "-h"], capture_output=True, text=True, timeout=120).stdout
    assert "<bool>" not in text and "SCENARIO" in text
    for opt in ("--out DIR", "--seed N", "--mc-runs N", "--port PORT", "-q, --quiet", "-h, --help"):
        assert opt in text, (opt, text)


@pytest.mark.slow
def test_city_run_on_a_terminal_shows_stages_both_plans_and_every_output(tmp_path):
    out = tmp_path / "city"
    code, text = _pty_run(["run", str(SCENARIOS / "city.yaml"), "--out", str(out), "--mc-runs", "100"])
    assert code == 0, text
    assert "\x1b[" in text  # the live display and the coloured verdict
    lines = _screen_lines(text)
    for stage in ("nominal", "lc", "mc", "tube+scan", "replan", "figures"):
        done = [ln for ln in lines if re.match(rf"^\s*✓ {re.escape(stage)}\s+\d", ln)]
        assert done, (stage, "\n".join(lines))
    mc_line = [ln for ln in lines if re.match(r"^\s*✓ mc\s", ln)][-1]
    assert "100/100 runs" in mc_line and "runs/s" in mc_line, mc_line
    assert "iterations/s" in [ln for ln in lines if re.match(r"^\s*✓ replan\s", ln)][-1]
    declared = [ln for ln in lines if re.match(r"^\s*declared plan\s", ln)]
    replanned = [ln for ln in lines if re.match(r"^\s*replanned plan\s", ln)]
    assert len(declared) == 1 and "UNSAFE near b23" in declared[0], declared
    assert len(replanned) == 1 and re.search(r"\b(SAFE|UNSAFE|UNVERIFIED)\b", replanned[0]), replanned
    verdict = [ln for ln in lines if re.match(r"^\s*VERDICT\s", ln)]
    assert len(verdict) == 1 and "the replanned plan" in verdict[0], verdict
    assert re.search(r"VERDICT\s+\x1b\[", text)  # in colour on a TTY
    assert "squared Mahalanobis distance the tube must keep" in text
    written = {p.name for p in out.iterdir()}
    assert {"city.mcap", "summary.json", "city_mc_vs_lc.png", "city_replanned.yaml"} <= written, written
    for name in written:  # every file of the output set is named in the table
        assert any(ln.rstrip().endswith(str(out / name)) and "wrote" in ln for ln in lines), (name, "\n".join(lines))
    assert not re.search(r"\b\d{4,}\.\d+ ms\b", text)  # durations in adaptive units


@pytest.mark.slow
def test_ctrl_c_on_a_terminal_ends_on_its_own_line_and_leaves_no_directory(tmp_path):
    out = tmp_path / "new" / "city"
    code, text = _pty_run(["run", str(SCENARIOS / "city.yaml"), "--out", str(out), "--mc-runs", "2000000",
                           "--no-replan"], interrupt_when="runs/s")
    assert code == 130, text
    lines = _screen_lines(text)
    msg = [ln for ln in lines if "interrupted" in ln and "sutm:" in ln]
    assert msg and msg[-1].startswith("sutm: interrupted"), "\n".join(lines)
    assert any(re.match(r"^\s*✗ mc\s.*interrupted", ln) for ln in lines), "\n".join(lines)
    assert not out.exists() and not out.parent.exists(), list(tmp_path.rglob("*"))  # made by the run, removed again
    assert "Traceback" not in text


def test_a_run_into_a_pipe_prints_plain_stage_lines_and_no_control_characters(tmp_path):
    out = tmp_path / "q"
    env = {k: v for k, v in os.environ.items() if k != "NO_COLOR"}
    p = subprocess.run(ENTRY + ["run", str(SCENARIOS / "paper_quadrotor.yaml"), "--out", str(out), "--mc-runs", "20",
                                "--no-figures"], capture_output=True, text=True, timeout=900, env=env)
    assert p.returncode == 0, p.stderr
    for stream in (p.stdout, p.stderr):
        assert not re.search(r"[\x00-\x08\x0b-\x1f\x7f]", stream), repr(stream)  # no \r, no escapes
    assert re.search(r"^sutm: stage mc: 20 runs in [0-9.]+ (µs|ms|s|min)", p.stderr, re.M), p.stderr
    assert re.search(r"^sutm: stage nominal: [0-9.]+ (µs|ms|s)$", p.stderr, re.M), p.stderr
    assert re.search(r"^\s+VERDICT\s+UNVERIFIED \(the declared plan\)$", p.stdout, re.M), p.stdout  # 20 MC runs bound nothing
    assert str(out / "paper_quadrotor.mcap") in p.stdout and str(out / "summary.json") in p.stdout


# --- the summary table, from summary numbers ---------------------------------------------------

def _city_like(**extra) -> dict:
    s = {"scenario": "city", "vehicle": "quadrotor", "seed": 0, "duration_s": 63.0, "mcap": "/o/city.mcap",
         "stage_seconds": {"nominal": 0.000412, "lc": 0.0453, "mc": 24.42804, "replan": 131.0},
         "figures": {},
         "scan": {"c2": 16.27, "safe": False, "obstacles": [
             {"name": "b23", "first_violation_t": 23.1, "last_violation_t": 31.3, "min_ratio": 0.25,
              "clearance": -1.52, "clearance_t": 27.0},
             {"name": "b22", "first_violation_t": float("nan"), "last_violation_t": float("nan"), "min_ratio": 4.0,
              "clearance": 6.0, "clearance_t": 20.0}]},
         "replan": {"safe": True, "reason": "converged: tube clear and buffers settled", "outer_iterations": 3,
                    "length_m": 362.5, "seconds": 131.0, "waypoints": [[0, 0, 40], [1, 1, 40], [2, 2, 40]]},
         "scan_replanned": {"c2": 16.27, "safe": True, "obstacles": [
             {"name": "b23", "first_violation_t": float("nan"), "last_violation_t": float("nan"), "min_ratio": 1.3,
              "clearance": 0.4, "clearance_t": 26.0}]},
         "verdict": "SAFE", "declared_plan_verdict": "UNSAFE",
         "mc_figure": "/o/city_mc_vs_lc.png", "mc_figure_replanned": "/o/city_replanned_mc_vs_lc.png",
         "replanned_scenario": "/o/city_replanned.yaml", "intent": "/o/city_intent.json"}
    s.update(extra)
    return s


def _table_rows(text: str) -> dict[str, str]:
    return {ln.strip().split("  ")[0]: ln for ln in text.splitlines()}


def test_table_names_each_plan_lists_every_output_and_uses_adaptive_units():
    text = report.table(_city_like())
    rows = _table_rows(text)
    assert "UNSAFE near b23" in rows["declared plan"]
    assert rows["replanned plan"].split("replanned plan")[1].strip().startswith("SAFE: clear of every building")
    assert rows["VERDICT"].split()[1:] == ["SAFE", "(the", "replanned", "plan)"]
    assert "0.25 of the squared Mahalanobis distance the tube must keep" in text
    for path in ("/o/city.mcap", "/o/summary.json", "/o/city_mc_vs_lc.png", "/o/city_replanned_mc_vs_lc.png",
                 "/o/city_replanned.yaml", "/o/city_intent.json"):
        assert any(ln.endswith(path) and "wrote" in ln for ln in text.splitlines()), (path, text)
    for stage, shown in (("nominal", "412 µs"), ("lc", "45.3 ms"), ("mc", "24.4 s"), ("replan", "2 min 11 s")):
        assert rows[f"stage {stage}"].split(f"stage {stage}")[1].strip() == shown
    assert "\x1b" not in text
    assert "\x1b[" in report.table(_city_like(), color=True)  # the verdict in colour when asked


def test_table_unverified_verdict_states_its_reasons_and_the_verification():
    s = _city_like(verdict="UNVERIFIED", verdict_reasons=[{"code": "mc_upper_bound_above_budget",
                                                          "message": "upper 95 % bound 0.4 % above the 0.1 % budget"}],
                   verification={"plan": "replanned", "runs": 2000, "collision_probability": 0.002,
                                 "lower95": 0.0005, "upper95": 0.004, "budget": 0.001})
    rows = _table_rows(report.table(s))
    assert rows["replanned plan"].split("replanned plan")[1].strip().startswith("UNVERIFIED")
    assert rows["VERDICT"].split()[1] == "UNVERIFIED" and "upper 95 % bound 0.4 %" in rows["because"]
    assert "2,000 Monte Carlo runs of the replanned plan" in rows["verification"]
    assert "P(collision) 0.200 % (95 % CI 0.050-0.400 %)" in rows["verification"]


def test_table_copes_with_a_minimal_or_failed_summary():
    assert "VERDICT" not in report.table({"scenario": "s", "mcap": "x/s.mcap"})
    text = report.table({"scenario": "s", "verdict": "ERROR", "error": {"stage": "lc", "message": "stage lc: NaN"}})
    assert "ERROR: stage lc: NaN" in text
    no_plan = _city_like(replan={"safe": False, "reason": "no path around the buffered obstacles",
                                 "outer_iterations": 1, "length_m": float("inf"), "seconds": 2.0}, verdict="UNSAFE")
    del no_plan["scan_replanned"], no_plan["declared_plan_verdict"]
    rows = _table_rows(report.table(no_plan))
    assert "none: no path around the buffered obstacles" in rows["replanned plan"]
    assert "UNSAFE near b23" in rows["declared plan"] and "the declared plan" in rows["VERDICT"]


@pytest.mark.parametrize("sec, text", [(0.0, "0.00 µs"), (4.2e-7, "0.42 µs"), (0.00099, "990 µs"),
                                       (0.0123, "12.3 ms"), (0.9996, "1.00 s"), (24.42804, "24.4 s"),
                                       (59.96, "1 min 00 s"), (125.0, "2 min 05 s"), (3725.0, "1 h 02 min"), (float("nan"), "-")])
def test_durations_in_adaptive_units(sec, text):
    assert report.duration(sec) == text


def test_an_uncommitted_run_removes_the_directories_it_created_and_nothing_else(tmp_path):
    from sutm.pipeline.output_set import OutputSet

    new = tmp_path / "a" / "b" / "out"
    with OutputSet(new) as outset:
        (outset.staged("x.mcap")).write_bytes(b"partial")
    assert not (tmp_path / "a").exists()  # interrupted before the commit: DIR and the parents it made are gone
    existing = tmp_path / "kept"
    existing.mkdir()
    with OutputSet(existing / "out") as outset:
        outset.staged("x.mcap").write_bytes(b"failed run")
        outset.keep_failed("x.mcap", "x.failed.mcap")
    assert (existing / "out" / "x.failed.mcap").read_bytes() == b"failed run"  # a failed run's MCAP keeps DIR
    with OutputSet(tmp_path / "empty_before"):
        pass
    (tmp_path / "mine").mkdir()
    with OutputSet(tmp_path / "mine"):
        pass
    assert (tmp_path / "mine").is_dir() and not (tmp_path / "empty_before").exists()
    with OutputSet(tmp_path / "c") as outset:
        outset.staged("s.mcap").write_bytes(b"done")
        outset.commit()
    assert (tmp_path / "c" / "s.mcap").read_bytes() == b"done"
