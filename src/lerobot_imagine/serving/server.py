"""LeRobot's async-inference policy server, serving the project's policy types too, and fit to be
reached over a network (the command line is ``lerobot-imagine serve``,
:mod:`lerobot_imagine.commands.serve`).

LeRobot 0.6.1's ``lerobot.async_inference.policy_server`` refuses every policy type outside
its ``SUPPORTED_POLICIES`` and never registers plugins.  :class:`ImaginePolicyServer` is that
server (same gRPC service, same transport, same action timing, same flags) with:

- the project's types registered and served: ``imagine_rl`` (whatever its frozen base:
  ``flow_base``, π0, π0.5, SmolVLA) and ``flow_base``, besides LeRobot's own;
- the observation built as ``lerobot-eval`` builds it for the policy: LeRobot's robot client
  folds every float of the robot into ``observation.state``; the ``<joint>.effort`` values
  are split back into ``observation.torque`` (as in the recorded datasets), and only the
  policy's own inputs are passed, as float tensors with a batch dimension;
- the processors loaded from the checkpoint folder itself, never rebuilt from the config
  (huggingface/lerobot#4647 builds empty normalization statistics that way);
- the torch RNG seeded with ``--seed`` each time a client's policy is loaded, so a session's
  chunks are the ones ``lerobot-eval --seed`` gives for the same observations;
- every observation the client sends for a new timestep answered (LeRobot's server drops
  observations close to the last one in joint space, which starves a slow task's client).

And, against whoever can reach its port (huggingface/lerobot#3047):

- nothing from the network is unpickled freely: a message is read by
  :mod:`~lerobot_imagine.serving.wire`, as a pickle through the guarded unpickler (LeRobot's
  stock robot client) or in the safe format (``lerobot-imagine robot-client``), and a session's
  actions are written in the format of its policy instructions (``--accept_pickle=false``
  refuses pickles altogether);
- only the checkpoints named at start are loaded (``--policy_path``, ``--policy_paths``;
  :mod:`~lerobot_imagine.serving.checkpoints`);
- TLS, client certificates and a token (:mod:`~lerobot_imagine.serving.security`), required on
  any address other machines can reach;
- one session at a time: the client whose ``Ready`` started it (its connection, gRPC's peer)
  holds it until it disconnects during a call (the call is cancelled) or makes no call for
  ``--session_timeout`` seconds.  Another client's ``Ready`` gets ``RESOURCE_EXHAUSTED``, its
  other calls ``FAILED_PRECONDITION``, before any of its bytes are read: the session goes on;
- bounded: ``--max_message_bytes`` per gRPC message, ``--max_observation_bytes`` per chunked
  observation, ``--max_observation_rate``, :data:`MAX_CONCURRENT_CALLS` calls at once
  (``RESOURCE_EXHAUSTED`` past any of them).

Bad input is refused with a gRPC status naming it, before anything of the running session is
touched: ``INVALID_ARGUMENT`` (an unknown policy type, a checkpoint of another robot's shape,
a malformed, truncated or forbidden message), ``PERMISSION_DENIED`` (a checkpoint not served),
``FAILED_PRECONDITION`` (calls outside a session, observations before a policy is loaded),
``RESOURCE_EXHAUSTED`` (the limits above, the session taken), ``UNAUTHENTICATED`` (no token).
A refused policy leaves the loaded one serving, a refused observation never reaches the queue.

    lerobot-imagine serve --host=127.0.0.1 --port=8080 --fps=30 --policy_path=<checkpoint>
    python -m lerobot.async_inference.robot_client --robot.type=piper_sim \\
        --server_address=127.0.0.1:8080 --policy_type=imagine_rl \\
        --pretrained_name_or_path=<checkpoint> --actions_per_chunk=10
"""

import contextlib
import threading
import time
from concurrent import futures
from dataclasses import dataclass, field, fields
from numbers import Real
from queue import Empty

import grpc
import numpy as np
import torch
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.constants import SUPPORTED_POLICIES
from lerobot.async_inference.helpers import (
    RemotePolicyConfig,
    TimedAction,
    TimedObservation,
    prepare_image,
    resize_robot_observation_image,
)
from lerobot.async_inference.policy_server import PolicyServer
from lerobot.configs import FeatureType, PreTrainedConfig
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.policies import get_policy_class, make_pre_post_processors
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import MAX_MESSAGE_SIZE
from lerobot.utils.constants import OBS_STATE, OBS_STR
from lerobot.utils.feature_utils import build_dataset_frame
from lerobot.utils.random_utils import set_seed

