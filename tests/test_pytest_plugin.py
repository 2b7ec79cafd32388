"""The testing API's own parts (tools/pytest_plugin.py, tools/scenario_text.py), without a plant."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from plant_helpers import SCENARIOS

from loadshare.bridge.scenario import load_scenario
from loadshare.tools.pytest_plugin import Motion, Sample, body_to_ned, free_port_block, isolated_scenario
from loadshare.tools.scenario_text import with_keys


def _sample(t, p, yaw=0.0):
    return Sample(t, p, (0.0, 0.0, 0.0), yaw, True, 0, None)


def test_port_blocks_of_parallel_processes_never_overlap():
    code = ("import json; from loadshare.tools.pytest_plugin import free_port_block; "
            "print(json.dumps([free_port_block(40, tcp=True) for _ in range(5)]))")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True) for _ in range(6)]
    bases = sorted(b for p in procs for b in json.loads(p.communicate(timeout=120)[0]))
    assert len(bases) == 30
    assert all(b2 - b1 >= 40 for b1, b2 in zip(bases, bases[1:], strict=False)), bases
    assert all(20000 <= b and b + 40 <= 32768 for b in bases)


def test_port_block_is_free_for_udp_and_tcp():
    base = free_port_block(8, tcp=True)
    for port in range(base, base + 8):
        for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
            s = socket.socket(socket.AF_INET, kind)
            s.bind(("127.0.0.1", port))
            s.close()


def test_isolated_copy_of_a_scenario_with_a_network_table_keeps_it_valid(tmp_path):
    src = SCENARIOS / "free-formation.toml"
    dst = isolated_scenario(src, tmp_path)
    doc = tomllib.loads(dst.read_text())
    net = doc["network"]
    assert net["dialect"] == tomllib.loads(src.read_text())["network"]["dialect"]
    assert net["gcs_port"] == 0 and net["local_base_port"] - net["offboard_base_port"] == 17
    assert doc["agent"] == tomllib.loads(src.read_text())["agent"]  # other tables untouched
    sc = load_scenario(dst)
    assert sc.network.offboard_base_port == net["offboard_base_port"]


def test_with_keys_replaces_adds_and_appends_tables():
    text = "# top\n[payload]\ninitial_attitude = [1.0,\n  0.0, 0.0, 0.0]  # q\nmass_kg = 8.0\n[control]\nkp = 1.0\n"
    out = with_keys(text, "payload", {"initial_attitude": "[0.5, 0.5, 0.5, 0.5]", "present": "false"})
    doc = tomllib.loads(out)
    assert doc["payload"] == {"initial_attitude": [0.5] * 4, "mass_kg": 8.0, "present": False}
    assert doc["control"] == {"kp": 1.0} and out.startswith("# top\n")
    assert tomllib.loads(with_keys(text, "network", {"gcs_port": "0"}))["network"] == {"gcs_port": 0}


def test_motion_says_what_was_expected_and_what_came():
    m = Motion(_sample(1.0, (0.0, 0.0, -10.0)), _sample(3.0, (0.0, 0.0, -10.0)), ("payload held: 1 of 8 vehicles active",))
    with pytest.raises(AssertionError) as exc:
        m.assert_velocity((1.0, 0.0, 0.0))
    msg = str(exc.value)
    assert "expected velocity N +1.00 E +0.00 D +0.00 m/s" in msg
    assert "moved N +0.000 E +0.000 D +0.000 m in 2.00 s of simulated time (t = 1.00 → 3.00 s)" in msg
    assert "payload held: 1 of 8 vehicles active" in msg
    m.assert_still()
    moved = Motion(_sample(1.0, (0.0, 0.0, -10.0)), _sample(3.0, (2.02, 0.0, -10.0)))
    moved.assert_velocity((1.0, 0.0, 0.0))
    with pytest.raises(AssertionError, match="stay within 0.02 m"):
        moved.assert_still()


def test_body_velocity_turns_with_the_heading_only():
    np.testing.assert_allclose(body_to_ned(1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(body_to_ned(1.0, 0.0, 0.0, math.pi / 2), (0.0, 1.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(body_to_ned(0.0, 1.0, 0.5, math.pi / 2), (-1.0, 0.0, 0.5), atol=1e-12)


CPU_TESTS = '''
import subprocess, sys

BURN = "import time\\nt = time.process_time()\\nwhile time.process_time() - t < 0.4: pass"


def test_burns_in_a_child():
    subprocess.run([sys.executable, "-c", "import time; time.sleep(0.3)" + chr(10) + BURN], check=True)


def test_burns_itself():
    exec(BURN)


def test_idle():
    pass
'''


def test_cpu_report_charges_each_test_its_own_and_its_processes_cpu(tmp_path):
    """``pytest --cpu-report=FILE``: one JSON line per test with the worker's CPU (self_s), its waited-for children's
    (children_s) and the processes it started; the summary lists the tests by CPU, of its own session only."""
    (tmp_path / "test_cpu.py").write_text(CPU_TESTS)
    report = tmp_path / "cpu.jsonl"
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider",
                           f"--cpu-report={report}", "test_cpu.py"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = {r["nodeid"].split("::")[1]: r for r in map(json.loads, report.read_text().splitlines())}
    assert set(rows) == {"test_burns_in_a_child", "test_burns_itself", "test_idle"}, rows
    child, own, idle = rows["test_burns_in_a_child"], rows["test_burns_itself"], rows["test_idle"]
    assert child["children_s"] >= 0.35 and child["self_s"] < 0.3, child
    assert child["starts"] == {"python -c": 1}, child
    assert own["self_s"] >= 0.35 and own["children_s"] == 0.0 and own["starts"] == {}, own
    assert idle["cpu_s"] < 0.1, idle
    lines = proc.stdout.splitlines()
    top = next(k for k, x in enumerate(lines) if x.startswith("cpu report")) + 2
    assert {x.split()[-1].split("::")[1] for x in lines[top:top + 2]} == {"test_burns_in_a_child", "test_burns_itself"}
    # a second session appends to the file; its summary counts its own tests only
    again = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider",
                            f"--cpu-report={report}", "test_cpu.py", "-k", "idle"], cwd=tmp_path, capture_output=True,
                           text=True, timeout=120)
    sessions = [json.loads(x)["session"] for x in report.read_text().splitlines()]
    assert len(sessions) == 4 and len(set(sessions)) == 2, sessions
    assert f"cpu report ({report}): 1 tests" in again.stdout, again.stdout
