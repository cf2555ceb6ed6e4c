"""``lerobot-imagine serve`` with TLS and its client checks, on loopback, with certificates made by
the ``openssl`` command: a client without the server's CA, the token or a client certificate
is refused; ``lerobot-imagine robot-client`` with them drives a piper_sim episode.  And the rule
that an address other machines can reach is never served, nor connected to, without them."""

import re
import secrets
import signal
import subprocess
from pathlib import Path

import grpc
import pytest
from lerobot.transport import services_pb2
from serving_parts import (
    OUR_CLIENT,
    OWN_CONNECTION,
    Served,
    StubClient,
    assert_serves_like_lerobot_eval,
    drives_an_episode,
    free_port,
    robot_client,
    sim_observation,
    stop_client,
    wait_for,
)
from support.console import BIN, ENV

from lerobot_imagine.serving.security import InsecureExposure, check_exposure, read_token


def openssl(*args, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def certificate(folder: Path, name: str, ca: str, extensions: str | None = None) -> None:
    """``<name>.key`` and ``<name>.pem``, signed by the CA ``<ca>.pem``."""
    openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", f"{name}.key",
            "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=folder)
    signing = ["x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
               "-out", f"{name}.pem", "-days", "2"]
    if extensions is not None:
        (folder / f"{name}.ext").write_text(extensions)
        signing += ["-extfile", f"{name}.ext"]
    openssl(*signing, cwd=folder)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """A CA, the server's certificate for 127.0.0.1 and a robot's, both signed by it; another CA
    and a robot certificate it signed; a token file only its owner can read."""
    folder = tmp_path_factory.mktemp("pki")
    for ca in ("ca", "other_ca"):
        openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout",
                f"{ca}.key", "-out", f"{ca}.pem", "-days", "2", "-subj", f"/CN={ca}", cwd=folder)
    certificate(folder, "server", "ca", "subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    certificate(folder, "robot", "ca")
    certificate(folder, "stranger", "other_ca")
    token = folder / "token"
    token.write_text(secrets.token_hex(32) + "\n")
    token.chmod(0o600)
    return folder


def credentials(pki: Path, ca: str = "ca", client: str | None = None) -> grpc.ChannelCredentials:
    return grpc.ssl_channel_credentials(
        root_certificates=(pki / f"{ca}.pem").read_bytes(),
        private_key=(pki / f"{client}.key").read_bytes() if client else None,
        certificate_chain=(pki / f"{client}.pem").read_bytes() if client else None)


@pytest.fixture(scope="module")
def servers(tmp_path_factory, checkpoints, pki):
    """One server checking a token, one checking client certificates (started together)."""
    tls = [f"--tls_cert={pki / 'server.pem'}", f"--tls_key={pki / 'server.key'}"]
    token = Served(tmp_path_factory.mktemp("token"), checkpoints["imagine_rl"], *tls,
                   f"--token_file={pki / 'token'}", credentials=credentials(pki), wait=False)
    mutual = Served(tmp_path_factory.mktemp("mutual"), checkpoints["imagine_rl"], *tls,
                    f"--tls_client_ca={pki / 'ca.pem'}", credentials=credentials(pki, client="robot"), wait=False)
    try:
        token.wait_ready()
        mutual.wait_ready()
        yield {"token": token, "mutual": mutual}
    finally:
        token.close()
        mutual.close()


def refused_ready(client: StubClient) -> grpc.StatusCode:
    with pytest.raises(grpc.RpcError) as refused:
        client.stub.Ready(services_pb2.Empty(), timeout=20)
    client.close()
    return refused.value.code()


def test_a_client_without_the_token_is_refused_and_one_with_it_drives_an_episode(servers, checkpoints, pki,
                                                                                   tmp_path):
    server, token = servers["token"], (pki / "token").read_text().strip()
    assert refused_ready(StubClient(server, channel=grpc.insecure_channel(server.address, OWN_CONNECTION))) \
        == grpc.StatusCode.UNAVAILABLE  # plaintext: no TLS handshake
    assert refused_ready(StubClient(server, channel=server.channel(credentials(pki, ca="other_ca")))) \
        == grpc.StatusCode.UNAVAILABLE  # a server certificate it does not trust
    assert refused_ready(StubClient(server)) == grpc.StatusCode.UNAUTHENTICATED
    assert refused_ready(StubClient(server, token=secrets.token_hex(32))) == grpc.StatusCode.UNAUTHENTICATED
    _, observation = sim_observation()
    # Every call is checked, not only the first: a client that learns nothing from Ready.
    stranger = StubClient(server)
    with pytest.raises(grpc.RpcError) as refused:
        stranger.send(observation)
    assert refused.value.code() == grpc.StatusCode.UNAUTHENTICATED
    assert "requires a token and the call carried no token" in refused.value.details()
    stranger.close()

    process, log = robot_client(OUR_CLIENT, server.address, checkpoints["imagine_rl"], tmp_path / "client",
                                f"--tls_ca={pki / 'ca.pem'}", f"--token_file={pki / 'token'}")
    try:
        drives_an_episode(server, process, log)
    finally:
        stop_client(process)
    assert "Client stopped" in log.read_text() and "Refused" not in log.read_text(), log.read_text()[-3000:]
    assert "(TLS, token)" in server.output()
    assert_serves_like_lerobot_eval(server, checkpoints["imagine_rl"], queries=2, token=token)


def test_a_client_without_a_certificate_of_the_ca_is_refused(servers, checkpoints, pki):
    server = servers["mutual"]
    assert refused_ready(StubClient(server, channel=server.channel(credentials(pki)))) == grpc.StatusCode.UNAVAILABLE
    assert refused_ready(StubClient(server, channel=server.channel(credentials(pki, client="stranger")))) \
        == grpc.StatusCode.UNAVAILABLE
    assert "(TLS, client certificates)" in server.output()
    assert_serves_like_lerobot_eval(server, checkpoints["imagine_rl"], queries=2)


def test_an_exposed_address_is_refused_without_tls_and_client_checks(checkpoints, tmp_path):
    """Started together: one exits at once with its reason, one serves and warns."""
    port = free_port()
    serve = [str(BIN / "lerobot-imagine"), "serve", f"--port={port}", f"--policy_path={checkpoints['imagine_rl']}",
             "--host=0.0.0.0"]
    refused = subprocess.Popen(serve, cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
    log = tmp_path / "insecure.log"
    insecure = subprocess.Popen([*serve, "--allow_insecure_remote=true"], cwd=tmp_path, env=ENV,
                                stdout=log.open("w"), stderr=subprocess.STDOUT)
    try:
        output = refused.communicate(timeout=300)[0]
        wait_for(lambda: "PolicyServer started" in log.read_text() or insecure.poll() is not None,
                 "the insecure server to start")
    finally:
        insecure.send_signal(signal.SIGTERM)
        assert insecure.wait(timeout=60) == 0, log.read_text()[-3000:]
    assert refused.returncode == 2, output[-3000:]
    assert f"Refusing to serve on 0.0.0.0:{port}, an address other machines can reach, without TLS and client " \
           f"authentication: the robot's camera images and joint states, and the actions sent back to it, cross " \
           f"the network unencrypted" in output
    assert f"INSECURE: serving on 0.0.0.0:{port} without TLS and client authentication" in log.read_text()


def test_what_an_exposed_address_needs(pki, tmp_path):
    """What ``serve`` and ``robot-client`` check before they listen or connect."""
    for address in ("0.0.0.0:8080", "[::]:8080", ":8080", "192.0.2.1:8080"):
        with pytest.raises(InsecureExposure, match="without TLS and client authentication"):
            check_exposure(address, tls=False, client_checked=False, allow_insecure=False, role="server")
        with pytest.raises(InsecureExposure, match="without client authentication: any machine that reaches"):
            check_exposure(address, tls=True, client_checked=False, allow_insecure=False, role="server")
        with pytest.raises(InsecureExposure, match=f"Refusing to connect to {re.escape(address)}, .* without TLS"):
            check_exposure(address, tls=False, client_checked=True, allow_insecure=False, role="client")
        assert check_exposure(address, tls=True, client_checked=True, allow_insecure=False, role="server") is None
    for address in ("127.0.0.1:8080", "localhost:8080", "[::1]:8080", "127.0.0.5:1"):
        assert check_exposure(address, tls=False, client_checked=False, allow_insecure=False, role="server") is None
    readable = tmp_path / "token"
    readable.write_text((pki / "token").read_text())
    readable.chmod(0o644)
    with pytest.raises(ValueError, match="can be read by others"):
        read_token(readable)
    readable.write_text("short\n")
    readable.chmod(0o600)
    with pytest.raises(ValueError, match="at least 16 printable characters"):
        read_token(readable)
    assert read_token(pki / "token") == (pki / "token").read_text().strip()
