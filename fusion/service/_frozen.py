"""Imported last by the estimators' forkserver (:func:`fusion.service.worker.context`): every object its
preloaded imports made is moved out of the garbage collector's reach (``gc.freeze``) before any estimator
process is forked from it. The processes then share those pages with the forkserver instead of copying each
one the first time a collection walks it, and no collection of theirs walks them (module docstring of
:mod:`fusion.service.worker`). Importing this anywhere else freezes that process's objects too: harmless for
what lives as long as the process, which is why only the forkserver imports it."""

import gc

gc.collect()
gc.freeze()
