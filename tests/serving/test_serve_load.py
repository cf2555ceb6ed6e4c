"""A real ``lerobot-imagine serve`` on loopback under bounded load: sessions one after the other,
each driving a piper_sim episode and ending either politely or by dropping mid-call, while other
clients keep connecting, trying every call, streaming and dropping.

Every session's chunks equal ``lerobot-eval`` 's for the same observations, the other clients only
ever get named refusals, and the server's memory stays within a bound.  (The chunk latency under
this load is measured by ``benchmarks/bench_serve.py --load_seconds``.)"""

import random
import threading
import time

import grpc
from lerobot.async_inference.helpers import TimedObservation
from lerobot.transport import services_pb2
from serving_parts import (
    MEMORY_BOUND,
    REFUSALS,
    TASK,
    StubClient,
    assert_chunks_equal,
    local_chunks,
    served_episode,
    sim_observation,
)

from lerobot_imagine.envs import make_task
from lerobot_imagine.serving.wire import WireFormat, write_observation

#: How long the load lasts, and how many other clients make it.
SECONDS, INTRUDERS = 12.0, 2
QUERIES = 2


def intrude(server, observation: dict, stop: threading.Event, seen: dict, rng: random.Random) -> None:
    """Connect, try one call, drop; again until ``stop``.  Records each call's status."""
    data = write_observation(TimedObservation(time.time(), 0, observation, True), WireFormat.PICKLE)
    while not stop.is_set():
        client = StubClient(server)
        what = rng.choice(["ready", "observation", "actions", "garbage", "dropped upload"])
        try:
            if what == "ready":
                client.stub.Ready(services_pb2.Empty(), timeout=10)
            elif what == "observation":
                client.send_bytes(data)
            elif what == "actions":
                client.stub.GetActions(services_pb2.Empty(), timeout=10)
            elif what == "garbage":
                client.send_bytes(rng.randbytes(rng.randint(1, 4096)))
            else:  # an upload begun and dropped half-way
                gate = threading.Event()

                def upload(gate=gate):
                    yield services_pb2.Observation(transfer_state=services_pb2.TransferState.TRANSFER_BEGIN,
                                                   data=data[: len(data) // 2])
                    gate.wait(5)

                call = client.stub.SendObservations.future(upload())
                time.sleep(rng.uniform(0, 0.1))
                call.cancel()
                gate.set()
                try:
                    call.result()
                except grpc.FutureCancelledError:
                    seen.setdefault(what, set()).add(grpc.StatusCode.CANCELLED)
                    continue
            seen.setdefault(what, set()).add(grpc.StatusCode.OK)
        except grpc.RpcError as error:
            seen.setdefault(what, set()).add(error.code())
        finally:
            client.close()
        time.sleep(rng.uniform(0, 0.05))


def test_sessions_under_load_serve_lerobot_evals_chunks_and_others_are_refused(server, checkpoints):
    _, observation = sim_observation()
    stop, seen = threading.Event(), {}
    intruders = [threading.Thread(target=intrude, args=(server, observation, stop, seen, random.Random(i)),
                                  daemon=True) for i in range(INTRUDERS)]
    reference, sessions, baseline, peak = None, 0, server.memory(), 0
    start = time.monotonic()
    for thread in intruders:
        thread.start()
    try:
        while time.monotonic() - start < SECONDS or sessions < 3:
            client = StubClient(server)
            try:
                chunks, observations = served_episode(client, checkpoints["imagine_rl"], QUERIES, wait=10)
                if reference is None:
                    reference = local_chunks(checkpoints["imagine_rl"], observations, make_task(TASK).description)
                assert_chunks_equal(chunks, reference)
                sessions += 1
                if sessions % 2:  # dropped mid-call: the session ends at once
                    waiting = client.stub.GetActions.future(services_pb2.Empty())
                    time.sleep(0.3)
                    waiting.cancel()
            finally:
                client.close()
            peak = max(peak, server.memory())
    finally:
        stop.set()
        for thread in intruders:
            thread.join(timeout=30)
    assert server.process.poll() is None
    print(f"{sessions} sessions in {time.monotonic() - start:.0f} s; others got",
          {what: sorted(code.name for code in codes) for what, codes in seen.items()},
          f"; server memory +{(peak - baseline) / 2**20:.0f} MiB")
    assert sessions >= 3
    allowed = {"ready": REFUSALS | {grpc.StatusCode.OK}, "dropped upload": REFUSALS | {grpc.StatusCode.CANCELLED}}
    for what, codes in seen.items():
        assert codes <= allowed.get(what, REFUSALS), (what, codes)
    assert {"ready", "observation", "actions", "garbage"} <= set(seen)
    assert grpc.StatusCode.RESOURCE_EXHAUSTED in seen["ready"]
    assert peak - baseline < MEMORY_BOUND
    assert "Exception calling application" not in server.output()
