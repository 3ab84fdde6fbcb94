"""bench/pcd_profile.py runs against the current PCD: its stage wrappers name methods that exist
(a renamed stage broke the GPU host's profile once), on warp's CPU device, with and without the
soft-split comparison."""
from __future__ import annotations

import pytest

pytest.importorskip("classmap.core.warp_mixture")
from classmap.bench import pcd_profile  # noqa: E402


def test_pcd_profile_times_every_stage_on_warp_cpu(tmp_path):
    out = tmp_path / "fit.md"
    assert pcd_profile.main(["--n", "3k", "--d", "3", "--device", "warp-cpu", "--out", str(out)]) == 0
    table = out.read_text()
    assert "| 3,000 |" in table and "soft splits" in table


def test_pcd_profile_compares_the_soft_splits(tmp_path, capsys):
    out = tmp_path / "compare.md"
    assert pcd_profile.main(["--n", "3k", "--d", "3", "--device", "warp-cpu", "--compare-soft-splits",
                             "--out", str(out)]) == 0
    text = out.read_text()
    assert "codes per wave" in text
    header = next(line for line in text.splitlines() if "largest rel. difference" in line)
    lines = text.splitlines()
    row = lines[lines.index(header) + 2]  # the 3k row under the header and its rule
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == "3,000" and int(cells[1]) > 0  # some waves were coded both ways
    assert float(cells[-1]) < 1e-9  # the kernel's mixture DLs are numpy's


def test_pcd_levels_times_every_chop_level_on_warp_cpu(tmp_path):
    import json

    from classmap.bench import pcd_levels

    out, js = tmp_path / "levels.md", tmp_path / "levels.json"
    assert pcd_levels.main(["--n", "3k", "--d", "3", "--device", "warp-cpu", "--out", str(out),
                            "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert res["levels"] and res["levels"][0][1] == 3000  # the root's level: every point
    assert "device levels" in out.read_text()
    from classmap.core.pcd import PCD
    assert PCD._grow_level_on_device.__name__ == "_grow_level_on_device"  # the wrapper was taken off