import lerobot_imagine  # noqa: F401  (registers the project's types, as plugin discovery does)
from lerobot_imagine.recording.features import check_observation, with_torque_column
from lerobot_imagine.serving.checkpoints import CheckpointNotServed, ServedCheckpoints
from lerobot_imagine.serving.limits import LimitExceeded, RateLimit, receive_chunks
from lerobot_imagine.serving.security import TokenCheck, check_exposure, read_token, server_credentials
from lerobot_imagine.serving.wire import WireError, WireFormat, read_observation, read_policy_setup, write_actions

#: Policy types this server loads: LeRobot's action-chunking ones and the project's.
SERVED_POLICIES = (*SUPPORTED_POLICIES, "imagine_rl", "flow_base")

#: gRPC worker threads, as LeRobot's ``serve``.
SERVER_THREADS = 4

#: Calls in progress at once, past which gRPC answers ``RESOURCE_EXHAUSTED`` itself.
MAX_CONCURRENT_CALLS = 4 * SERVER_THREADS

#: Devices a client may ask its policy to run on.
DEVICE_TYPES = ("cpu", "cuda", "mps", "xpu")

#: ``lerobot-eval``'s default seed, the default of ``--seed``.
EVAL_SEED = next(f.default for f in fields(EvalPipelineConfig) if f.name == "seed")

IMAGE_DTYPES = ("image", "video")

#: The gRPC status of each refusal raised by the other serving modules.
STATUS_OF = {WireError: grpc.StatusCode.INVALID_ARGUMENT, LimitExceeded: grpc.StatusCode.RESOURCE_EXHAUSTED,
             CheckpointNotServed: grpc.StatusCode.PERMISSION_DENIED}


class RefusedInput(Exception):
    """A request the server refuses, with the gRPC status the client gets."""

    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(message)
        self.code = code


def _is_number(value) -> bool:
    return isinstance(value, (Real, np.bool_))


def policy_observation(raw: dict, robot_features: dict[str, dict], input_features: dict) -> dict:
    """The batch (of one) a policy with ``input_features`` reads, from a raw robot observation
    as LeRobot's robot client sends it (``robot_features``: its ``observation.*`` dataset
    features, efforts already split into ``observation.torque``).  Images become float
    (1, C, H, W) in [0, 1] at the policy's size, vectors float32 (1, D), ``task`` a list of
    one string: what ``lerobot-eval`` hands the policy's preprocessor."""
    for key, feature in robot_features.items():
        if not key.startswith(OBS_STR):
            continue
        if feature["dtype"] in IMAGE_DTYPES:
            camera = key.removeprefix("observation.images.")
            if camera in raw and not isinstance(raw[camera], (np.ndarray, torch.Tensor)):
                raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT, f"Malformed observation: camera {camera!r} "
                                   f"sent a {type(raw[camera]).__name__}, expected an array of pixels.")
            continue
        for name in feature["names"]:
            if name in raw and not _is_number(raw[name]):
                raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT, f"Malformed observation: {name} (in {key}) is "
                                   f"a {type(raw[name]).__name__}, expected a number.")
    try:
        check_observation(raw, robot_features)
    except (ValueError, TypeError) as error:
        raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT, f"Malformed observation: {error}") from None
    frame = build_dataset_frame(robot_features, raw, prefix=OBS_STR)
    batch = {}
    for key, feature in input_features.items():
        value = torch.as_tensor(frame[key])
        if feature.type is FeatureType.VISUAL:
            if value.dtype != torch.uint8:
                raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                                   f"Malformed observation: camera {key} sent {value.dtype} pixels, expected uint8.")
            if tuple(value.shape[:2]) == tuple(feature.shape[1:]):
                image = prepare_image(value.permute(2, 0, 1))
            else:  # LeRobot's server resizes a camera to the policy's resolution too
                image = resize_robot_observation_image(value.float(), feature.shape) / 255
            batch[key] = image.unsqueeze(0)
        else:
            batch[key] = value.float().unsqueeze(0)
    batch["task"] = [str(raw.get("task", ""))]
    return batch


