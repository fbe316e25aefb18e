"""Output integrity (issue 14): a run's files are one atomic set, readers verify what they read.

The kill, concurrency, symlink and full-disk tests run the real CLI in subprocesses on a small
run (city, 20 Monte Carlo runs, no replanning) and check the invariant: DIR holds exactly the
earlier set (byte-identical) or exactly a complete new set, never a mix, and no temporaries.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sutm.pipeline import diff as sdiff
from sutm.pipeline import runfile
from sutm.viewer.mcap_reader import RunFileError, load_run
from tests.conftest import SCENARIOS

NAMES = {"city.mcap", "summary.json", "city_mc_vs_lc.png"}
ENTRY = [sys.executable, "-m", "sutm.pipeline.entry"]


def _cmd(out: Path, seed: int) -> list[str]:
    return ENTRY + ["run", str(SCENARIOS / "city.yaml"), "--out", str(out), "-q", "--no-replan",
                    "--mc-runs", "20", "--seed", str(seed)]


def _snapshot(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in d.iterdir()} if d.is_dir() else {}


def _temporaries(d: Path) -> list[str]:
    return sorted(p.name for p in d.parent.glob(f".{d.name}.sutm-stage*")) + \
        sorted(p.name for p in d.glob(".*")) if d.is_dir() else []


def _set_seed(d: Path, png_of: dict[int, bytes]) -> int:
    """Check that d holds one complete set, all from one run; return its seed."""
    files = _snapshot(d)
    assert set(files) == NAMES, sorted(files)
    summary = json.loads(files["summary.json"])
    seed = summary["seed"]
    contents = runfile.read_run(d / "city.mcap")  # complete and every CRC right
    scen = json.loads(contents.topics["/sutm/scenario"][0][1])
    summ = json.loads(contents.topics["/sutm/summary"][0][1])
    assert scen["seed"] == seed and summ["seed"] == seed and summ["monte_carlo"]["seed"] == seed
    assert files["city_mc_vs_lc.png"] == png_of[seed]  # the figure is deterministic per seed
    return seed


@pytest.fixture(scope="module")
def pngs(tmp_path_factory):
    """The figure of each seed, from runs into their own directories."""
    out = {}
    for seed in (1, 2):
        d = tmp_path_factory.mktemp(f"ref{seed}") / "out"
        subprocess.run(_cmd(d, seed), check=True, capture_output=True, timeout=600)
        out[seed] = (d / "city_mc_vs_lc.png").read_bytes()
    return out


@pytest.mark.slow
def test_kill_at_random_moments_leaves_the_old_or_the_new_set(tmp_path, pngs):
    out = tmp_path / "out"
    t0 = time.perf_counter()
    subprocess.run(_cmd(out, 1), check=True, capture_output=True, timeout=600)
    duration = time.perf_counter() - t0
    current, old = 1, _snapshot(out)
    rng = random.Random(14)
    sigs = [signal.SIGKILL, signal.SIGINT, signal.SIGTERM]
    outcomes = []
    for trial in range(21):
        other = 3 - current
        proc = subprocess.Popen(_cmd(out, other), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        wait = rng.uniform(0.0, 1.1 * duration)
        time.sleep(wait)
        sig = sigs[trial % 3]
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=300)
        now = _snapshot(out)
        if proc.returncode == -sig and sig != signal.SIGKILL:
            # only before the entry point's first line, or during interpreter shutdown after the
            # set was committed (Python restores the default handlers when it finalizes)
            assert wait < 0.1 or now != old, "a handled signal killed the process in the middle of the run"
        elif sig != signal.SIGKILL and proc.returncode != 0:
            assert proc.returncode == 130, err
            assert err.decode().strip().count("\n") == 0 and b"interrupted" in err
        if now == old:
            outcomes.append("old")
        else:
            assert _set_seed(out, pngs) == other
            current, old = other, now
            outcomes.append("new")
    assert "old" in outcomes  # the moments did hit the run while it was working
    subprocess.run(_cmd(out, 3 - current), check=True, capture_output=True, timeout=600)
    assert _temporaries(out) == []
    assert _set_seed(out, pngs) == 3 - current


@pytest.mark.slow
def test_two_concurrent_runs_leave_one_set(tmp_path, pngs):
    out = tmp_path / "out"
    for _ in range(2):
        procs = [subprocess.Popen(_cmd(out, seed), stdout=subprocess.PIPE, stderr=subprocess.PIPE) for seed in (1, 2)]
        results = [(p.wait(timeout=600), p.stderr.read().decode()) for p in procs]
        for code, err in results:
            assert code in (0, 2), err
            if code == 2:
                assert "another sutm run" in err and err.strip().count("\n") == 0
        assert any(code == 0 for code, _ in results)
        _set_seed(out, pngs)
        assert _temporaries(out) == []


def test_planted_symlinks_never_write_outside(tmp_path, pngs):
    out = tmp_path / "out"
    outside = tmp_path / "outside"
    outside.mkdir()
    out.mkdir()
    victims = {}
    planted = sorted(NAMES | {"city.failed.mcap", "city_replanned.yaml", ".city.mcap.pid1.abc.partial",
                              "city_mc_vs_lc.png.tmp"})
    for name in planted:
        v = outside / (name.strip(".") + ".victim")
        v.write_bytes(b"precious " + name.encode())
        victims[v] = v.read_bytes()
        (out / name).symlink_to(v)
    # a symlinked "staging directory" of a dead run must not be followed either
    vdir = outside / "dir"
    vdir.mkdir()
    (vdir / "keep").write_text("keep")
    (tmp_path / ".out.sutm-stage.0123456789abcdef").symlink_to(vdir)
    r = subprocess.run(_cmd(out, 1), capture_output=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert all(v.read_bytes() == b for v, b in victims.items())
    assert (vdir / "keep").read_text() == "keep"
    assert _set_seed(out, pngs) == 1
    assert not any(p.is_symlink() for p in out.iterdir())


def _root_tmpfs(path: Path, size: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    path.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


@pytest.mark.slow
def test_full_disk_at_many_points_leaves_no_partial_file(tmp_path, pngs):
    mnt = tmp_path / "mnt"
    if not _root_tmpfs(mnt, "6m"):
        pytest.skip("needs root to mount a small tmpfs")
    try:
        out = mnt / "out"
        subprocess.run(_cmd(out, 1), check=True, capture_output=True, timeout=600)
        current, old = 1, _snapshot(out)
        need = sum(len(b) for b in old.values())
        results = []
        for k in range(11):
            st = os.statvfs(mnt)
            free = st.f_bavail * st.f_frsize
            leave = int(need * k / 10 * 1.05)  # from nothing free to just enough
            filler = mnt / "filler"
            if free > leave:
                with open(filler, "wb") as f:
                    f.write(b"\0" * (free - leave))
            other = 3 - current
            r = subprocess.run(_cmd(out, other), capture_output=True, timeout=600)
            filler.unlink(missing_ok=True)
            results.append(r.returncode)
            assert r.returncode in (0, 1), r.stderr
            assert _temporaries(out) == []
            if r.returncode == 1:
                err = r.stderr.decode().strip()
                assert err.count("\n") == 0 and "No space left" in err and "Traceback" not in err, err
                assert _snapshot(out) == old
            else:
                assert _set_seed(out, pngs) == other
                current, old = other, _snapshot(out)
        assert results.count(1) >= 5, results
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


# --- readers verify --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def good_run(tmp_path_factory, pngs):
    d = tmp_path_factory.mktemp("good") / "out"
    subprocess.run(_cmd(d, 1), check=True, capture_output=True, timeout=600)
    return d / "city.mcap"


def _both_refuse(path: Path, good: Path) -> None:
    t0 = time.perf_counter()
    with pytest.raises(RunFileError) as e:
        load_run(path)
    assert "\n" not in str(e.value)
    assert sdiff.diff_command(path, good, None, None, 1) == 2
    assert sdiff.diff_command(good, path, None, None, 1) == 2
    assert time.perf_counter() - t0 < 5.0


def test_bit_flipped_and_truncated_copies_are_refused(good_run, tmp_path):
    data = good_run.read_bytes()
    rng = random.Random(4)
    for i in range(20):
        b = bytearray(data)
        k = rng.randrange(len(b))
        b[k] ^= 1 << rng.randrange(8)
        p = tmp_path / f"flip{i}.mcap"
        p.write_bytes(bytes(b))
        _both_refuse(p, good_run)
    for i in range(20):
        p = tmp_path / f"cut{i}.mcap"
        p.write_bytes(data[:rng.randrange(len(data))])
        _both_refuse(p, good_run)


def _rewrite(src: Path, dst: Path, payload) -> None:
    """A valid MCAP (CRCs, index, summary rewritten by the mcap writer) with every message of src,
    its data replaced by payload(topic, data)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as fin, open(dst, "wb") as fout:
        r = make_reader(fin)
        summ = r.get_summary()
        w = Writer(fout)
        w.start(profile="sutm", library="sutm")
        sch = {sid: w.register_schema(sc.name, sc.encoding, sc.data) for sid, sc in summ.schemas.items()}
        ch = {cid: w.register_channel(c.topic, c.message_encoding, sch[c.schema_id], c.metadata)
              for cid, c in summ.channels.items()}
        for _schema, channel, msg in r.iter_messages(log_time_order=False):
            w.add_message(ch[channel.id], msg.log_time, payload(channel.topic, msg.data), msg.publish_time,
                          msg.sequence)
        w.finish()


