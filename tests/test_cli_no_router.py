"""`classmap status` and `classmap query` against an endpoint where no router listens (127.0.0.1,
a port just found free): exit code 1 and a message naming the endpoint, within their timeout."""
import subprocess
import sys

import pytest

from classmap.services.up import free_endpoint


@pytest.mark.parametrize("command", [["status"], ["query", "stats"]])
def test_a_dead_router_is_reported_not_raised(command):
    endpoint = free_endpoint()
    proc = subprocess.run([sys.executable, "-m", "classmap.services.cli", *command, "--connect", endpoint,
                           "--timeout", "2"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert f"cannot reach a router at {endpoint}" in proc.stderr
    assert "Traceback" not in proc.stderr