def check_robot_features(robot_features: dict[str, dict]) -> None:
    """Refuse robot features the server cannot build frames from: no ``observation.state``, a
    vector without one name per value, a camera that is not (height, width, channels)."""
    if OBS_STATE not in robot_features:
        raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                           f"The robot's features lack {OBS_STATE}; it sends {sorted(robot_features)[:8]}.")
    for key, feature in robot_features.items():
        if not key.startswith(OBS_STR):
            continue
        if feature["dtype"] in IMAGE_DTYPES:
            if len(feature["shape"]) != 3:
                raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                                   f"The robot's camera {key} has shape {feature['shape']}, expected (H, W, C).")
        elif feature["names"] is None or tuple(feature["shape"]) != (len(feature["names"]),):
            raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                               f"The robot's feature {key} has shape {feature['shape']} but "
                               f"{'no' if feature['names'] is None else len(feature['names'])} names.")


def check_robot_fits_policy(robot_features: dict[str, dict], input_features: dict, checkpoint: str) -> None:
    """Refuse a checkpoint whose inputs the robot does not send (another robot's shape)."""
    for key, feature in input_features.items():
        sent = robot_features.get(key)
        if sent is None:
            raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                               f"The checkpoint {checkpoint} reads {key} {tuple(feature.shape)}; the robot sends "
                               f"{sorted(k for k in robot_features if k.startswith(OBS_STR))}.")
        if feature.type is not FeatureType.VISUAL and tuple(sent["shape"]) != tuple(feature.shape):
            raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                               f"The checkpoint {checkpoint} reads {key} of shape {tuple(feature.shape)}; the robot "
                               f"sends {tuple(sent['shape'])} ({sent['names'][:2]} ...): a checkpoint of another "
                               f"robot.")


def check_device(device: str) -> None:
    """Refuse a device the server does not have."""
    try:
        parsed = torch.device(device)
        if parsed.type not in DEVICE_TYPES:
            raise ValueError(f"not one of {DEVICE_TYPES}")
        torch.empty(0, device=parsed)
    except (RuntimeError, ValueError, AssertionError) as error:
        raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                           f"The policy device {device!r} is not available on the server ({error}).") from None


