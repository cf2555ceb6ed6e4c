"""The bounds of ``lerobot-imagine serve`` and its allow-list, on a real server started with tight
ones: pickles refused altogether (``--accept_pickle=false``), 1 observation a second, small
uploads and messages, and a ``lerobot-train`` run folder as the served checkpoint."""

import time

import grpc
import pytest
from lerobot.async_inference.helpers import TimedObservation
from lerobot.transport import services_pb2
from serving_parts import Served, StubClient, sim_observation

from lerobot_imagine.serving.wire import WireFormat, write_observation

MAX_UPLOAD, MAX_MESSAGE = 64 * 1024, 128 * 1024


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory, checkpoints):
    """A ``lerobot-train`` run folder whose last checkpoint is the Imagine-RL one."""
    run = tmp_path_factory.mktemp("run")
    (run / "checkpoints" / "000010").mkdir(parents=True)
    (run / "checkpoints" / "000010" / "pretrained_model").symlink_to(checkpoints["imagine_rl"])
    (run / "checkpoints" / "last").symlink_to("000010")
    return run


@pytest.fixture(scope="module")
def strict_server(tmp_path_factory, run_folder):
    served = Served(tmp_path_factory.mktemp("strict"), run_folder, "--accept_pickle=false",
                    "--max_observation_rate=1", f"--max_observation_bytes={MAX_UPLOAD}",
                    f"--max_message_bytes={MAX_MESSAGE}")
    yield served
    served.close()


def test_a_run_folder_serves_its_last_checkpoint_and_nothing_else(strict_server, run_folder, checkpoints):
    features, _ = sim_observation()
    client = StubClient(strict_server, wire_format=WireFormat.SAFE)
    try:
        client.start("imagine_rl", run_folder, features)
        client.instruct("imagine_rl", run_folder / "checkpoints" / "last" / "pretrained_model", features)
        client.instruct("imagine_rl", checkpoints["imagine_rl"], features)  # the folder the link points to
        with pytest.raises(grpc.RpcError) as refused:
            client.instruct("flow_base", checkpoints["seven_joints"], features)
        assert refused.value.code() == grpc.StatusCode.PERMISSION_DENIED
        assert f"serves {run_folder} (imagine_rl)" in refused.value.details()
    finally:
        client.close()
    assert f"serving {run_folder} -> {run_folder}/checkpoints/last/pretrained_model (imagine_rl)" \
        in strict_server.output()


def test_pickles_are_refused_when_not_accepted(strict_server, run_folder):
    features, _ = sim_observation()
    client = StubClient(strict_server, wire_format=WireFormat.PICKLE)
    try:
        client.ready()
        with pytest.raises(grpc.RpcError) as refused:
            client.instruct("imagine_rl", run_folder, features)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "in the pickle format, which this server does not accept (accepted: ['safe'])" \
            in refused.value.details()
    finally:
        client.close()


def test_observation_rate_upload_and_message_sizes_are_bounded(strict_server, run_folder):
    features, observation = sim_observation()
    client = StubClient(strict_server, wire_format=WireFormat.SAFE)
    try:
        client.start("imagine_rl", run_folder, features)
        client.send(observation, 0)
        with pytest.raises(grpc.RpcError) as refused:
            client.send(observation, 10)
        assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "More than 1 observations a second (--max_observation_rate)" in refused.value.details()
        time.sleep(1.1)
        client.send(observation, 20)

        time.sleep(1.1)
        data = write_observation(TimedObservation(time.time(), 40, observation, True), WireFormat.SAFE)
        padded = data + bytes(MAX_UPLOAD)  # past the upload cap, in chunks each under the message cap
        chunks = [services_pb2.Observation(transfer_state=services_pb2.TransferState.TRANSFER_MIDDLE,
                                           data=padded[i: i + 16384]) for i in range(0, len(padded), 16384)]
        chunks[-1].transfer_state = services_pb2.TransferState.TRANSFER_END
        with pytest.raises(grpc.RpcError) as refused:
            client.stub.SendObservations(iter(chunks))
        assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert f"passed {MAX_UPLOAD} bytes (--max_observation_bytes)" in refused.value.details()

        with pytest.raises(grpc.RpcError) as refused:
            client.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=bytes(MAX_MESSAGE + 1)))
        assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    finally:
        client.close()
