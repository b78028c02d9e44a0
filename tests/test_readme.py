"""The README's "Using it on your own data" commands, each run exactly as written (bash, from a project-like
folder: `.venv` and `data/` linked to this checkout's, `../shared/data` linked to the real recordings).

The commands form independent chains (a command joins the chain of every earlier command whose output it
reads: `validate out/comma` follows `convert ... out/comma`); the chains run two at a time (the machine
has two cores), each in the README's order. A command that reads ../shared/data is skipped when the
recordings are absent (and so is every later command that reads what it would have written). Each
command must exit 0 without a traceback and write what it names (`--out`, the converted dataset).

Default-on. The README's commands were made cheaper (the simulated drive 120 s instead of 600 s, the
camera drive at 10 fps instead of 30: 300 frames to render and track instead of 900) and the chains run
two at a time; the longest chain is comma2k19's (convert, validate, info, two runs, the four-estimator
comparison, the plot), then KITTI 00's isam2 run over 470 s. Measured on the shared 2-core machine at a
load average of 14-28 (other sessions' suites running): 495 s alone, 387 s inside the full suite
(`pytest --durations`); the same commands one by one before these changes took about 660 s at a load of ~18 (the 30 fps camera simulation alone
202 s). The two-minute aim on two idle cores could not be measured here. `-m "not slow"` deselects it.
"""

from __future__ import annotations

import re
import shlex
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from conftest import ROOT, SHARED


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Using it on your own data", 1)[1]
    block = section.split("```sh", 1)[1].split("```", 1)[0]
    return [ln.strip() for ln in block.strip().splitlines() if ln.strip() and not ln.strip().startswith("#")]


def _outputs(tokens: list[str]) -> list[str]:
    """What a command writes: its --out, or the destination of convert / simulate / assemble."""
    outs = [tokens[i + 1] for i, t in enumerate(tokens[:-1]) if t in ("--out", "--save")]
    if len(tokens) > 1 and tokens[1] in ("convert", "simulate", "assemble") and not outs:
        outs.append({"convert": tokens[4] if len(tokens) > 4 else "", "simulate": tokens[3] if len(tokens) > 3 else "",
                     "assemble": tokens[2] if len(tokens) > 2 else ""}[tokens[1]])
    return outs


def _reads(tokens: list[str], written: set[str]) -> set[str]:
    return {m for t in tokens for m in written if t == m or t.startswith(m + "/")}


def chains(cmds: list[str]) -> list[list[str]]:
    """The commands grouped by what they read of each other's outputs, each group in the README's order."""
    owner: dict[str, int] = {}  # output -> chain
    groups: list[list[int]] = []
    for i, line in enumerate(cmds):
        tokens = shlex.split(line, comments=True)
        deps = sorted({owner[o] for o in _reads(tokens, set(owner))})
        if deps:
            g = deps[0]
            for other in deps[1:]:  # (a command reading two chains joins them)
                groups[g] += groups[other]
                groups[other] = []
                for o, c in owner.items():
                    if c == other:
                        owner[o] = g
        else:
            g = len(groups)
            groups.append([])
        groups[g].append(i)
        for o in _outputs(tokens):
            owner[o] = g
    return [[cmds[i] for i in sorted(g)] for g in groups if g]


def test_readme_commands_are_listed():
    cmds = readme_commands()
    assert len(cmds) >= 12 and all(c.startswith(".venv/bin/fusion ") for c in cmds), cmds
    subs = {shlex.split(c, comments=True)[1] for c in cmds}
    assert {"convert", "validate", "info", "run", "compare", "plot", "simulate", "vo", "calibrate",
            "assemble"} <= subs
    groups = chains(cmds)
    assert sorted(c for g in groups for c in g) == sorted(cmds)
    comma = next(g for g in groups if any("out/comma-compare" in c for c in g))
    assert len(comma) == 7 and comma[0].startswith(".venv/bin/fusion convert comma2k19")
    assert any(len(g) == 3 and "simcam" in g[0] for g in groups)


def _run_chain(chain: list[str], proj: Path, have_shared: bool) -> tuple[list[str], list[str], list[str]]:
    """``(ran, skipped, failures)`` of one chain, in order; a failure ends the chain."""
    missing: set[str] = set()  # outputs of skipped commands
    ran, skipped = [], []
    for line in chain:
        tokens = shlex.split(line, comments=True)
        needs = [t for t in tokens if t.startswith("../shared/data")]
        if (needs and not have_shared) or _reads(tokens, missing):
            skipped.append(line)
            missing.update(_outputs(tokens))
            continue
        r = subprocess.run(["bash", "-c", line], cwd=proj, capture_output=True, text=True, timeout=900)
        if r.returncode != 0 or "Traceback" in r.stderr:
            return ran, skipped, [f"{line}\nexit {r.returncode}\n{r.stderr[-2000:]}"]
        absent = [o for o in _outputs(tokens) if not (proj / o).exists()]
        if absent:
            return ran, skipped, [f"{line}: {', '.join(absent)} not written"]
        ran.append(line)
    return ran, skipped, []


@pytest.mark.slow
def test_readme_commands_run_as_written(tmp_path):
    proj = tmp_path / "project"
    proj.mkdir()
    (proj / ".venv").symlink_to(ROOT / ".venv")
    (proj / "data").symlink_to(ROOT / "data")
    (tmp_path / "shared").mkdir()
    have_shared = SHARED.is_dir()
    if have_shared:
        (tmp_path / "shared" / "data").symlink_to(SHARED)
    groups = sorted(chains(readme_commands()), key=len, reverse=True)  # the long chains first
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda g: _run_chain(g, proj, have_shared), groups))
    failures = [f for _, _, fs in results for f in fs]
    assert not failures, "\n\n".join(failures)
    ran = [c for r, _, _ in results for c in r]
    skipped = [c for _, s, _ in results for c in s]
    assert len(ran) >= 6, ran  # (without ../shared/data: kitti00, the simulations, the VO)
    if skipped:
        pytest.skip(f"ran {len(ran)} README commands; skipped {len(skipped)} that need ../shared/data "
                    f"({SHARED} absent): " + "; ".join(re.sub(r"\s+#.*", "", s) for s in skipped))
    # what the README promises of the runs
    m = (proj / "out" / "comma-compare" / "metrics.json").read_text()
    assert '"summary"' in m and '"best"' in m
    assert (proj / "out" / "comma.png").stat().st_size > 10_000
    assert (proj / "out" / "4seasons" / "ground_truth.tum").is_file()
    assert '"vo_measurements": 0' not in (proj / "out" / "simcam-isam2" / "run.json").read_text()