@dataclass
class ServeConfig(PolicyServerConfig):
    """LeRobot's policy-server flags, the checkpoints served, the seed of the chunks' randomness,
    and what protects the server: TLS, client checks, limits."""

    policy_path: str | None = field(default=None, metadata={
        "help": "the checkpoint served: a pretrained_model folder, a lerobot-train run folder or a hub id"})
    policy_paths: list[str] = field(default_factory=list, metadata={
        "help": "more checkpoints a client may ask for, e.g. [run_a,run_b]; nothing else is loaded"})
    seed: int | None = field(default=EVAL_SEED, metadata={
        "help": "seeds torch when a client's policy is loaded (as lerobot-eval --seed); None: not seeded"})
    tls_cert: str | None = field(default=None, metadata={"help": "the server's TLS certificate (PEM)"})
    tls_key: str | None = field(default=None, metadata={"help": "the server's TLS private key (PEM)"})
    tls_client_ca: str | None = field(default=None, metadata={
        "help": "require clients to present a certificate this CA (PEM) signed (mutual TLS)"})
    token_file: str | None = field(default=None, metadata={
        "help": "require every call to carry the token in this file (readable by its owner only)"})
    allow_insecure_remote: bool = field(default=False, metadata={
        "help": "serve on an address other machines can reach without TLS and client checks (warns)"})
    accept_pickle: bool = field(default=True, metadata={
        "help": "read pickled messages (LeRobot's stock robot client) through the guarded unpickler"})
    max_message_bytes: int = field(default=MAX_MESSAGE_SIZE, metadata={
        "help": "the largest gRPC message received or sent (LeRobot's client sends 2 MiB chunks)"})
    max_observation_bytes: int = field(default=32 * 2**20, metadata={
        "help": "the largest observation, all its chunks together"})
    max_observation_rate: float = field(default=100.0, metadata={
        "help": "observations a second a session may send (up to one second's worth at once)"})
    session_timeout: float = field(default=5.0, metadata={
        "help": "seconds without a call after which another client may take the session"})

    def __post_init__(self):
        super().__post_init__()
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("--tls_cert and --tls_key go together.")
        if self.tls_client_ca is not None and self.tls_cert is None:
            raise ValueError("--tls_client_ca needs --tls_cert and --tls_key (client certificates are checked "
                             "in the TLS handshake).")
        for name in ("max_message_bytes", "max_observation_bytes", "max_observation_rate", "session_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"--{name} must be positive, got {getattr(self, name)}.")

    @property
    def checkpoint_paths(self) -> list[str]:
        return [*([self.policy_path] if self.policy_path is not None else []), *self.policy_paths]

    @property
    def address(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    @property
    def wire_formats(self) -> tuple[WireFormat, ...]:
        return tuple(WireFormat) if self.accept_pickle else (WireFormat.SAFE,)


@dataclass
class LoadedPolicy:
    """A policy loaded for a session, with what its inputs are built from."""

    policy: torch.nn.Module
    preprocessor: object
    postprocessor: object
    robot_features: dict[str, dict]
    actions_per_chunk: int


class Session:
    """The client being served: its connection, the format it speaks, its policy."""

    def __init__(self, peer: str, observation_rate: float):
        self.peer, self.started = peer, time.time()
        self.wire_format: WireFormat | None = None
        self.loaded: LoadedPolicy | None = None
        self.observations = RateLimit(observation_rate)
        self.calls, self.last_call = 0, time.monotonic()

    def live(self, timeout: float) -> bool:
        return self.calls > 0 or time.monotonic() - self.last_call < timeout


class ImaginePolicyServer(PolicyServer):
    """LeRobot's ``PolicyServer`` serving :data:`SERVED_POLICIES` (see the module docstring)."""

    def __init__(self, config: ServeConfig):
        super().__init__(config)
        self.checkpoints = ServedCheckpoints(config.checkpoint_paths, SERVED_POLICIES)
        self.session: Session | None = None
        self._session_lock = threading.Lock()
        self._instructions_lock = threading.Lock()
        self._inference_lock = threading.Lock()
        self._stopping = threading.Event()

    def stop(self) -> None:
        self._stopping.set()
        super().stop()

    def _reset_server(self) -> None:
        super()._reset_server()
        self.last_processed_obs = None  # a new session never compares with the last one's

    # ---- the session --------------------------------------------------------------------------
    @contextlib.contextmanager
    def _call(self, context, starting: bool = False):
        """Run one call of the session's client (with ``starting``, a ``Ready`` that starts a
        session), counted while it runs; a call cancelled before it returned (its client gone)
        ends the session."""
        peer = context.peer()
        with self._session_lock:
            if self._stopping.is_set():
                raise RefusedInput(grpc.StatusCode.UNAVAILABLE, "The server is stopping.")
            session = self.session
            if starting:
                if session is not None and session.peer != peer and session.live(self.config.session_timeout):
                    raise RefusedInput(grpc.StatusCode.RESOURCE_EXHAUSTED, self._taken(session))
                self._reset_server()
                self.shutdown_event.clear()
                session = self.session = Session(peer, self.config.max_observation_rate)
            elif session is None or session.peer != peer:
                raise RefusedInput(grpc.StatusCode.FAILED_PRECONDITION,
                                   "No policy is loaded for this client: it has not started a session on this server "
                                   "(Ready, then policy instructions); a robot client that connected before this "
                                   "server started must be restarted." if session is None else self._taken(session))
            session.calls += 1
        returned = threading.Event()

        def ended() -> None:
            with self._session_lock:
                session.calls -= 1
                session.last_call = time.monotonic()
                if not returned.is_set() and self.session is session:
                    self.logger.info(f"Client {peer} went away; its session ends")
                    self.session = None
                    self._reset_server()

        if not context.add_callback(ended):
            ended()
        try:
            yield session
        finally:
            returned.set()

    def _taken(self, session: Session) -> str:
        return (f"This server is serving another client ({session.peer}, since "
                f"{time.strftime('%H:%M:%S', time.localtime(session.started))}); it serves one at a time.  Retry "
                f"once that client has stopped: its session ends when it disconnects mid-call or after "
                f"{self.config.session_timeout:g} s without a call.")

    @staticmethod
    def _loaded(session: Session) -> LoadedPolicy:
        if session.loaded is None:
            raise RefusedInput(grpc.StatusCode.FAILED_PRECONDITION,
                               "No policy is loaded for this session: send policy instructions first.")
        return session.loaded

    def _refuse(self, context, refused: Exception, what: str):
        code = refused.code if isinstance(refused, RefusedInput) else STATUS_OF[type(refused)]
        self.logger.error(f"Refused {what} from {context.peer()}: {refused}")
        context.abort(code, str(refused))

    def Ready(self, request, context):  # noqa: N802
        try:
            with self._call(context, starting=True):
                self.logger.info(f"Client {context.peer()} connected and ready")
        except RefusedInput as refused:
            self._refuse(context, refused, "a session")
        return services_pb2.Empty()

    # ---- the policy ---------------------------------------------------------------------------
    def SendPolicyInstructions(self, request, context):  # noqa: N802
        try:
            with self._call(context) as session, self._instructions_lock:
                specs, wire_format = read_policy_setup(request.data, self.config.wire_formats)
                loaded = self._load_policy(specs, context.peer())
                with self._session_lock:
                    session.loaded, session.wire_format = loaded, wire_format
        except (RefusedInput, WireError, CheckpointNotServed) as refused:
            self._refuse(context, refused, "policy instructions")
        return services_pb2.Empty()

    def _load_policy(self, specs: RemotePolicyConfig, client: str) -> LoadedPolicy:
        """Load the served checkpoint a client asks for, all of it or nothing."""
        if specs.policy_type not in SERVED_POLICIES:
            raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT, f"Policy type {specs.policy_type!r} is not served; "
                                                                 f"served types: {list(SERVED_POLICIES)}.")
        served = self.checkpoints.find(specs.pretrained_name_or_path)
        path = served.path
        if served.policy_type != specs.policy_type:
            raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                               f"The checkpoint {path} is a {served.policy_type!r} policy, not {specs.policy_type!r}.")
        check_robot_features(specs.lerobot_features)
        check_device(specs.device)
        robot_features = with_torque_column(specs.lerobot_features)
        config = PreTrainedConfig.from_pretrained(path)
        config.device = specs.device
        self.logger.info(f"Loading {specs.policy_type} from {path} on {specs.device} for {client}")
        try:
            policy = get_policy_class(specs.policy_type).from_pretrained(path, config=config)
        except Exception as error:  # weights or collaborators that do not fit: the client hears why
            raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                               f"Loading the {specs.policy_type} checkpoint {path} failed "
                               f"({type(error).__name__}: {error}).") from None
        check_robot_fits_policy(robot_features, policy.config.input_features, path)
        if getattr(policy, "ranks_with_world_model", False):
            raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                               f"The checkpoint {path} acts with action_mode=best_of_k over the world model, which "
                               f"reads the actions the robot executed; serve it with action_mode sample or mean "
                               f"(or use_world_model=false).")
        policy.to(specs.device).eval()
        device = {"device": specs.device}
        preprocessor, postprocessor = make_pre_post_processors(
            config, pretrained_path=path,
            preprocessor_overrides={"device_processor": device,
                                    "rename_observations_processor": {"rename_map": specs.rename_map}},
            postprocessor_overrides={"device_processor": device},
        )
        policy.reset()
        if self.config.seed is not None:
            set_seed(self.config.seed)
        return LoadedPolicy(policy, preprocessor, postprocessor, robot_features, specs.actions_per_chunk)

    # ---- observations and actions -------------------------------------------------------------
    def SendObservations(self, request_iterator, context):  # noqa: N802
        try:
            with self._call(context) as session:
                loaded = self._loaded(session)
                if not session.observations.take():
                    raise LimitExceeded(f"More than {self.config.max_observation_rate:g} observations a second "
                                        f"(--max_observation_rate); this one was dropped.")
                received = receive_chunks(request_iterator, self.config.max_observation_bytes, self.shutdown_event)
                if received is None:
                    raise RefusedInput(grpc.StatusCode.UNAVAILABLE, "The session ended during the upload.")
                observation = read_observation(received, self.config.wire_formats)
                policy_observation(observation.get_observation(), loaded.robot_features,
                                   loaded.policy.config.input_features)
                self._enqueue_observation(observation)
        except (RefusedInput, WireError, LimitExceeded) as refused:
            self._refuse(context, refused, "an observation")
        return services_pb2.Empty()

    def GetActions(self, request, context):  # noqa: N802
        try:
            with self._call(context) as session:
                loaded = self._loaded(session)
                start = time.perf_counter()
                try:
                    observation = self.observation_queue.get(timeout=self.config.obs_queue_timeout)
                except Empty:
                    return services_pb2.Empty()
                self.logger.info(f"Running inference for observation #{observation.get_timestep()} "
                                 f"(must_go: {observation.must_go})")
                with self._predicted_timesteps_lock:
                    self._predicted_timesteps.add(observation.get_timestep())
                try:
                    with self._inference_lock:
                        chunk = self._predict_action_chunk(observation, loaded)
                except Exception as error:  # a checked observation the policy still fails on: a bug here
                    self.logger.exception(f"Inference failed for observation #{observation.get_timestep()}")
                    raise RefusedInput(grpc.StatusCode.INTERNAL, f"Inference failed for observation "
                                       f"#{observation.get_timestep()} ({type(error).__name__}: {error}).") from None
                data = write_actions(chunk, session.wire_format)
                time.sleep(max(0.0, self.config.inference_latency - (time.perf_counter() - start)))
                return services_pb2.Actions(data=data)
        except RefusedInput as refused:
            self._refuse(context, refused, "an action request")

    def _obs_sanity_checks(self, obs: TimedObservation, previous_obs: TimedObservation) -> bool:
        """Skip only an observation whose timestep was already answered.  LeRobot's server also
        skips one within 1 (joint-space norm) of the last one it answered, which on a slow
        dual-arm task is nearly every observation: the client then empties its action queue and
        waits a round trip for every chunk (``benchmarks/bench_serve.py``)."""
        with self._predicted_timesteps_lock:
            return obs.get_timestep() not in self._predicted_timesteps

    def _predict_action_chunk(self, observation_t: TimedObservation, loaded: LoadedPolicy) -> list[TimedAction]:
        """The chunk for one observation: the policy's preprocessor, ``predict_action_chunk``
        cut to ``actions_per_chunk``, its postprocessor, timed from the observation on."""
        batch = policy_observation(observation_t.get_observation(), loaded.robot_features,
                                   loaded.policy.config.input_features)
        batch = loaded.preprocessor(batch)
        self.last_processed_obs = observation_t
        chunk = loaded.policy.predict_action_chunk(batch)
        if chunk.ndim != 3:
            chunk = chunk.unsqueeze(0)
        chunk = chunk[:, :loaded.actions_per_chunk]
        actions = torch.stack([loaded.postprocessor(chunk[:, i]) for i in range(chunk.shape[1])], dim=1)
        return self._time_action_chunk(observation_t.get_timestamp(), list(actions.squeeze(0).detach().cpu()),
                                       observation_t.get_timestep())


