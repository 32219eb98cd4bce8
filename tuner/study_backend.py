"""Where rollouts run: in this process, or on a Dask cluster, with the same bits either way.

A study (or one PSO generation) is a set of rollouts, each a gain vector on a plant
(``LegParams.with_factors``) in a trial (rate, duration, command delay, gait). The
rollouts are cut into chunks that share their trial and controller structure, so each
chunk is one call of the core's batched closed loop (``simulate_batch``, once per
command delay). Every rollout of ``simulate_batch`` is independent of the others in
its batch, so a rollout's result does not depend on the chunk it is in, the chunk
size, or the machine's process that ran it: the study is the same to the last bit on
every backend (as long as the workers run the same code on the same kind of CPU:
numba compiles for the host processor).

Backends:
- ``InProcess``: the chunks one after the other in this process, each on all of
  numba's threads.
- ``DaskBackend``: one task per chunk on a Dask cluster (``local[:N]``: a
  ``LocalCluster`` of N single-threaded worker processes; an address: a running
  scheduler). A plugin loads the compiled kernels once on every worker that joins
  (not per task) and refuses a worker whose code differs from this process's. A
  worker lost mid-study is replaced and its tasks rerun by Dask; each chunk's result
  is taken once.
"""

from __future__ import annotations

import hashlib
import math
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numba
import numpy as np

from prosthesis_core.closed_loop import BatchResult, ClosedLoopSettings, simulate_batch
from prosthesis_core.controller import ControllerGains
from prosthesis_core.gait import GaitReference
from prosthesis_core.impedance import ImpedanceModel
from prosthesis_core.kernel_cache import source_digest
from prosthesis_core.params import FACTOR_FIELDS, LegParams
from prosthesis_core.stability import gait_positions, mass_matrices, worst_sampled_loop_gain

LOCAL_PREFIX = "local"
# ~0.6 s of work a task here: the per-task overhead is < 1 % of it, and the scheduler keeps
# ~300 workers busy (docs/studies.md, benchmarks/bench_study.py).
DEFAULT_CHUNK_ROLLOUTS = 64


def code_digest() -> str:
    """The core's source and the worker side's: what a worker must run to give the same bits."""
    here = Path(__file__).resolve().parent
    own = hashlib.sha256()
    for name in ("study_backend.py", "study_worker.py"):
        own.update((here / name).read_bytes())
    return f"{source_digest()}-{own.hexdigest()[:16]}"


_CODE = code_digest()
# numba's default threading layer must not be entered from two threads at once; a Dask
# worker with several threads runs its chunks one at a time, each on all its threads.
_KERNEL_LOCK = threading.Lock()


@dataclass(frozen=True)
class Chunk:
    """Rollouts that share a trial and a controller structure: rows × delays."""

    index: int
    ids: np.ndarray  # (rows, delays) rollout ids, where each result goes
    settings: ClosedLoopSettings  # command_delay unused: ``delays`` below
    delays: tuple[int, ...]
    gait: GaitReference
    impedance: ImpedanceModel
    phi: tuple[float, float, float]
    adaptation_bound: float  # ControllerGains.adaptation_bound, 0: the paper's law
    gains: np.ndarray  # (rows, 14), PSO order
    factors: np.ndarray  # (rows, len(FACTOR_FIELDS)): the plant is leg.with_factors(row)
    margins: bool  # compute the sampled-data margin max G per row
    leg: LegParams = field(default_factory=LegParams)  # what the controller knows
    code: str = _CODE

    @property
    def rollouts(self) -> int:
        return self.ids.size


@dataclass(frozen=True)
class ChunkResult:
    index: int
    batches: tuple[BatchResult, ...]  # one per delay, rows in chunk order
    max_g: np.ndarray | None  # (rows,) largest G along the gait; stable sampling needs < 2
    host: str
    pid: int
    seconds: float  # compute time on the worker

    @property
    def rollouts(self) -> int:
        return sum(len(b.tables) for b in self.batches)


class ClusterError(RuntimeError):
    """The cluster could not run the rollouts (a task failed, a worker died too often,
    the scheduler went away); the message says what."""


class WorkerCodeMismatch(ClusterError):
    """A worker runs other code than the client: its results would not be the same."""


