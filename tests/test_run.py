"""End-to-end: ``loadshare run`` with a real plant, real agents, real UDP and real Zenoh (lockstep)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from plant_helpers import SCENARIOS, isolated_scenario

from loadshare.bridge.affinity import available_cpus, parse_cpus, plan_pinning
from loadshare.bridge.errors import UserError
from loadshare.bridge.events import read_events
from loadshare.bridge.mav import mavutil
from loadshare.bridge.records import load_truth
from loadshare.tools.run import default_agent_hosts, plan_agent_hosts, vehicle_counters

CLI = [sys.executable, "-m", "loadshare.tools.cli"]
integration = pytest.mark.integration


def _run(scenario: Path, out: Path, *extra: str, timeout: float = 420) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + ["run", str(scenario), "--out", str(out), "--quiet", *extra], capture_output=True, text=True, timeout=timeout)


def _leftover_processes(out: Path) -> list[int]:
    """PIDs of loadshare processes still alive whose command line mentions this run (should be none)."""
    alive = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if str(out.parent) in cmd and ("loadshare.tools.cli" in cmd) and int(pid) != os.getpid():
            alive.append(int(pid))
    return alive


@pytest.fixture(scope="module")
def nominal_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("nominal")
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", d)
    out = d / "out"
    proc = _run(sc, out, "--duration", "8")
    return proc, out


@integration
def test_nominal_lockstep_matches_reference_and_converges(nominal_run):
    proc, out = nominal_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "lockstep" and s["interrupted"] is False and s["n"] == 8
    dev = s["deviation_from_reference"]
    # fidelity bar: the MAVLink + Zenoh path changes nothing beyond float32 on the wire
    assert dev["max_abs_dq"] <= 1e-4, dev
    assert dev["max_abs_dr_m"] <= 1e-3, dev
    assert dev["samples_compared"] == 801
    assert s["converged"] is True and s["centroid_to_com_final_m"] < 1e-3
    assert s["attitude_settle_s"] == pytest.approx(s["reference_metrics"]["attitude_settle_s"], abs=0.02)
    assert set(s["exit_codes"].values()) == {0}


@integration
def test_nominal_run_says_which_host_layout_ran(nominal_run):
    proc, out = nominal_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    k = default_agent_hosts(8, os.cpu_count())
    assert s["agent_hosts"] == k and len(s["agent_host_ids"]) == k
    assert sorted(i for ids in s["agent_host_ids"] for i in ids) == list(range(8))
    assert s["agents_per_host"] == [len(ids) for ids in s["agent_host_ids"]]
    assert set(s["exit_codes"]) == {"plant"} | {f"agents{j}" for j in range(k)}
    # every agent reported its summary through its host's events, every vehicle its counters
    assert sorted(s["agents"], key=int) == [str(i) for i in range(8)]
    assert all(a["stop"] == "end_of_scenario" for a in s["agents"].values()), s["agents"]
    assert sorted(s["vehicles"], key=int) == [str(i) for i in range(8)]
    assert 0 < s["startup_s"] < 90
    assert s["cpu_pinning"] is None  # pinned only with --pin-cpus


@integration
def test_nominal_run_writes_every_record(nominal_run):
    proc, out = nominal_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    tr = load_truth(out / "truth.csv")
    assert len(tr.t) == 801 and tr.t[-1] == pytest.approx(8.0)
    hosts = json.loads((out / "summary.json").read_text())["agent_hosts"]
    logs = [f"agents{k}.{x}" for k in range(hosts) for x in ("log", "events.jsonl")]
    for name in ["states.png", "trajectories.png", "report.md", "plant.log", "plant.events.jsonl"] + logs:
        assert (out / name).stat().st_size > 0, name
    plant = [e["event"] for e in read_events(out / "plant.events.jsonl")]
    assert plant[0] == "start" and plant.count("gate_open") == 1 and "end" in plant
    # each tlog is readable by pymavlink's mavlogdump
    dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types", "HEARTBEAT", str(out / "vehicle3.tlog")], capture_output=True, text=True, timeout=120)
    if dump.returncode != 0 and "No module named" in dump.stderr:
        log = mavutil.mavlink_connection(str(out / "vehicle3.tlog"))
        msg = log.recv_match(type="HEARTBEAT")
        assert msg is not None and msg.get_srcSystem() == 4
    else:
        assert dump.returncode == 0, dump.stderr
        assert "HEARTBEAT" in dump.stdout
    report = (out / "report.md").read_text()
    assert "reference" in report and "paper" in report and "states.png" in report


@integration
def test_hosted_and_one_process_per_agent_fly_the_same_lockstep_trajectory(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    truths = {}
    for k in ("1", "8"):
        out = tmp_path / f"hosts{k}"
        proc = _run(sc, out, "--duration", "3", "--agent-hosts", k, "--no-reference")
        assert proc.returncode == 0, proc.stderr[-3000:]
        s = json.loads((out / "summary.json").read_text())
        assert s["agent_hosts"] == int(k) and s["agents_per_host"] == [8 // int(k)] * int(k)
        truths[k] = (out / "truth.csv").read_bytes()
    assert len(truths["1"].splitlines()) == 302
    assert truths["1"] == truths["8"]  # to the last bit


@integration
def test_leader_follower_run(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-leader-follower.toml", tmp_path)
    proc = _run(sc, tmp_path / "out", "--duration", "7")
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["deviation_from_reference"]["max_abs_dq"] <= 1e-4
    assert s["deviation_from_reference"]["max_abs_dr_m"] <= 1e-3
    assert s["attitude_settle_s"] is not None and s["centroid_to_com_final_m"] < 1e-3


@integration
def test_failure_run_oscillates(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-failure.toml", tmp_path)
    proc = _run(sc, tmp_path / "out", "--duration", "6")
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["converged"] is False and s["attitude_settle_s"] is None
    assert s["max_abs_omega_y"] > 1.0  # Fig. 8: large oscillation
    assert s["deviation_from_reference"]["max_abs_dq"] <= 1e-3


@integration
def test_ctrl_c_stops_everything_and_marks_interrupted(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    proc = subprocess.Popen(CLI + ["run", str(sc), "--out", str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # wait until simulated time runs
        try:
            if len((out / "truth.csv").read_text().splitlines()) > 50:
                break
        except OSError:
            pass
        time.sleep(0.2)
    else:
        proc.kill()
        pytest.fail("the run never started")
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True
    tr = load_truth(out / "truth.csv")
    assert 0 < tr.t[-1] < 20.0
    for i in range(8):
        log = mavutil.mavlink_connection(str(out / f"vehicle{i}.tlog"))
        assert log.recv_match(type="HEARTBEAT") is not None
    time.sleep(0.5)
    assert _leftover_processes(out) == []


@integration
def test_failing_agent_makes_run_fail_cleanly(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    proc = _run(sc, out, "--agent-arg=--mavlink=udpin:300.1.2.3:1", timeout=180)
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()
    assert any(line.startswith("loadshare: error: run failed: agent") for line in last), proc.stderr[-2000:]
    time.sleep(0.5)
    assert _leftover_processes(out) == []


@integration
def test_bad_cli_values_start_nothing(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    for args, msg in (
        (["--n", "2"], "formation.n = 2 is out of range"),
        (["--duration", "-1"], "--duration -1.0 is out of range"),
        (["--speed", "0"], "--speed 0.0 is out of range"),
        (["--agent-hosts", "0"], "--agent-hosts 0 must be >= 1"),
    ):
        out = tmp_path / ("out" + args[0])
        proc = subprocess.run(CLI + ["run", str(sc), "--out", str(out), *args], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        assert msg in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
        assert not out.exists()


def test_default_host_count_leaves_the_plant_a_core_and_never_exceeds_n():
    assert default_agent_hosts(8, 2) == 1
    assert default_agent_hosts(8, 1) == 1 and default_agent_hosts(8, None) == 1
    assert default_agent_hosts(8, 4) == 3
    assert default_agent_hosts(3, 16) == 3


def test_default_host_count_in_real_time_is_one_per_core_unless_pinned():
    assert default_agent_hosts(8, 2, realtime=True) == 2
    assert default_agent_hosts(8, 4, realtime=True) == 4
    assert default_agent_hosts(3, 16, realtime=True) == 3
    assert default_agent_hosts(8, None, realtime=True) == 1
    assert default_agent_hosts(8, 2, realtime=True, pinned=True) == 1  # the plant keeps its pinned core
    assert plan_agent_hosts(8, None, 2, realtime=True) == [(0, 1, 2, 3), (4, 5, 6, 7)]
    assert plan_agent_hosts(8, None, 2, realtime=False) == [tuple(range(8))]


def test_host_plan_is_balanced_contiguous_and_covers_every_agent_once():
    assert plan_agent_hosts(8, 1, 2) == [tuple(range(8))]
    assert plan_agent_hosts(8, 3, 2) == [(0, 1, 2), (3, 4, 5), (6, 7)]
    assert plan_agent_hosts(8, 8, 2) == [(i,) for i in range(8)]  # K = n: one process per agent
    assert plan_agent_hosts(3, 99, 2) == [(0,), (1,), (2,)]
    assert plan_agent_hosts(8, None, 4) == [(0, 1, 2), (3, 4, 5), (6, 7)]
    for n, k in ((5, 2), (64, 3), (128, 7)):
        plan = plan_agent_hosts(n, k, 2)
        assert sorted(i for g in plan for i in g) == list(range(n))
        assert max(map(len, plan)) - min(map(len, plan)) <= 1 and len(plan) == k


def test_a_killed_agent_runs_alone_in_its_process():
    assert plan_agent_hosts(3, None, 2, isolated=[1]) == [(0, 2), (1,)]
    assert plan_agent_hosts(8, 2, 2, isolated=[3]) == [(0, 1, 2, 4), (3,), (5, 6, 7)]
    assert plan_agent_hosts(8, 8, 2, isolated=[3]) == [(i,) for i in range(8)]


def test_vehicle_counters_come_from_the_plants_counters_events():
    events = [{"event": "counters", "source": "plant", "wall_unix_s": 1.0, "vehicle": 0, "counters": {"setpoints": 5}},
              {"event": "counters", "source": "plant", "wall_unix_s": 1.0, "vehicle": 3, "counters": {"stale_setpoint": 2}}]
    assert vehicle_counters(events) == {"0": {"setpoints": 5}, "3": {"stale_setpoint": 2}}


def test_pinning_plan_gives_the_plant_the_first_core_and_the_hosts_the_others_in_turn():
    assert plan_pinning(1, [0, 1]) == ((0,), [(1,)])
    assert plan_pinning(3, [0, 1]) == ((0,), [(1,), (1,), (1,)])
    assert plan_pinning(3, [2, 5, 7]) == ((2,), [(5,), (7,), (5,)])
    with pytest.raises(UserError, match="needs at least 2 cores"):
        plan_pinning(1, [3])


def test_cpu_lists_are_checked_with_one_line_errors():
    first = available_cpus()[0]
    assert parse_cpus(f"{first}") == (first,) and parse_cpus(f"{first},{first}") == (first,)
    for bad, msg in (("x", "expected core numbers"), ("", "expected core numbers"), ("4096", "not available here")):
        with pytest.raises(UserError, match=msg):
            parse_cpus(bad)


def _cpus_allowed(pid: int) -> str | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("Cpus_allowed_list:"):
                return line.split(":", 1)[1].strip()
    except OSError:
        return None
    return None


@integration
@pytest.mark.skipif(len(available_cpus()) < 2, reason="pinning separates processes onto two cores; this machine has one")
def test_pin_cpus_runs_the_plant_and_the_agent_host_on_different_cores(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    proc = subprocess.Popen(CLI + ["run", str(sc), "--out", str(out), "--quiet", "--realtime", "--pin-cpus", "--n", "3",
                                   "--duration", "3", "--no-reference"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    plant_cpus, agent_cpus = plan_pinning(1, available_cpus())
    want = {"plant": str(plant_cpus[0]), "agent": str(agent_cpus[0][0])}
    seen: dict[str, str] = {}  # the latest reading (a process pins itself once it has started)
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline and seen != want:
        for pid in _leftover_processes(out):
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            role = "plant" if b"plant" in cmd else "agent" if b"agent" in cmd else None
            allowed = _cpus_allowed(pid)
            if role and allowed:
                seen[role] = allowed
        time.sleep(0.1)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr[-2000:]
    assert seen == want, seen
    s = json.loads((out / "summary.json").read_text())
    assert s["cpu_pinning"] == {"plant": list(plant_cpus), "agent_hosts": [list(agent_cpus[0])]}


@integration
def test_realtime_run_serves_its_agents_from_one_host_per_core(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    proc = subprocess.run(CLI + ["run", str(sc), "--out", str(out), "--quiet", "--realtime", "--n", "4",
                                 "--duration", "2", "--no-reference"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    k = default_agent_hosts(4, os.cpu_count(), realtime=True)
    assert s["mode"] == "realtime" and s["agent_hosts"] == k, (s["mode"], s["agent_hosts"], k)
    assert sorted(i for ids in s["agent_host_ids"] for i in ids) == [0, 1, 2, 3]
    assert set(s["exit_codes"]) == {"plant"} | {f"agents{j}" for j in range(k)}


@integration
def test_a_run_into_a_reused_out_directory_reads_only_its_own_events(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    # what an earlier run left: a gate hours ago and an agent host whose agent failed
    (out / "plant.events.jsonl").write_text('{"event":"gate_open","source":"plant","wall_unix_s":1.0,"t":0.0}\n')
    (out / "agents0.events.jsonl").write_text('{"event":"exit","source":"agents","wall_unix_s":1.0,"agent":0,"code":3}\n')
    proc = subprocess.run(CLI + ["run", str(sc), "--out", str(out), "--quiet", "--n", "3", "--duration", "1",
                                 "--no-reference"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["startup_s"] is not None and 0 < s["startup_s"] < 120, s["startup_s"]
    plant_events = [json.loads(line) for line in (out / "plant.events.jsonl").read_text().splitlines()]
    assert plant_events[0]["event"] == "start" and [e["event"] for e in plant_events].count("gate_open") == 1


@integration
def test_a_run_whose_out_directory_vanishes_ends_with_one_line(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    proc = subprocess.Popen(CLI + ["run", str(sc), "--out", str(out), "--quiet", "--n", "3", "--duration", "20",
                                   "--no-reference"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    events = out / "plant.events.jsonl"
    deadline = time.monotonic() + 90
    while proc.poll() is None and time.monotonic() < deadline:
        if events.exists() and '"gate_open"' in events.read_text():
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before its swarm was up"
    shutil.rmtree(out)  # while the swarm flies: the processes keep their open files, new ones fail
    _, stderr = proc.communicate(timeout=180)
    lines = stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, (proc.returncode, stderr[-2000:])
    assert lines[0].startswith(f"loadshare: error: cannot write the run's records into {out}: "), lines[0]
    assert "run failed: plant exited with status 2" in lines[0]  # the plant could not write its stats either


@integration
def test_no_plots_writes_no_figures_and_a_report_without_them(tmp_path):
    """``--no-plots`` (the suite's runs that read no figure): the records and report.md without states.png,
    trajectories.png and the report's Figures section; and the ``run`` command's modules do not load matplotlib
    (0.3-0.6 s of CPU per process start) until a figure is drawn."""
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    proc = _run(sc, out, "--n", "3", "--duration", "1", "--no-reference", "--no-plots", timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "truth.csv").is_file() and (out / "summary.json").is_file()
    assert not (out / "states.png").exists() and not (out / "trajectories.png").exists()
    report = (out / "report.md").read_text()
    assert "## Run" in report and "## Figures" not in report and ".png" not in report, report
    probe = subprocess.run([sys.executable, "-c", "import sys, loadshare.tools.cli, loadshare.tools.run; "
                            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'matplotlib'))"],
                           capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0 and probe.stdout.strip() == "[]", probe.stdout + probe.stderr
