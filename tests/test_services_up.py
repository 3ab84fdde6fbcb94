"""`classmap up` end to end: real router, map, policy and worker processes on 127.0.0.1."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

CLI = [sys.executable, "-m", "classmap.services.cli"]
PNG = b"\x89PNG\r\n\x1a\n"


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_up_two_workers_learns_and_reports(tmp_path):
    report = tmp_path / "report"
    # 40 s: on two loaded cores the first refit can take most of 20 s
    proc = subprocess.run(CLI + ["up", "--workers", "2", "--duration", "40", "--report", str(report),
                                 "--refit-every", "2"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "transitions sent" in proc.stdout and "lost 0" in proc.stdout
    data = json.loads((report / "report.json").read_text())
    assert data["transitions_sent"] == data["transitions_applied"] > 0
    assert data["transitions_lost"] == 0 and data["rejected"] == 0
    assert set(data["per_worker"]) == {"worker-0", "worker-1"}
    for name, w in data["per_worker"].items():
        assert w["sent"] == w["applied"] > 0 and w["lost"] == 0
        assert w["decisions"] > w["random_decisions"], f"{name} was never driven by the policy"
    # it learned something: contexts were found (more than one for some action) and episodes ended
    assert data["refits"] >= 1 and data["map_version"] >= 1
    assert max(data["contexts_per_action"]) > 1
    assert data["episodes"] > 0 and len(data["learning_curve"]) > 0
    for png in ("learning_curve.png", "contexts.png"):
        assert (report / png).read_bytes()[:8] == PNG
    assert (report / "summary.txt").read_text().startswith("classmap up:")
    assert (report / "checkpoint" / "default.map.ckpt").stat().st_size > 0


def test_up_stops_cleanly_on_ctrl_c(tmp_path):
    report = tmp_path / "report"
    proc = subprocess.Popen(CLI + ["up", "--workers", "1", "--report", str(report)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    deadline = time.monotonic() + 120
    try:
        for line in proc.stdout:  # wait until transitions are flowing
            lines.append(line)
            if "applied" in line and "applied         0" not in line and line.startswith("["):
                break
            if time.monotonic() > deadline:
                pytest.fail("no progress line with transitions: " + "".join(lines[-20:]))
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, "".join(lines[-10:]) + out[-2000:]
    assert "lost 0" in out
    data = json.loads((report / "report.json").read_text())
    assert set(data["pids"]) == {"router", "map", "policy", "worker-0"}
    assert not [name for name, pid in data["pids"].items() if _alive(pid)]
    assert data["transitions_sent"] == data["transitions_applied"] > 0
    # every service process wrote its log and is gone
    assert {"router.log", "map.log", "policy.log", "worker-0.log"} <= set(os.listdir(report / "logs"))


def test_bad_class_settings_are_refused_at_start(tmp_path):
    """A bad --class-param stops `classmap up` and `classmap policy` before anything starts, with the
    reason; a count policy refuses class settings."""
    for argv, reason in ((["up", "--class-param", "no_such_setting=1"], "no_such_setting"),
                         (["up", "--class-param", "state_dims=[-1]"], "state_dims"),
                         (["up", "--class-param", "novelty"], "NAME=VALUE"),
                         (["up", "--policy", "counts", "--class-param", "novelty=0.5"], "--policy class"),
                         (["policy", "--connect", "tcp/127.0.0.1:9", "--class-param", "planner_metric=\"far\""],
                          "planner_metric")):
        proc = subprocess.run(CLI + argv + (["--report", str(tmp_path / "r")] if argv[0] == "up" else []),
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, (argv, proc.stdout, proc.stderr)
        assert reason in proc.stdout + proc.stderr, (argv, proc.stderr)
    assert not (tmp_path / "r").exists()  # nothing was started, no report folder
