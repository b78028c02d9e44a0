"""Shared fixtures. Tests that need the real recordings in ../shared/data skip, saying so, when it is absent
(set FUSION_SHARED_DATA to point elsewhere)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# Property tests run the same examples on every run (CI must not pass or fail by chance); set
# FUSION_FUZZ_RANDOM=1 to draw new ones (`pytest --hypothesis-seed=N`), as an offline sweep does.
settings.register_profile("fixed", derandomize=True, print_blob=True)
settings.register_profile("random", derandomize=False, print_blob=True)
settings.load_profile("random" if os.environ.get("FUSION_FUZZ_RANDOM") else "fixed")

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FUSION_SHARED_DATA", ROOT.parent / "shared" / "data"))


def shared(*parts: str) -> Path:
    """Path inside ../shared/data, skipping the test (with the reason) when it is not there."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not found: {p} (../shared/data is absent; set FUSION_SHARED_DATA)")
    return p


@pytest.fixture(scope="session")
def kitti00_dataset(tmp_path_factory):
    """KITTI 00 from the gtsam wheel + the ground truth copied into data/, converted once per session."""
    from fusion.tools.dataset import write_dataset
    from fusion.tools.readers import kitti_gtsam

    out = tmp_path_factory.mktemp("kitti00") / "ds"
    write_dataset(kitti_gtsam.convert("default", ROOT / "data" / "kitti00_groundtruth"), out)
    return out


def evo_ape(t, p_ref, q_ref, p_est, q_est, align: bool = True, correct_scale: bool = True):
    """evo's translation APE statistics (the independent implementation users know), after its Umeyama
    alignment when ``align``; returns (statistics, reference, aligned estimate) as evo trajectories."""
    from evo.core import metrics as em
    from evo.core.trajectory import PoseTrajectory3D

    ref = PoseTrajectory3D(positions_xyz=p_ref, orientations_quat_wxyz=q_ref, timestamps=t)
    est = PoseTrajectory3D(positions_xyz=p_est, orientations_quat_wxyz=q_est, timestamps=t)
    if align:
        est.align(ref, correct_scale=correct_scale)
    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.get_all_statistics(), ref, est
