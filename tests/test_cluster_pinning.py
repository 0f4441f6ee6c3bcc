"""Worker pinning for `--scheduler local:N` (issue 24): each worker process of an
embedded cluster runs on its own cores, so XLA sizes its thread pool to them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import pytest

from cte_jax.treatment.cluster import WorkerSetup, local_setup, pin_worker

linux = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity here")


@linux
def test_local_setup_splits_the_cores_between_the_workers():
    cores = len(os.sched_getaffinity(0))
    assert local_setup("local:1", pin=True).pin_cores == cores
    assert local_setup(f"local:{cores}", pin=True).pin_cores == 1
    assert local_setup(f"local:{cores + 1}", pin=True).pin_cores == 0  # oversubscribed: no pinning
    assert local_setup("tcp://10.0.0.1:8786", pin=True).pin_cores == 0  # workers elsewhere
    assert local_setup("local:1").pin_cores == 0  # off by default
    s = local_setup("local:1", cpu_devices=2, compile_cache="/c")
    assert (s.cpu_devices, s.compile_cache) == (2, "/c")


_CHILD = """
import json, os, threading, time
from cte_jax.treatment.cluster import WorkerSetup, pin_worker
avail = sorted(os.sched_getaffinity(0))
started = threading.Event()
t = threading.Thread(target=lambda: (started.set(), time.sleep(5)), daemon=True)
t.start(); started.wait()                      # a thread that exists before the pinning
res = []
for index in (0, 1, len(avail)):               # the index wraps around the blocks
    got = pin_worker(WorkerSetup(pin_cores=1), index)
    later = {}
    u = threading.Thread(target=lambda: later.update(mask=sorted(os.sched_getaffinity(0))))
    u.start(); u.join()                        # a thread started afterwards
    res.append({"got": list(got), "main": sorted(os.sched_getaffinity(0)),
                "old_thread": sorted(os.sched_getaffinity(t.native_id)),
                "new_thread": later["mask"]})
    for tid in os.listdir("/proc/self/task"):  # undo, for the next index
        os.sched_setaffinity(int(tid), avail)
print(json.dumps(res))
"""


@linux
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two cores")
def test_pin_worker_moves_every_thread_of_the_process():
    avail = sorted(os.sched_getaffinity(0))
    r = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True,
                       check=True)  # fmt: skip
    res = json.loads(r.stdout.strip().splitlines()[-1])
    for index, d in zip((0, 1, len(avail)), res, strict=True):
        want = [avail[index % len(avail)]]
        assert d["got"] == want and d["main"] == want
        assert d["old_thread"] == want and d["new_thread"] == want


def test_no_pinning_leaves_the_process_alone():
    before = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    assert pin_worker(WorkerSetup(), 0) is None
    if before is not None:
        assert os.sched_getaffinity(0) == before
    assert threading.active_count() >= 1


@linux
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two cores")
def test_local_cluster_workers_run_on_their_own_cores():
    pytest.importorskip("distributed")
    from cte_jax.treatment.cluster import DaskChunks, open_client

    avail = sorted(os.sched_getaffinity(0))
    with open_client("local:2") as client:
        ex = DaskChunks(client, local_setup("local:2", pin=True))
        masks = client.run(lambda: sorted(os.sched_getaffinity(0)))
        names = client.run(lambda dask_worker: dask_worker.name)
    per = len(avail) // 2
    got = {names[a]: masks[a] for a in masks}
    assert got == {0: avail[:per], 1: avail[per:2 * per]}
    assert ex.info["cores"] in (tuple(avail[:per]), tuple(avail[per:2 * per]))
