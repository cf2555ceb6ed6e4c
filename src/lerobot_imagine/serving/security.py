"""Who may talk to a policy server, and over what: TLS, client certificates, a shared token, and
the rule that nothing reachable from another machine goes without them.

- TLS: the server's ``--tls_cert`` / ``--tls_key`` (PEM); a robot client verifies it with
  ``--tls_ca``.  ``--tls_client_ca`` on the server requires every client to present a certificate
  that CA signed (mutual TLS), checked in the handshake.
- A shared token: read from a file (``--token_file``, readable by its owner only; a flag's value
  would show in ``ps``), sent by the client as ``authorization: Bearer <token>`` metadata on every
  call and compared in constant time (``hmac.compare_digest``) by :class:`TokenCheck`, a server
  interceptor, before any handler runs.
- :func:`check_exposure`: a server on an address other machines can reach needs TLS and one of
  the two client checks; without them it refuses to start unless told ``--allow_insecure_remote``,
  and then warns what is exposed.  A robot client applies the same rule to the server it connects to.
"""

import collections
import hmac
import ipaddress
import logging
import socket
import stat
from pathlib import Path

import grpc

#: The metadata key of the token, and its scheme.
TOKEN_KEY, TOKEN_SCHEME = "authorization", "Bearer"

#: The shortest token accepted, in characters (``openssl rand -hex 32`` writes 64).
MIN_TOKEN_LENGTH = 16


class InsecureExposure(ValueError):
    """An address other machines can reach, without the protections it needs."""


def is_loopback(host: str) -> bool:
    """Whether every address ``host`` resolves to is a loopback address (``""`` is every interface)."""
    host = host.strip().strip("[]")
    if not host:
        return False
    try:
        infos = socket.getaddrinfo(host, None)
    except (socket.gaierror, UnicodeError):
        return False
    return bool(infos) and all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)


def host_of(address: str) -> str:
    """The host of a ``host:port`` address (``[::1]:8080`` included)."""
    return address.rpartition(":")[0] if ":" in address else address


