"""Studies and the PSO on a real Dask cluster (a 2-worker LocalCluster, worker processes):
the same bits as in this process whatever the chunking, kernels loaded once per worker,
a worker of other code refused, and a worker killed mid-study replaced with every row
back once."""

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import yaml

from tuner.__main__ import main
from tuner.study import plan, run_study
from tuner.study_backend import DaskBackend, InProcess, RolloutResults, WorkerCodeMismatch, warm_up_chunk
from tuner.study_spec import load_spec
from tuner.study_worker import KernelWarmUp

pytestmark = pytest.mark.processes  # a Dask cluster's worker processes (make test-fast skips it)

REPO = Path(__file__).resolve().parent.parent
ROBUST = str(REPO / "ros2_ws" / "config" / "pso_robust_gains.yaml")
FIELDS = ("rmse", "rmsu", "cost_e", "cost_u", "cost", "diverged_at", "completed_fraction", "max_g")

STUDY = {"gains": {"paper": "paper", "robust": ROBUST}, "draws": 6, "seed": 11,
         "axes": {"I3z": {"uniform": [0.6, 1.4]}, "b": {"uniform": [0.7, 1.3]},
                  "command_delay": [0, 1], "rate_hz": [1000, 2000], "duration_s": 0.3}}


@pytest.fixture(scope="module")
def cluster():
    backend = DaskBackend.open("local:2")
    yield backend
    backend.close()


def write_spec(tmp_path, document, name="spec.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(document))
    return path


def same_results(a, b):
    return all(np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True) for f in FIELDS)


def test_the_cluster_is_two_worker_processes_with_kernels_loaded_before_any_task(cluster):
    pids = cluster.worker_pids()
    assert len(pids) == 2 and os.getpid() not in pids.values() and len(set(pids.values())) == 2
    assert cluster.threads == 2

    def kernels_loaded():
        from prosthesis_core.closed_loop import _run_batch
        return len(_run_batch.signatures)

    assert set(cluster.client.run(kernels_loaded).values()) == {1}  # by the plugin, once


def test_in_process_and_the_cluster_agree_to_the_last_bit(cluster, tmp_path):
    spec = load_spec(write_spec(tmp_path, STUDY))
    here = run_study(spec, InProcess(), chunk_rollouts=64)
    there = run_study(spec, cluster, chunk_rollouts=3)
    assert there.tasks > 2 * here.tasks
    assert here.results.diverged.any() and not here.results.diverged.all()
    assert same_results(here.results, there.results)


def test_the_cli_on_a_scheduler_address_writes_the_same_rows(cluster, tmp_path, capsys):
    spec = write_spec(tmp_path, STUDY)
    assert main(["study", str(spec), "--out", str(tmp_path / "here"), "--json"]) == 0
    address = cluster.cluster.scheduler_address
    assert main(["study", str(spec), "--out", str(tmp_path / "there"), "--json",
                 "--scheduler", address, "--chunk-size", "5"]) == 0
    summaries = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    rows = [(tmp_path / d / "rollouts.csv").read_bytes() for d in ("here", "there")]
    assert rows[0] == rows[1]
    assert summaries[1]["run"]["backend"] == address and summaries[1]["run"]["workers"] == 2
    for key in ("fraction_stable", "worst", "cost_percentiles", "groups"):
        assert summaries[0][key] == summaries[1][key]


OTHER_CODE = "0123456789abcdef-other"


@pytest.fixture
def forget_other_code_plugin(cluster):
    """A refused plugin stays registered with the scheduler (and would run on every worker
    that joins later): take it out again."""
    yield
    cluster.client.unregister_worker_plugin(f"prosthesis-kernels-{OTHER_CODE}")


def test_a_worker_running_other_code_is_refused(cluster, forget_other_code_plugin):
    with pytest.raises(WorkerCodeMismatch, match="install the same version"):
        cluster.client.register_plugin(KernelWarmUp(OTHER_CODE))
    from dataclasses import replace

    with pytest.raises(WorkerCodeMismatch, match="runs code"):
        cluster.run([replace(warm_up_chunk(), index=0, code=OTHER_CODE)])


