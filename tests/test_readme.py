"""The README's "Using it on your own data" commands, each run exactly as written (bash, from a project-like
folder: `.venv` and `data/` linked to this checkout's, `../shared/data` linked to the real recordings).

A command that reads ../shared/data is skipped when the recordings are absent (and so is every later command
that reads what it would have written). Each command must exit 0 without a traceback and write what it
names (`--out`, the converted dataset). Slow (every command at full length: 356 s on the shared 2-core
machine, which would take the suite past 15 minutes), so it runs when FUSION_README_COMMANDS=1 is set and
skips, saying so, otherwise: `FUSION_README_COMMANDS=1 .venv/bin/python -m pytest tests/test_readme.py`.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
from pathlib import Path

import pytest

from conftest import ROOT, SHARED


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Using it on your own data", 1)[1]
    block = section.split("```sh", 1)[1].split("```", 1)[0]
    return [ln.strip() for ln in block.strip().splitlines() if ln.strip() and not ln.strip().startswith("#")]


def _outputs(tokens: list[str]) -> list[str]:
    """What a command writes: its --out, or the destination of convert / simulate."""
    outs = [tokens[i + 1] for i, t in enumerate(tokens[:-1]) if t in ("--out", "--save")]
    if len(tokens) > 1 and tokens[1] in ("convert", "simulate") and not outs:
        outs.append(tokens[4] if tokens[1] == "convert" else tokens[3])
    return outs


def test_readme_commands_are_listed():
    cmds = readme_commands()
    assert len(cmds) >= 12 and all(c.startswith(".venv/bin/fusion ") for c in cmds), cmds
    subs = {shlex.split(c, comments=True)[1] for c in cmds}
    assert {"convert", "validate", "info", "run", "compare", "plot", "simulate", "vo", "calibrate"} <= subs


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("FUSION_README_COMMANDS") != "1", reason="every README command at full length "
                    "takes about 6 minutes here: set FUSION_README_COMMANDS=1 to run them")
def test_readme_commands_run_as_written(tmp_path):
    proj = tmp_path / "project"
    proj.mkdir()
    (proj / ".venv").symlink_to(ROOT / ".venv")
    (proj / "data").symlink_to(ROOT / "data")
    (tmp_path / "shared").mkdir()
    have_shared = SHARED.is_dir()
    if have_shared:
        (tmp_path / "shared" / "data").symlink_to(SHARED)
    missing: set[str] = set()  # outputs of skipped commands
    ran, skipped = [], []
    for line in readme_commands():
        tokens = shlex.split(line, comments=True)
        needs = [t for t in tokens if t.startswith("../shared/data")]
        reads = [t for t in tokens if any(t == m or t.startswith(m + "/") for m in missing)]
        if (needs and not have_shared) or reads:
            skipped.append(line)
            missing.update(_outputs(tokens))
            continue
        r = subprocess.run(["bash", "-c", line], cwd=proj, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, f"{line}\n{r.stderr[-2000:]}"
        assert "Traceback" not in r.stderr, f"{line}\n{r.stderr[-2000:]}"
        for out in _outputs(tokens):
            assert (proj / out).exists(), f"{line}: {out} not written"
        ran.append(line)
    assert len(ran) >= 6, ran  # (without ../shared/data: kitti00, the simulations, the VO)
    if skipped:
        pytest.skip(f"ran {len(ran)} README commands; skipped {len(skipped)} that need ../shared/data "
                    f"({SHARED} absent): " + "; ".join(re.sub(r"\s+#.*", "", s) for s in skipped))
    # what the README promises of the runs
    m = (proj / "out" / "comma-compare" / "metrics.json").read_text()
    assert '"summary"' in m and '"best"' in m
    assert (proj / "out" / "comma.png").stat().st_size > 10_000
