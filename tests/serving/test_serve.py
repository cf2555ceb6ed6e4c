"""``lerobot-imagine serve`` on loopback: LeRobot's own gRPC service and robot client, a real
piper_sim, a tiny Imagine-RL checkpoint over a tiny flow_base.

The served chunks are compared with the chunks of the same checkpoint run the way
``lerobot-eval`` runs it (``preprocess_observation`` on the simulator's observation, the
checkpoint's processors, ``select_action``), for the same observations and seed, in both wire
formats; a second client never disturbs the session of the first."""

import pickle
import signal
import time

import grpc
import pytest
from lerobot.async_inference.helpers import TimedObservation
from lerobot.transport import services_pb2
from serving_parts import (
    ACTIONS_PER_CHUNK,
    SESSION_TIMEOUT,
    STOCK_CLIENT,
    TASK,
    Episode,
    Served,
    StubClient,
    assert_chunks_equal,
    assert_serves_like_lerobot_eval,
    drives_an_episode,
    free_port,
    local_chunks,
    robot_client,
    served_timesteps,
    sim_observation,
    stop_client,
    wait_for,
)

from lerobot_imagine.envs import make_task
from lerobot_imagine.serving.wire import WireFormat, write_observation

#: What the server logs when a session's client went away mid-call.
SESSION_ENDED = "went away; its session ends"


@pytest.mark.parametrize("wire_format", list(WireFormat))
def test_served_imagine_rl_acts_exactly_as_under_lerobot_eval(server, checkpoints, wire_format):
    assert_serves_like_lerobot_eval(server, checkpoints["imagine_rl"], wire_format=wire_format)


