"""The estimators by name (no IO). Each runs as a session: :func:`fusion.estimation.session.open_session`."""

from fusion.choices import Estimator

__all__ = ["Estimator"]
