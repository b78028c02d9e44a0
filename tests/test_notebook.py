"""docs/walkthrough.ipynb: every code cell executed in order (as a kernel would), in a scratch folder."""

from __future__ import annotations

import json
import os
import re

from conftest import ROOT


def test_walkthrough_notebook_runs(tmp_path, capsys):
    nb = json.loads((ROOT / "docs" / "walkthrough.ipynb").read_text(encoding="utf-8"))
    assert nb["nbformat"] == 4
    code = ["".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code"]
    assert len(code) >= 4
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        scope: dict = {}
        for k, src in enumerate(code):
            exec(compile(src, f"walkthrough.ipynb cell {k}", "exec"), scope)
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out
    assert (tmp_path / "out" / "walkthrough" / "errors.png").stat().st_size > 10_000
    m = re.search(r"best: (\S+), ([0-9.]+)x better than the EKF", out)
    assert m, out
    assert m.group(1) != "ekf" and float(m.group(2)) > 1.5  # the smoother beats the EKF through a 10 s outage
    assert "DEAD_RECKONING" in out  # the outage shows in the health
