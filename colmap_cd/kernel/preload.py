"""What the stages' pool workers load on their first work unit (numba and its compiled loops:
align's descriptor matching and detect's Felzenszwalb), loaded once into the process that forks
them.

A worker that loads them itself pays about 1 s of its first unit, and every stage's pool pays
it again, batch after batch. Loaded once in the driver, every worker forked after it inherits
them. ``run`` (and so ``watch``) loads them on a thread while the queries' SIFT is extracted
(COLMAP's threads, without the GIL); the local executor waits for that thread before it forks,
as a fork in the middle of an import would hand the workers a held import lock.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

log = logging.getLogger(__name__)

_thread: threading.Thread | None = None
_lock = threading.Lock()


def preload_worker_code() -> None:
    """Import the workers' lazy imports and run each compiled loop once, on a tiny input of the
    dtypes and layouts the stages pass (numba compiles or loads one signature at a time)."""
    from colmap_cd.kernel.matching import mutual_ratio_matches
    from colmap_cd.kernel.segmentation.visual import segmentations_at

    descriptors = np.arange(4 * 128, dtype=np.uint8).reshape(4, 128)
    mutual_ratio_matches(descriptors, descriptors[::-1].copy())
    segmentations_at(np.arange(16 * 16 * 3, dtype=np.uint8).reshape(16, 16, 3), (20,), 0.8)


def _preload_or_leave_it() -> None:
    try:
        preload_worker_code()
    except Exception as e:  # noqa: BLE001 -- the workers then load it themselves, and report
        log.debug("preloading the workers' code failed: %s", e)


def preload_in_background() -> None:
    """Start preload_worker_code on a thread of this process (once; a no-op after)."""
    global _thread
    with _lock:
        if _thread is None:
            _thread = threading.Thread(target=_preload_or_leave_it, name="preload", daemon=True)
            _thread.start()


def wait_for_preload() -> None:
    """Return once no preload thread is running (call before forking)."""
    with _lock:
        thread = _thread
    if thread is not None:
        thread.join()