def test_a_client_of_other_code_is_refused_before_any_rollout(cluster, tmp_path, capsys, monkeypatch,
                                                              forget_other_code_plugin):
    """The plugin compares the client's code digest with each worker's: here the client's
    stamp differs (as another version's would), so the study exits 2 and writes nothing."""
    import tuner.study_backend as backend_module

    monkeypatch.setattr(backend_module, "_CODE", OTHER_CODE)
    spec = write_spec(tmp_path, {"axes": {"scale": [0.9, 1.0], "duration_s": 0.05}})
    with pytest.raises(SystemExit) as info:
        main(["study", str(spec), "--out", str(tmp_path / "o"),
              "--scheduler", cluster.cluster.scheduler_address])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "WorkerCodeMismatch" in err and "install the same version" in err
    assert not (tmp_path / "o" / "rollouts.csv").exists()


def run_pso(argv, capsys):
    assert main(["pso", "--population", "4", "--iterations", "3", "--seed", "3", "--json", *argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_pso_on_the_cluster_gives_the_in_process_result(cluster, tmp_path, capsys):
    address = cluster.cluster.scheduler_address
    robust = ["--duration", "0.3", "--robust", "--robust-scales", "1.0,1.3", "--command-delay", "0,1"]
    here = run_pso([*robust, "--out", str(tmp_path / "a.yaml")], capsys)
    there = run_pso([*robust, "--scheduler", address, "--chunk-size", "3", "--out", str(tmp_path / "b.yaml")],
                    capsys)
    assert there["backend"] == address and there["workers"] is None
    for key in ("history", "gains", "best_per_scale", "rollouts", "diverged_rollouts"):
        assert here[key] == there[key], key
    assert 0 < here["diverged_rollouts"] < here["rollouts"]

    spec = write_spec(tmp_path, {"draws": 3, "seed": 2, "axes": {
        "I3z": {"uniform": [0.8, 1.2]}, "m2": {"uniform": [0.8, 1.2]}, "duration_s": 0.3}})
    for extra in ([], ["--quantile", "0.5"]):
        here = run_pso(["--scenarios", str(spec), *extra, "--out", str(tmp_path / "c.yaml")], capsys)
        there = run_pso(["--scenarios", str(spec), *extra, "--scheduler", address,
                         "--out", str(tmp_path / "d.yaml")], capsys)
        for key in ("history", "best_cost", "gains", "best_scenarios", "rollouts"):
            assert here[key] == there[key], (extra, key)
        assert here["rollouts"] == 4 * 3 * 3


def test_a_worker_killed_mid_study_is_replaced_and_every_row_comes_back_once(cluster, tmp_path):
    """Runs last in this module: it kills one of the module's worker processes."""
    spec = load_spec(write_spec(tmp_path, {"draws": 240, "seed": 4, "axes": {
        "I3z": {"uniform": [0.6, 1.4]}, "m3": {"uniform": [0.6, 1.4]}, "duration_s": 1.0}}))
    _, rollout_plan = plan(spec)
    chunks = rollout_plan.chunks(10)
    pids = cluster.worker_pids()
    killed = {}

    def kill_one_busy_worker(result):
        if killed:
            return
        busy = {addr: keys for addr, keys in cluster.client.processing().items() if keys}
        if not busy:  # between assignments: try at the next result
            return
        victim = sorted(busy)[0]
        killed.update(pid=pids[victim], chunks={int(str(k).rsplit("-", 1)[1]) for k in busy[victim]})
        os.kill(pids[victim], signal.SIGKILL)

    results = cluster.run(chunks, kill_one_busy_worker)
    assert killed and killed["chunks"], "a worker was killed while it held chunks"
    assert [r.index for r in results] == list(range(len(chunks)))
    for index in killed["chunks"]:  # rerun by Dask on a live worker
        assert results[index].pid != killed["pid"]
    there = RolloutResults.gather(rollout_plan.rollouts, chunks, results)  # every row once
    here = run_study(spec, InProcess(), chunk_rollouts=240)
    assert same_results(here.results, there)

    now = cluster.worker_pids()  # the nanny started a new worker, warmed by the plugin
    assert killed["pid"] not in now.values()