def start_server(config: ServeConfig) -> tuple[grpc.Server, ImaginePolicyServer]:
    """The gRPC server LeRobot's ``serve`` starts, with :class:`ImaginePolicyServer` in it, its
    checkpoints resolved, its protections in place; refuses (``ValueError``) an exposed address
    without them."""
    warning = check_exposure(config.address, tls=config.tls_cert is not None,
                             client_checked=config.tls_client_ca is not None or config.token_file is not None,
                             allow_insecure=config.allow_insecure_remote, role="server")
    interceptors = [TokenCheck(read_token(config.token_file))] if config.token_file is not None else []
    credentials = (server_credentials(config.tls_cert, config.tls_key, config.tls_client_ca)
                   if config.tls_cert is not None else None)
    policy_server = ImaginePolicyServer(config)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=SERVER_THREADS), interceptors=interceptors,
                         options=[("grpc.max_receive_message_length", config.max_message_bytes),
                                  ("grpc.max_send_message_length", config.max_message_bytes),
                                  ("grpc.so_reuseport", 0)],  # a port in use is refused, not shared
                         maximum_concurrent_rpcs=MAX_CONCURRENT_CALLS)
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(policy_server, server)
    try:
        bound = (server.add_secure_port(config.address, credentials) if credentials is not None
                 else server.add_insecure_port(config.address))
    except RuntimeError:  # gRPC's "Failed to bind"
        bound = 0
    if bound == 0:
        raise OSError(f"Cannot listen on {config.address} (in use, or not an address of this machine).")
    server.start()
    if warning is not None:
        policy_server.logger.warning(warning)
    protections = [name for name, on in (("TLS", credentials is not None),
                                         ("client certificates", config.tls_client_ca is not None),
                                         ("token", config.token_file is not None)) if on]
    policy_server.logger.info(f"PolicyServer started on {config.address} ({', '.join(protections) or 'plaintext'}); "
                              f"serving {policy_server.checkpoints}")
    return server, policy_server