def run_chunk(chunk: Chunk) -> ChunkResult:
    """One chunk on numba's current thread count: a pure function of the chunk."""
    if chunk.code != _CODE:
        raise WorkerCodeMismatch(
            f"worker {socket.gethostname()} (pid {os.getpid()}) runs code {_CODE}, the client "
            f"{chunk.code}: install the same version of the stack on every worker")
    start = time.perf_counter()
    plants = [chunk.leg.with_factors(dict(zip(FACTOR_FIELDS, row, strict=True))) for row in chunk.factors]
    # Rollouts that diverge stop early; hand them out one at a time so no thread idles.
    with _KERNEL_LOCK, numba.parallel_chunksize(1):
        batches = tuple(
            simulate_batch(chunk.gains, settings=replace(chunk.settings, command_delay=d),
                           gait=chunk.gait, phi=chunk.phi, adaptation_bound=chunk.adaptation_bound,
                           leg=chunk.leg, impedance=chunk.impedance,
                           plants=plants)
            for d in chunk.delays)
    max_g = None
    if chunk.margins:
        positions = gait_positions(chunk.gait)
        model_mass = mass_matrices(chunk.leg, positions)  # M̂ once for every row
        max_g = np.array([worst_sampled_loop_gain(ControllerGains.from_vector(g, phi=chunk.phi), plant,
                                                  chunk.leg, positions, chunk.settings.period_s, model_mass)
                          for g, plant in zip(chunk.gains, plants, strict=True)])
    return ChunkResult(chunk.index, batches, max_g, socket.gethostname(), os.getpid(),
                       time.perf_counter() - start)


def warm_up_chunk() -> Chunk:
    """One rollout of one sample: loads (or compiles) every kernel a chunk calls."""
    from prosthesis_core.controller import PAPER_GAINS
    from prosthesis_core.gait import load_gait

    return Chunk(-1, np.zeros((1, 1), dtype=np.int64), ClosedLoopSettings(duration_s=0.001), (0,),
                 load_gait(), ImpedanceModel(), PAPER_GAINS.phi, PAPER_GAINS.adaptation_bound,
                 PAPER_GAINS.as_vector()[None, :],
                 np.ones((1, len(FACTOR_FIELDS))), True)


@dataclass
class RunStats:
    """What a backend measured over its runs (for the study's summary and the benchmark)."""

    tasks: int = 0
    rollouts: int = 0
    compute_s: float = 0.0  # sum of the chunks' compute time on their workers
    wall_s: float = 0.0  # from submission to the last result

    def add(self, result: ChunkResult) -> None:
        self.tasks += 1
        self.rollouts += result.rollouts
        self.compute_s += result.seconds


class InProcess:
    """The chunks one after another in this process (the embedded default)."""

    name = "in-process"

    def __init__(self) -> None:
        self.stats = RunStats()

    @property
    def workers(self) -> int:
        return 1

    @property
    def threads(self) -> int:
        return numba.get_num_threads()

    def run(self, chunks: Sequence[Chunk],
            on_result: Callable[[ChunkResult], None] | None = None) -> list[ChunkResult]:
        start = time.perf_counter()
        results = []
        for chunk in chunks:
            result = run_chunk(chunk)
            self.stats.add(result)
            results.append(result)
            if on_result is not None:
                on_result(result)
        self.stats.wall_s += time.perf_counter() - start
        return results

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def parse_scheduler(text: str) -> tuple[str, int | None]:
    """'local' / 'local:N' -> ('local', N or None); anything else is a scheduler address.

    Raises ValueError naming what is wrong (the CLI turns it into exit 2).
    """
    if text == LOCAL_PREFIX or text.startswith(LOCAL_PREFIX + ":"):
        if text == LOCAL_PREFIX:
            return LOCAL_PREFIX, None
        count = text[len(LOCAL_PREFIX) + 1:]
        if not count.isdigit() or int(count) < 1:
            raise ValueError(f"{text!r}: local:N needs a whole number of workers >= 1")
        return LOCAL_PREFIX, int(count)
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text
    host, colon, port = rest.rpartition(":")
    if scheme not in ("tcp", "tls", "inproc", "ucx", "ws", "wss") or not colon or not host \
            or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{text!r} is not local, local:N or a scheduler address "
                         "(tcp://HOST:PORT, HOST:PORT, tls://HOST:PORT)")
    return f"{scheme}://{rest}", None