def test_bad_input_gets_a_clear_error_and_the_server_keeps_serving(server, checkpoints, tmp_path):
    features, observation = sim_observation()
    client = StubClient(server)
    try:
        client.start("imagine_rl", checkpoints["imagine_rl"], features)
        with pytest.raises(grpc.RpcError) as refused:
            client.instruct("no_such_policy", checkpoints["imagine_rl"], features)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "'no_such_policy' is not served" in refused.value.details() and "imagine_rl" in refused.value.details()

        # Only the checkpoints named at start are loaded: a missing folder, another checkpoint
        # on the server's disk, a hub id.
        for path in (tmp_path / "missing", checkpoints["imagine_rl"].parent / "base", "lerobot/pi0_base"):
            with pytest.raises(grpc.RpcError) as refused:
                client.instruct("imagine_rl", path, features)
            assert refused.value.code() == grpc.StatusCode.PERMISSION_DENIED, path
            assert f"The checkpoint {str(path)!r} is not served here" in refused.value.details()
            assert str(checkpoints["imagine_rl"]) in refused.value.details()
        # A served one is found by another spelling of its path.
        client.instruct("imagine_rl", checkpoints["imagine_rl"] / ".." / "imagine_rl", features)

        for device in ("meta", "cuda:99", "no_such_device"):
            with pytest.raises(grpc.RpcError) as refused:
                client.instruct("imagine_rl", checkpoints["imagine_rl"], features, device=device)
            assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT, device
            assert f"The policy device {device!r} is not available on the server" in refused.value.details()

        with pytest.raises(grpc.RpcError) as refused:
            client.instruct("flow_base", checkpoints["seven_joints"], features)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "reads observation.state of shape (7,)" in refused.value.details()
        assert "sends (14,)" in refused.value.details()

        client.instruct("imagine_rl", checkpoints["imagine_rl"], features)
        malformed = {
            "a joint missing": ({k: v for k, v in observation.items() if k != "left_joint1.pos"}, "left_joint1.pos"),
            "a NaN effort": ({**observation, "right_joint2.effort": float("nan")}, "NaN"),
            "a camera of another size": ({**observation, "top": observation["top"][:16]}, "'top'"),
            "a joint that is an array": ({**observation, "left_joint3.pos": observation["top"]}, "left_joint3.pos"),
            "a camera that is a string": ({**observation, "top": "pixels"}, "'top'"),
        }
        for what, (bad, named) in malformed.items():
            with pytest.raises(grpc.RpcError) as refused:
                client.send(bad)
            assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT, what
            assert named in refused.value.details(), (what, refused.value.details())
        with pytest.raises(grpc.RpcError) as refused:
            client.send_bytes(pickle.dumps([1, 2]))
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "must be a TimedObservation, got list" in refused.value.details()

        # An upload cut off before its last chunk (a client gone mid-send) queues nothing.
        data = write_observation(TimedObservation(time.time(), 0, observation, True), WireFormat.PICKLE)
        first_half = services_pb2.Observation(transfer_state=services_pb2.TransferState.TRANSFER_BEGIN,
                                              data=data[: len(data) // 2])
        with pytest.raises(grpc.RpcError) as refused:
            client.stub.SendObservations(iter([first_half]))
        assert "ended before its last chunk" in refused.value.details()
        assert len(client.stub.GetActions(services_pb2.Empty()).data) == 0  # nothing was queued
    finally:
        client.close()
    assert server.process.poll() is None
    assert_serves_like_lerobot_eval(server, checkpoints["imagine_rl"], queries=2)


def test_a_second_client_is_refused_and_does_not_disturb_the_first(server, checkpoints):
    features, observation = sim_observation()
    first, second = StubClient(server), StubClient(server)
    episode = Episode()
    try:
        first.start("imagine_rl", checkpoints["imagine_rl"], episode.features)
        chunks, observations = [], []
        for query in range(3):
            observations.append(episode.env_observation)
            first.send(episode.observation(), query * ACTIONS_PER_CHUNK)
            # Between the first client's observation and its action request, the second
            # tries every call; none is served, none reaches the session.
            with pytest.raises(grpc.RpcError) as refused:
                second.stub.Ready(services_pb2.Empty())
            assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "serving another client" in refused.value.details()
            for call in (lambda: second.instruct("imagine_rl", checkpoints["imagine_rl"], features),
                         lambda: second.send(observation, 999), second.actions):
                with pytest.raises(grpc.RpcError) as refused:
                    call()
                assert refused.value.code() == grpc.StatusCode.FAILED_PRECONDITION
                assert "serving another client" in refused.value.details()
            chunk = first.actions()
            chunks.append(chunk)
            episode.step(chunk)
        assert_chunks_equal(chunks, local_chunks(checkpoints["imagine_rl"], observations, make_task(TASK).description))

        # The first goes away mid-call (its action request cancelled): the session is free at once.
        ended = server.output().count(SESSION_ENDED)
        waiting = first.stub.GetActions.future(services_pb2.Empty())
        time.sleep(0.5)  # the request waits for an observation (--obs_queue_timeout=2)
        waiting.cancel()
        wait_for(lambda: server.output().count(SESSION_ENDED) > ended, "the server to end the session", 10)
        second.ready(wait=0)
    finally:
        episode.close()
        first.close()
        second.close()
    # A session whose client is silent for --session_timeout is free too.
    time.sleep(SESSION_TIMEOUT)
    assert_serves_like_lerobot_eval(server, checkpoints["imagine_rl"], queries=2, wait=0.5)


def test_stock_robot_client_drives_an_episode_and_a_client_killed_mid_episode_leaves_the_server_clean(
        server, checkpoints, tmp_path):
    process, log = robot_client(STOCK_CLIENT, server.address, checkpoints["imagine_rl"], tmp_path / "client")
    try:
        drives_an_episode(server, process, log)
    finally:
        process.kill()  # mid-episode, mid-stream
        process.wait(timeout=30)
    assert "Error" not in log.read_text(), log.read_text()[-3000:]
    # Its session ended (its pending call cancelled, or --session_timeout after its last one):
    # the next is served exactly as a fresh one.
    assert_serves_like_lerobot_eval(server, checkpoints["imagine_rl"], queries=2)


def test_a_server_restarted_under_a_connected_client_says_so_and_stops_cleanly(checkpoints, tmp_path):
    port = free_port()
    first = Served(tmp_path / "first", checkpoints["imagine_rl"], port=port)
    process, log = robot_client(STOCK_CLIENT, first.address, checkpoints["imagine_rl"], tmp_path / "client")
    second = None
    try:
        wait_for(lambda: len(served_timesteps(first.output())) >= 2, "the client's first chunks")
        assert first.stop() == 0
        assert "SIGTERM: stopping the server" in first.output() and "Server terminated" in first.output()
        second = Served(tmp_path / "second", checkpoints["imagine_rl"], port=port)
        wait_for(lambda: "No policy is loaded" in log.read_text(), "the client to hear that no policy is loaded")
        assert served_timesteps(second.output()) == []  # nothing was served without instructions
        process.send_signal(signal.SIGINT)
        process.wait(timeout=30)
    finally:
        stop_client(process)
        if second is not None:
            second.close()
    assert "Client stopped" in log.read_text()