def test_well_formed_mcap_with_hostile_json_is_refused_in_one_line(good_run, tmp_path):
    """Valid MCAP framing, hostile payloads: JSON nested 100,000 deep (RecursionError in both
    decoders), not JSON at all, a number that overflows: one-line refusals, never a traceback."""
    for name, bad in (("deep", b"[" * 100_000 + b"]" * 100_000), ("garbage", b"\x00\xffnot json"),
                      ("huge", b'{"x": 1e999999}')):
        p = tmp_path / f"{name}.mcap"
        _rewrite(good_run, p, lambda topic, data: bad if topic == "/sutm/summary" else data)
        if name != "huge":
            _both_refuse(p, good_run)
        r = _cli("diff", str(p), str(good_run))
        assert r.returncode in (1, 2) and "Traceback" not in r.stderr + r.stdout, (name, r.stderr)


def test_crc_mismatch_names_the_chunk(good_run, tmp_path):
    data = bytearray(good_run.read_bytes())
    data[len(data) // 3] ^= 0x10
    p = tmp_path / "flip.mcap"
    p.write_bytes(bytes(data))
    with pytest.raises(runfile.RunFileError, match=r"corrupt MCAP \((CRC mismatch in chunk|chunk) at offset \d+"):
        runfile.read_run(p)


def _cli(*args, timeout=30):
    return subprocess.run(ENTRY + list(args), capture_output=True, text=True, timeout=timeout)


def test_special_files_are_refused_fast(good_run, tmp_path):
    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    sparse = tmp_path / "sparse.mcap"
    with open(sparse, "wb") as f:
        f.truncate(1 << 30)
    for path in (fifo, tmp_path, Path("/dev/zero"), sparse):
        t0 = time.perf_counter()
        with pytest.raises(runfile.RunFileError):
            runfile.read_run(path)
        assert time.perf_counter() - t0 < 2.0
        for args in (("diff", str(path), str(good_run)), ("view", str(path), "--port", "0")):
            r = _cli(*args)
            assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, (args, r.stderr)
    r = _cli("validate", str(fifo))
    assert r.returncode == 2 and "not a regular file" in r.stderr


def test_diff_refuses_a_foreign_file_with_the_sutm_profile(tmp_path, good_run):
    from mcap.writer import Writer

    p = tmp_path / "foreign.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="sutm", library="someone else")
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/sutm/scenario", message_encoding="json", schema_id=sid)
        w.add_message(channel_id=cid, log_time=0, publish_time=0, data=b"{}")
        w.finish()
    with pytest.raises(runfile.RunFileError, match="known format version"):
        runfile.read_run(p)
    assert sdiff.diff_command(p, good_run, None, None, 1) == 2


def test_current_runs_record_the_format_version_and_old_references_still_read(good_run):
    assert runfile.read_run(good_run).format_version == runfile.FORMAT_VERSION
    assert runfile.read_run(Path(__file__).parent / "reference" / "city.mcap").format_version in runfile.KNOWN_FORMATS


def test_sutm_schemas_name_their_fields(good_run):
    """Every /sutm/* topic's schema has properties (Foxglove offers field paths) that cover the
    fields of its first message."""
    from mcap.reader import make_reader

    with open(good_run, "rb") as f:
        reader = make_reader(f)
        assert {c.topic for c in reader.get_summary().channels.values()} <= \
            set(runfile.DATA_TOPICS) | set(runfile.SCENE_TOPICS)
        seen = set()
        for schema, channel, message in reader.iter_messages():
            if not channel.topic.startswith("/sutm/") or channel.topic in seen:
                continue
            seen.add(channel.topic)
            assert channel.topic in runfile.DATA_TOPICS, channel.topic  # the contract names every topic
            s = json.loads(schema.data)
            assert s == runfile.SCHEMAS[schema.name]
            props = s.get("properties") or {}
            assert props, channel.topic
            if schema.name != "sutm.Summary":
                assert set(json.loads(message.data)) <= set(props), (channel.topic, set(json.loads(message.data)) - set(props))
    assert {"/sutm/scenario", "/sutm/nominal", "/sutm/lc", "/sutm/mc/stats", "/sutm/tube", "/sutm/scan"} <= seen


def test_an_interrupt_a_library_turned_into_another_error_still_exits_130():
    """A SIGINT whose KeyboardInterrupt a library swallows and replaces by its own exception (the
    suite saw matplotlib's C code raise "ValueError: Invalid bounding box") is reported as the
    interrupt it is: exit 130 with the interrupted line, not an internal error (exit 1)."""
    import typer

    from sutm.pipeline import cli, entry

    old = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, entry._on_sigint)

    def run_into_a_masking_library():
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)  # the handler raises KeyboardInterrupt here
        except KeyboardInterrupt:
            raise ValueError("Invalid bounding box") from None

    try:
        with pytest.raises(typer.Exit) as info:
            cli._guard(run_into_a_masking_library)
        assert info.value.exit_code == 130
        with pytest.raises(typer.Exit) as plain:  # without a signal the same error is an internal error
            entry._RECEIVED.clear()
            cli._guard(lambda: (_ for _ in ()).throw(ValueError("Invalid bounding box")))
        assert plain.value.exit_code == 1
    finally:
        signal.signal(signal.SIGINT, old)
        entry._RECEIVED.clear()
