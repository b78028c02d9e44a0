"""IMU + GNSS + camera trajectory estimation. See the README and docs/ for the conventions.

The public Python API (``docs/api.md``)::

    import fusion

    ds = fusion.read_dataset("out/sim")                  # a dataset folder
    cfg = fusion.load_config(None)                       # or a YAML file
    session = fusion.open_session("fixed-lag", cfg, ds)  # sensor metadata from the dataset
    for record in ds.records():                          # typed records in arrival order
        for estimate in session.push(record):
            ...                                          # estimate.t, .doc_state, .doc_cov, .health
    result = session.finish()                            # or: result = fusion.replay(ds.records(), session)
    result.write("out/sim-run")                          # exactly what `fusion run` writes
"""

__version__ = "0.1.0"

__all__ = ["Estimator", "load_config", "open_session", "read_dataset", "replay", "run_dataset"]


def __getattr__(name: str):  # the API's heavy modules load when first used, not at ``import fusion``
    if name == "read_dataset":
        from fusion.tools.dataset import read_dataset

        return read_dataset
    if name == "load_config":
        from fusion.config import load_config

        return load_config
    if name == "open_session":
        from fusion.estimation.session import open_session

        return open_session
    if name in ("replay", "run_dataset"):
        from fusion.tools import pipeline

        return getattr(pipeline, name)
    if name == "Estimator":
        from fusion.choices import Estimator

        return Estimator
    raise AttributeError(f"module 'fusion' has no attribute {name!r}")