class DaskBackend:
    """One task per chunk on a Dask cluster; results in chunk order, each taken once."""

    def __init__(self, client, cluster=None, name: str = "dask") -> None:
        self.client, self.cluster, self.name = client, cluster, name
        self.stats = RunStats()
        self.warm_up_s = 0.0
        from .study_worker import KernelWarmUp

        start = time.perf_counter()
        try:
            client.register_plugin(KernelWarmUp(_CODE))
        except BaseException:  # a refused worker: leave nothing connected behind
            self.close()
            raise
        self.warm_up_s = time.perf_counter() - start

    @classmethod
    def open(cls, scheduler: str) -> DaskBackend:
        """'local', 'local:N' or an address (see ``parse_scheduler``); an address that does not
        answer within Dask's connect timeout (``distributed.comm.timeouts.connect``, 30 s)
        raises OSError."""
        from distributed import Client, LocalCluster

        target, count = parse_scheduler(scheduler)
        if target == LOCAL_PREFIX:
            workers = count or os.cpu_count() or 1
            # One numba thread per worker process: N workers use N cores.
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=":0", silence_logs=40)
            client = Client(cluster)
            return cls(client, cluster, f"local:{workers}")
        client = Client(target)
        return cls(client, None, target)

    @property
    def workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    @property
    def threads(self) -> int:
        return sum(self.client.nthreads().values())

    def worker_pids(self) -> dict[str, int]:
        return self.client.run(os.getpid)

    def run(self, chunks: Sequence[Chunk],
            on_result: Callable[[ChunkResult], None] | None = None) -> list[ChunkResult]:
        from distributed import as_completed

        from .study_worker import run_on_worker

        start = time.perf_counter()
        token = uuid.uuid4().hex[:12]
        futures = self.client.map(run_on_worker, list(chunks),
                                  key=[f"prosthesis-rollouts-{token}-{c.index}" for c in chunks],
                                  pure=False)
        results: dict[int, ChunkResult] = {}
        try:
            for future, result in as_completed(futures, with_results=True):
                future.release()
                results[result.index] = result
                self.stats.add(result)
                if on_result is not None:
                    on_result(result)
        except ClusterError:
            self.client.cancel(futures)
            raise
        except Exception as exc:  # KilledWorker, a lost scheduler, …: say so, no traceback
            self.client.cancel(futures)
            raise ClusterError(f"the cluster failed: {type(exc).__name__}: {exc}") from exc
        except BaseException:  # Ctrl-C: stop the cluster's work too
            self.client.cancel(futures)
            raise
        self.stats.wall_s += time.perf_counter() - start
        missing = [c.index for c in chunks if c.index not in results]
        if missing:  # as_completed yields every future once; this cannot happen silently
            raise RuntimeError(f"chunks {missing[:10]} never came back")
        return [results[c.index] for c in chunks]

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_backend(scheduler: str | None):
    """No scheduler: in-process; else a DaskBackend (see ``parse_scheduler``)."""
    return InProcess() if scheduler is None else DaskBackend.open(scheduler)


# --- from rollouts to chunks ------------------------------------------------------------


