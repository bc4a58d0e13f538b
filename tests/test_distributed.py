"""Runs on Dask: the cluster's counts and fronts against the single process.

Oracles: :func:`allocator.synthesis.montecarlo.simulate` (one process, the same seed) for
the Monte Carlo count, with and without a worker killed mid-run; the in-process
:func:`allocator.allocation.pareto_front` for the costs of the front.
"""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

import allocator
from allocator import distributed
from allocator.allocation import design, pareto_front
from allocator.cli import main
from allocator.distributed import cluster, tasks
from allocator.errors import AllocatorError
from allocator.model.loader import machine_from_dict
from allocator.synthesis import montecarlo
from tests.conftest import parsed_model
from tests.test_ndim import model_text

POSE = {"x": 0.0, "y": 250.0, "z": -200.0}


@pytest.fixture(scope="module")
def vmc() -> allocator.Machine:
    return allocator.load_model("vmc_3axis")


def test_chunk_plans_cover_every_block_exactly() -> None:
    block = montecarlo.PROGRESS_BLOCK
    for samples, per in [(1, 1), (10, 3), (block, block), (block + 5, block // 3), (3 * block - 1, 1 << 20)]:
        plan = tasks.plan_chunks(samples, per)
        assert sum(stop - start for _, _, start, stop in plan) == samples
        for b, length, start, stop in plan:
            assert length == min(block, samples - b * block) and 0 <= start < stop <= length
            assert stop - start <= per
        # Consecutive, no gaps, no overlaps, block by block.
        flat = [(b * block + start, b * block + stop) for b, _, start, stop in plan]
        assert all(flat[i][1] == flat[i + 1][0] for i in range(len(flat) - 1)) and flat[0][0] == 0


def test_in_process_chunks_equal_the_single_process_count(vmc) -> None:
    # Two blocks, split unevenly: sub-block draws from the counter-based stream, and a
    # whole (short) last block counted by the kernel's own loop.
    samples = montecarlo.PROGRESS_BLOCK + 300_000
    ref = montecarlo.simulate(vmc, "standard", station=1, pose=POSE, radius=0.04, samples=samples, seed=9)
    est, info = tasks.simulate_mc(vmc, "standard", station=1, pose=POSE, radius=0.04, samples=samples, seed=9,
                                  task_samples=1_500_000, progress=False)
    assert info["tasks"] == 4 and info["scheduler"] == "in-process"
    assert est.hits == ref.hits and est.p == ref.p and est.ci == ref.ci
    assert 0 < ref.hits < samples


def test_two_worker_cluster_gives_the_single_process_count(vmc, dask_client) -> None:
    ref = montecarlo.simulate(vmc, "standard", station=1, pose=POSE, radius=0.04, samples=900_000, seed=4)
    est, info = distributed.simulate_mc(vmc, "standard", station=1, pose=POSE, radius=0.04, samples=900_000,
                                        seed=4, client=dask_client, task_samples=100_000, progress=False)
    assert info["workers"] == 2 and info["tasks"] == 9
    assert est.hits == ref.hits and 0 < ref.hits < 900_000


def test_a_worker_killed_mid_run_gives_the_same_count(vmc, dask_client, tmp_path) -> None:
    path = tmp_path / "two_axis.toml"
    path.write_text(model_text(2))
    machine = allocator.load_model(path)
    pose = {name: 0.5 * (v.lower + v.upper) for name, v in machine.variables.items()}
    scheme = next(iter(machine.schemes))
    radius = 0.6 * float(montecarlo.sample_errors(machine, scheme, station=1, pose=pose, samples=2000)[1].mean())
    ref = montecarlo.simulate(machine, scheme, station=1, pose=pose, radius=radius, samples=2_400_000, seed=21)
    before = dask_client.run(os.getpid)
    killed = []

    def kill_one(done: int, total: int) -> None:
        if done == 1:
            pid = sorted(before.values())[0]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    est, info = distributed.simulate_mc(machine, scheme, station=1, pose=pose, radius=radius, samples=2_400_000,
                                        seed=21, client=dask_client, task_samples=100_000, progress=False,
                                        on_result=kill_one)
    assert killed and info["tasks"] == 24
    assert est.hits == ref.hits and 0 < ref.hits < 2_400_000
    # The worker really died: within a minute its nanny has started a new process.
    deadline = time.monotonic() + 60
    while True:
        try:
            dask_client.wait_for_workers(2, timeout=10)
            after = dask_client.run(os.getpid, on_error="ignore")
        except Exception:  # a worker list that still names the dead process: ask again
            after = {}
        if len(after) == 2 and killed[0] not in after.values() or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert len(after) == 2 and killed[0] not in after.values()


def test_pareto_on_the_cluster_has_the_in_process_costs(vmc, dask_client) -> None:
    crit = allocator.synthesis.critical_pose(vmc, "standard", radius=0.05)
    constraints = [(crit.station, crit.pose)]
    targets = [0.55, 0.7, 0.85, 0.95]
    problem = design.build_problem(vmc, constraints, target=targets[0], radius=0.05)
    local = pareto_front(problem, targets)
    remote = distributed.pareto_front(vmc, constraints, targets, radius=0.05, client=dask_client, progress=False)
    assert [p.target for p in remote] == [p.target for p in local]
    assert [p.feasible for p in remote] == [p.feasible for p in local]
    assert [p.cost for p in remote] == pytest.approx([p.cost for p in local], rel=1e-12)
    assert all(p.result.probability >= p.target for p in remote if p.feasible)


def test_cli_simulate_on_a_running_scheduler_equals_the_single_process(dask_client, capsys) -> None:
    args = ["simulate", "vmc_3axis", "--station", "1", "--pose", "x=0,y=250,z=-200", "--radius", "0.04",
            "--method", "mc", "--samples", "500000", "--seed", "3", "--json"]
    assert main(args) == 0
    single = json.loads(capsys.readouterr().out)
    address = dask_client.scheduler.address
    assert address.startswith("tcp://")
    assert main(args + ["--scheduler", address, "--progress"]) == 0  # stderr is a pipe here
    captured = capsys.readouterr()
    on_cluster = json.loads(captured.out)
    assert on_cluster["mc"]["hits"] == single["mc"]["hits"] and on_cluster["p"] == single["p"]
    assert on_cluster["cluster"]["workers"] == 2 and on_cluster["cluster"]["scheduler"] == address
    assert "monte carlo tasks: 1/1 done" in captured.err


def test_the_embedded_local_cluster_has_the_stated_shape(capfd) -> None:
    with cluster.connect("local") as client:
        workers = client.scheduler_info()["workers"].values()
        assert len(workers) == cluster.LOCAL_WORKERS
        assert all(w["nthreads"] == 1 for w in workers)
        # Separate processes: each worker reports its own pid.
        pids = client.run(os.getpid)
        assert len(set(pids.values())) == cluster.LOCAL_WORKERS and os.getpid() not in pids.values()
        capfd.readouterr()
        # A failing task is the client's exception; the workers (whose stderr is this
        # process's) keep their tracebacks to themselves.
        with pytest.raises(ValueError):
            client.submit(int, "not a number").result()
        time.sleep(0.5)
    assert "Traceback" not in capfd.readouterr().err


def test_without_dask_the_command_runs_in_process_and_says_so_once(monkeypatch, capsys) -> None:
    monkeypatch.setattr(cluster, "dask_available", lambda: False)
    monkeypatch.setattr(cluster, "_said_in_process", False)
    for _ in range(2):
        with cluster.connect("local") as client:
            assert client is None
    err = capsys.readouterr().err
    assert err.count("running in-process") == 1 and "allocator[dask]" in err
    args = ["simulate", "vmc_3axis", "--station", "1", "--pose", "x=0,y=250,z=-200", "--method", "mc",
            "--samples", "20000", "--json"]
    assert main(args + ["--scheduler", "local"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["cluster"]["scheduler"] == "in-process"


def test_bad_scheduler_and_unfiled_machine_are_one_line_errors(capsys) -> None:
    with pytest.raises(AllocatorError, match="tcp://HOST:PORT"):
        with cluster.connect("localhost:8786"):
            pass
    with cluster.connect(None) as client:
        assert client is None
    machine = machine_from_dict(parsed_model("vmc_3axis"))
    with pytest.raises(AllocatorError, match="model file"):
        tasks.MachineSpec.of(machine)
    code = main(["pareto", "vmc_3axis", "--targets", "0.6", "--scheduler", "cluster"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "--scheduler" in err


def test_spec_rebuilds_the_same_machine(vmc) -> None:
    spec = tasks.MachineSpec.of(vmc)
    rebuilt = spec.machine()
    assert rebuilt is spec.machine()  # kept per process
    assert rebuilt.parameters == vmc.parameters and dict(rebuilt.schemes) .keys() == dict(vmc.schemes).keys()
    assert montecarlo.simulate(rebuilt, "standard", station=1, pose=POSE, samples=10_000, seed=1).hits == \
        montecarlo.simulate(vmc, "standard", station=1, pose=POSE, samples=10_000, seed=1).hits


def test_cli_pareto_on_a_running_scheduler_has_the_in_process_front(dask_client, capsys) -> None:
    args = ["pareto", "vmc_3axis", "--targets", "0.6,0.8,0.97", "--json"]
    assert main(args) == 0
    local = json.loads(capsys.readouterr().out)
    assert main(args + ["--scheduler", dask_client.scheduler.address, "--progress"]) == 0
    captured = capsys.readouterr()
    remote = json.loads(captured.out)
    assert [p["cost"] for p in remote["front"]] == pytest.approx([p["cost"] for p in local["front"]], rel=1e-12)
    assert remote["constraints"] == local["constraints"] and remote["schemes"] == local["schemes"]
    assert "pareto targets: 3/3 done" in captured.err


def test_chunks_of_a_correlated_shaped_model_equal_the_single_process_count(tmp_path) -> None:
    # Correlations and a non-normal shape route the draws through the model's transform:
    # the tasks must apply the same one as the single-process run.
    from allocator.model import builtin_models

    text = builtin_models()["vmc_3axis"].read_text(encoding="utf-8")
    text = text.replace('[components."y axis"]', '[components."y axis"]\ndistribution = "uniform"', 1)
    path = tmp_path / "vmc_corr.toml"
    path.write_text(text + '\n[[correlations]]\nparameters = ["table-column.mot.a?"]\ncoefficient = 0.6\n',
                    encoding="utf-8")
    machine = allocator.load_model(path)
    assert machine.components["y axis"].distribution == "uniform"
    samples = montecarlo.PROGRESS_BLOCK + 200_000
    ref = montecarlo.simulate(machine, "standard", station=1, pose=POSE, radius=0.04, samples=samples, seed=5)
    est, _ = tasks.simulate_mc(machine, "standard", station=1, pose=POSE, radius=0.04, samples=samples, seed=5,
                               task_samples=1_100_000, progress=False)
    assert est.hits == ref.hits and 0 < ref.hits < samples
    plain = montecarlo.simulate(machine, "standard", station=1, pose=POSE, radius=0.04, samples=samples, seed=5,
                                distribution="normal")
    assert plain.hits != ref.hits


def test_certificate_on_the_cluster_equals_the_in_process_station_tasks(vmc, dask_client) -> None:
    # One task per station: the cluster's per-station rows equal the in-process run of the
    # same tasks, and the joined bound brackets the single-heap certificate's.
    shoe = allocator.load_model("shoe_last")
    kw = dict(radius=0.05, target=0.6, gap=1e-2, progress=False)
    local, info_l = distributed.certify_stations(shoe, "primary", **kw)
    remote, info_r = distributed.certify_stations(shoe, "primary", client=dask_client, **kw)
    assert info_l["tasks"] == info_r["tasks"] == 6 and info_r["workers"] == 2
    assert remote.per_station == local.per_station
    assert (remote.status, remote.lower_bound, remote.worst_probability) == (
        local.status, local.lower_bound, local.worst_probability)
    heap = allocator.certify(shoe, "primary", radius=0.05, target=0.6, gap=1e-2)
    assert remote.lower_bound <= heap.worst_probability and heap.lower_bound <= remote.worst_probability
    assert remote.certified and remote.lower_bound >= 0.6
    # A refuted station refutes the whole machine.
    bad, _ = distributed.certify_stations(vmc, "standard", radius=0.01, target=0.99, gap=1e-2, progress=False)
    assert bad.status == "refuted" and bad.worst_probability < 0.99


def test_certify_cli_with_a_scheduler_names_its_tasks(capsys) -> None:
    code = main(["certify", "vmc_3axis", "--scheme", "standard", "--target", "0.9", "--scheduler", "local", "--json"])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert data["certified"] and data["cluster"]["tasks"] == 1 and data["lower_bound"] >= 0.9