def read_token(path: str | Path) -> str:
    """The token in ``path``: a file only its owner can read, holding one line of at least
    :data:`MIN_TOKEN_LENGTH` printable characters."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        text = path.read_text().strip()
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"Cannot read the token file {path}: {error}") from None
    if not stat.S_ISREG(mode) or mode & 0o077:
        raise ValueError(f"The token file {path} can be read by others (mode {stat.filemode(mode)}); "
                         f"`chmod 600 {path}`.")
    if len(text) < MIN_TOKEN_LENGTH or not (text.isascii() and text.isprintable()) or " " in text:
        raise ValueError(f"The token file {path} must hold one token of at least {MIN_TOKEN_LENGTH} printable "
                         f"characters without spaces (e.g. `openssl rand -hex 32 > {path}`).")
    return text


def _read_pem(path: str | Path, what: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as error:
        raise ValueError(f"Cannot read the {what} {path}: {error}") from None


def server_credentials(cert: str, key: str, client_ca: str | None) -> grpc.ServerCredentials:
    """TLS with the server's certificate and key; with ``client_ca``, clients must present a
    certificate it signed."""
    pair = (_read_pem(key, "TLS key (--tls_key)"), _read_pem(cert, "TLS certificate (--tls_cert)"))
    ca = _read_pem(client_ca, "client CA (--tls_client_ca)") if client_ca else None
    return grpc.ssl_server_credentials([pair], root_certificates=ca, require_client_auth=ca is not None)


def channel_credentials(ca: str | None, cert: str | None, key: str | None) -> grpc.ChannelCredentials:
    """TLS to a server whose certificate ``ca`` signed (the system's roots if None), with this
    client's certificate and key for mutual TLS."""
    return grpc.ssl_channel_credentials(
        root_certificates=_read_pem(ca, "server CA (--tls_ca)") if ca else None,
        private_key=_read_pem(key, "client key (--tls_key)") if key else None,
        certificate_chain=_read_pem(cert, "client certificate (--tls_cert)") if cert else None)


def _refusing_handler(handler: grpc.RpcMethodHandler, code: grpc.StatusCode, details: str) -> grpc.RpcMethodHandler:
    """A handler of ``handler`` 's kind that only refuses, reading nothing of the request."""
    def refuse(_request, context):
        logging.getLogger(__name__).warning(f"Refused a call from {context.peer()}: {details}")
        context.abort(code, details)

    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(refuse)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(refuse)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(refuse)
    return grpc.unary_unary_rpc_method_handler(refuse)


class TokenCheck(grpc.ServerInterceptor):
    """Refuse, with ``UNAUTHENTICATED``, every call that does not carry the token."""

    def __init__(self, token: str):
        self._expected = f"{TOKEN_SCHEME} {token}".encode()

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        sent = [value for key, value in handler_call_details.invocation_metadata or () if key == TOKEN_KEY]
        presented = sent[0].encode() if len(sent) == 1 and isinstance(sent[0], str) else b""
        if handler is None or hmac.compare_digest(presented, self._expected):
            return handler
        what = "a wrong token" if sent else "no token"
        return _refusing_handler(handler, grpc.StatusCode.UNAUTHENTICATED,
                                 f"This server requires a token and the call carried {what}: send "
                                 f"'{TOKEN_KEY}: {TOKEN_SCHEME} <token>' metadata (lerobot-imagine robot-client "
                                 f"--token_file).")


class _CallDetails(collections.namedtuple("_CallDetails", ("method", "timeout", "metadata", "credentials",
                                                           "wait_for_ready", "compression")),
                   grpc.ClientCallDetails):
    pass


class BearerToken(grpc.UnaryUnaryClientInterceptor, grpc.StreamUnaryClientInterceptor):
    """Add the token to every call a channel makes."""

    def __init__(self, token: str):
        self._pair = (TOKEN_KEY, f"{TOKEN_SCHEME} {token}")

    def _with_token(self, details):
        return _CallDetails(details.method, details.timeout, [*(details.metadata or ()), self._pair],
                            details.credentials, details.wait_for_ready, details.compression)

    def intercept_unary_unary(self, continuation, client_call_details, request):
        return continuation(self._with_token(client_call_details), request)

    def intercept_stream_unary(self, continuation, client_call_details, request_iterator):
        return continuation(self._with_token(client_call_details), request_iterator)


def check_exposure(address: str, tls: bool, client_checked: bool, allow_insecure: bool, role: str) -> str | None:
    """Refuse (:class:`InsecureExposure`) an ``address`` other machines can reach without TLS and,
    for a server, a client check; with ``allow_insecure``, the warning saying what is exposed
    (``None`` when nothing is)."""
    if is_loopback(host_of(address)):
        return None
    missing = [what for what, present in (("TLS", tls), ("client authentication", client_checked)) if not present]
    if not missing:
        return None
    exposed = []
    if not tls:
        exposed.append("the robot's camera images and joint states, and the actions sent back to it, cross the "
                       "network unencrypted: anyone on the path can read them or send the robot actions of their own")
    if not client_checked:
        exposed.append("any machine that reaches the port can take a free session, load the served checkpoints and "
                       "have their actions computed")
    flags = ("--tls_cert and --tls_key, with --tls_client_ca or --token_file" if role == "server"
             else "--tls_ca (and --token_file or --tls_cert/--tls_key if the server checks clients)")
    if not allow_insecure:
        raise InsecureExposure(f"Refusing to {'serve on' if role == 'server' else 'connect to'} {address}, an "
                               f"address other machines can reach, without {' and '.join(missing)}: "
                               f"{'; '.join(exposed)}.  Give {flags}, or --allow_insecure_remote=true to accept it.")
    return (f"INSECURE: {'serving on' if role == 'server' else 'connected to'} {address} without "
            f"{' and '.join(missing)} (--allow_insecure_remote=true): {'; '.join(exposed)}.  Pickled messages are "
            f"still read with the guarded unpickler, so no code from the network runs.")