@dataclass(frozen=True)
class RolloutPlan:
    """Every gain vector (G) on every scenario (S): rollout id = g × S + scenario.

    ``plant_rows`` (m, d): scenario ids that differ only in their command delay, one row
    per plant and one column per delay, so a chunk runs each plant at each delay and its
    margin (which does not depend on the delay) is computed once. ``family`` groups the
    gain vectors that share an impedance model, boundary layer and adaptation bound.
    """

    gains: np.ndarray  # (G, 14)
    family: np.ndarray  # (G,) index into families
    families: tuple[tuple[ImpedanceModel, tuple[float, float, float], float], ...]  # (impedance, φ, bound)
    scenarios: int  # S
    plant_rows: np.ndarray  # (m, d) scenario ids
    factors: np.ndarray  # (S, len(FACTOR_FIELDS)) plant factors of each scenario
    command_delay: np.ndarray  # (S,)
    rate_hz: np.ndarray  # (S,)
    duration_s: np.ndarray  # (S,)
    gait: np.ndarray  # (S,) index into gaits
    gaits: tuple[GaitReference, ...]
    base_settings: ClosedLoopSettings  # substeps, x0, effort bounds …
    margins: bool

    @property
    def rollouts(self) -> int:
        return self.gains.shape[0] * self.scenarios

    def chunks(self, chunk_rollouts: int = DEFAULT_CHUNK_ROLLOUTS) -> list[Chunk]:
        if chunk_rollouts < 1:
            raise ValueError(f"chunk size must be >= 1 rollout, got {chunk_rollouts}")
        n_gains, (m, d) = self.gains.shape[0], self.plant_rows.shape
        first = self.plant_rows[:, 0]
        delays = self.command_delay[self.plant_rows]  # (m, d)
        # Group (gain vector, plant row) pairs by everything a batch shares.
        g_index = np.repeat(np.arange(n_gains), m)
        p_index = np.tile(np.arange(m), n_gains)
        keys = [self.family[g_index], self.rate_hz[first][p_index], self.duration_s[first][p_index],
                self.gait[first][p_index]] + [delays[p_index, j] for j in range(d)]
        order = np.lexsort(keys[::-1])  # stable: within a group, in rollout order
        stacked = np.stack([np.asarray(k, dtype=np.float64) for k in keys], axis=1)[order]
        boundaries = np.flatnonzero(np.any(np.diff(stacked, axis=0) != 0, axis=1)) + 1
        rows_per_chunk = max(1, math.ceil(chunk_rollouts / d))
        chunks: list[Chunk] = []
        for group in np.split(order, boundaries):
            g0, p0 = g_index[group[0]], p_index[group[0]]
            scenario = self.plant_rows[p0, 0]
            impedance, phi, adaptation_bound = self.families[self.family[g0]]
            settings = replace(self.base_settings, rate_hz=float(self.rate_hz[scenario]),
                               duration_s=float(self.duration_s[scenario]), command_delay=0)
            for start in range(0, len(group), rows_per_chunk):
                part = group[start:start + rows_per_chunk]
                g, p = g_index[part], p_index[part]
                ids = g[:, None] * self.scenarios + self.plant_rows[p]
                chunks.append(Chunk(len(chunks), ids, settings, tuple(int(x) for x in delays[p0]),
                                    self.gaits[self.gait[scenario]], impedance, phi, adaptation_bound,
                                    self.gains[g], self.factors[self.plant_rows[p, 0]], self.margins))
        return chunks

    def run(self, backend, chunk_rollouts: int = DEFAULT_CHUNK_ROLLOUTS,
            on_result: Callable[[ChunkResult], None] | None = None) -> RolloutResults:
        """Every rollout on ``backend`` (InProcess or DaskBackend), in rollout-id order."""
        chunks = self.chunks(chunk_rollouts)
        return RolloutResults.gather(self.rollouts, chunks, backend.run(chunks, on_result))


@dataclass(frozen=True)
class RolloutResults:
    """Per-rollout results in rollout-id order."""

    rmse: np.ndarray  # (n, 6)
    rmsu: np.ndarray  # (n, 3)
    cost_e: np.ndarray
    cost_u: np.ndarray
    cost: np.ndarray
    diverged_at: np.ndarray  # s, NaN where stable
    completed_fraction: np.ndarray
    max_g: np.ndarray  # NaN where not computed

    @property
    def diverged(self) -> np.ndarray:
        return ~np.isnan(self.diverged_at)

    @classmethod
    def gather(cls, n: int, chunks: Sequence[Chunk], results: Sequence[ChunkResult]) -> RolloutResults:
        out = cls(*(np.full(shape, np.nan) for shape in ((n, 6), (n, 3), n, n, n, n, n, n)))
        seen = np.zeros(n, dtype=np.int64)
        for chunk, result in zip(chunks, results, strict=True):
            for j, batch in enumerate(result.batches):
                ids = chunk.ids[:, j]
                seen[ids] += 1
                out.rmse[ids] = [t.rmse for t in batch.tables]
                out.rmsu[ids] = [t.rmsu for t in batch.tables]
                out.cost_e[ids] = [t.cost_e for t in batch.tables]
                out.cost_u[ids] = [t.cost_u for t in batch.tables]
                out.cost[ids] = batch.cost
                out.diverged_at[ids] = batch.diverged_at
                out.completed_fraction[ids] = batch.completed_fraction
                if result.max_g is not None:
                    out.max_g[ids] = result.max_g
        if not np.all(seen == 1):
            bad = np.flatnonzero(seen != 1)
            raise RuntimeError(f"rollouts {bad[:10].tolist()} came back {seen[bad[:10]].tolist()} times")
        return out
