"""What runs on a Dask worker for ``tuner.study_backend``: the task and the per-worker set-up.

Kept apart from the client side so that the task and the plugin are pickled by
reference: the worker runs its own installed code, and the plugin compares that
code's digest with the client's.
"""

from __future__ import annotations

import asyncio

import numba
from distributed import get_worker
from distributed.diagnostics.plugin import WorkerPlugin

from . import study_backend


def run_on_worker(chunk: study_backend.Chunk) -> study_backend.ChunkResult:
    """A Dask task: the chunk on this worker's share of the cores."""
    threads = max(1, min(get_worker().state.nthreads, numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(threads)  # numba's thread count belongs to the calling thread
    return study_backend.run_chunk(chunk)


class KernelWarmUp(WorkerPlugin):
    """On every worker that joins, once: check its code, load the compiled kernels."""

    idempotent = True

    def __init__(self, expected_code: str) -> None:
        self.expected_code = expected_code
        self.name = f"prosthesis-kernels-{expected_code}"

    async def setup(self, worker) -> None:
        if self.expected_code != study_backend.code_digest():
            raise study_backend.WorkerCodeMismatch(
                f"worker {worker.address} runs code {study_backend.code_digest()}, the client "
                f"{self.expected_code}: install the same version of the stack on every worker")
        # Off the worker's event loop: a first compile takes a while.
        await asyncio.to_thread(study_backend.run_chunk, study_backend.warm_up_chunk())
