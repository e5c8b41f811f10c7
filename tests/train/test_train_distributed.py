"""Multi-process settings from flags and the environment (the real 2-process run is in
test_train_parallel.py)."""

from __future__ import annotations

import pytest

from nerfrpn_jax.distributed import resolve_settings


def test_single_process_needs_nothing():
    s = resolve_settings(environ={})
    assert not s.multi_process and s.num_processes is None


def test_flags_override_the_environment():
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3",
           "JAX_LOCAL_DEVICE_IDS": "0,1"}
    s = resolve_settings(environ=env)
    got = (s.coordinator_address, s.num_processes, s.process_id, s.local_device_ids)
    assert got == ("10.0.0.1:1234", 4, 3, (0, 1))
    s = resolve_settings(coordinator_address="h:1", num_processes=2, process_id=0, local_device_ids="2",
                         environ=env)
    assert (s.coordinator_address, s.num_processes, s.process_id, s.local_device_ids) == ("h:1", 2, 0, (2,))
    assert s.multi_process


@pytest.mark.parametrize("kwargs, message", [
    (dict(num_processes=2, process_id=0), "need --coordinator-address"),
    (dict(num_processes=2, coordinator_address="h:1"), "need --process-id"),
    (dict(num_processes=2, process_id=2, coordinator_address="h:1"), r"must lie in \[0, 2\)"),
    (dict(process_id=1), "single process"),
    (dict(num_processes="two"), "must be an integer"),
    (dict(local_device_ids="a,b", num_processes=1), "comma-separated integers"),
    (dict(cluster_detection="slurm"), "'none' or 'auto'"),
])
def test_incomplete_settings_fail_clearly(kwargs, message):
    with pytest.raises(ValueError, match=message):
        resolve_settings(environ={}, **kwargs)


def test_auto_detection_defers_to_jax():
    assert resolve_settings(cluster_detection="auto", environ={}).multi_process


_BARRIER_WORKER = """
import json, sys, time
from nerfrpn_jax import distributed
port, pid = int(sys.argv[1]), int(sys.argv[2])
distributed.initialize(distributed.resolve_settings(
    coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=pid, environ={}))
import jax
jax.devices()  # both backends up, as in `data build` (a later start would hold process 1 there)
if pid == 0:
    time.sleep(35)  # process 0 comes 5 s past the 30 s deadline of the CPU collectives' set-up
start = time.time()
distributed.barrier("stage")
distributed.barrier("stage")  # a name may repeat
print(json.dumps({"waited": time.time() - start}))
"""


def test_barrier_waits_35_s_for_process_0():
    """`data build`'s processes wait at a barrier while process 0 renders the rooms; with a
    device collective there (``sync_global_devices``) the others failed after 30 s."""
    import json
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [subprocess.Popen([sys.executable, "-c", _BARRIER_WORKER, str(port), str(i)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    waited = [json.loads(o.strip().splitlines()[-1])["waited"] for o in outs]
    assert waited[0] < 30 and waited[1] > 30, waited
