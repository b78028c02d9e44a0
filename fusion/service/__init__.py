"""``fusion serve``: the factor-graph smoothing service (``docs/service.md``).

:mod:`fusion.service.app` (FastAPI + uvicorn: auth, sessions, the WebSocket stream, metrics),
:mod:`fusion.service.log` (the durable CRC log and its dataset folder), :mod:`fusion.service.worker` (one
estimator process per session), :mod:`fusion.service.records` (the wire form of the typed records).
The client is :mod:`fusion.client`.
"""
