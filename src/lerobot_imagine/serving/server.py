"""LeRobot's async-inference policy server, serving the project's policy types too (the
command line is ``lerobot-imagine serve``, :mod:`lerobot_imagine.commands.serve`).

LeRobot 0.6.1's ``lerobot.async_inference.policy_server`` refuses every policy type outside
its ``SUPPORTED_POLICIES`` and never registers plugins.  :class:`ImaginePolicyServer` is that
server (same gRPC service, same transport, same action timing, same flags) with:

- the project's types registered and served: ``imagine_rl`` (whatever its frozen base:
  ``flow_base``, π0, π0.5, SmolVLA) and ``flow_base``, besides LeRobot's own;
- the observation built as ``lerobot-eval`` builds it for the policy: LeRobot's robot client
  folds every float of the robot into ``observation.state``; the ``<joint>.effort`` values
  are split back into ``observation.torque`` (as in the recorded datasets), and only the
  policy's own inputs are passed, as float tensors with a batch dimension;
- the processors loaded from the checkpoint folder itself (a run folder resolves to its last
  ``pretrained_model``), never rebuilt from the config (huggingface/lerobot#4647 builds
  empty normalization statistics that way);
- the torch RNG seeded with ``--seed`` each time a client's policy is loaded, so a session's
  chunks are the ones ``lerobot-eval --seed`` gives for the same observations;
- every observation the client sends for a new timestep answered (LeRobot's server drops
  observations close to the last one in joint space, which starves a slow task's client);
- bad input refused with a gRPC status naming it (``INVALID_ARGUMENT``: an unknown policy
  type, a checkpoint of another robot's shape, a malformed or truncated observation;
  ``NOT_FOUND``: no such checkpoint; ``FAILED_PRECONDITION``: observations or action
  requests before a policy is loaded, e.g. from a client still connected to a server that
  restarted), before anything of the running session is touched: a refused policy leaves
  the loaded one serving, a refused observation never reaches the queue.

Like LeRobot's server it runs one session at a time: a client's ``Ready`` starts a fresh
one (empty observation queue, no remembered observation).

    lerobot-imagine serve --host=127.0.0.1 --port=8080 --fps=30
    python -m lerobot.async_inference.robot_client --robot.type=piper_sim \\
        --server_address=127.0.0.1:8080 --policy_type=imagine_rl \\
        --pretrained_name_or_path=<checkpoint> --actions_per_chunk=10
"""

import pickle  # nosec: the async-inference protocol is pickled objects, as in LeRobot
import threading
from concurrent import futures
from dataclasses import dataclass, field, fields

import grpc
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
from lerobot.transport.utils import receive_bytes_in_chunks
from lerobot.utils.constants import OBS_STR
from lerobot.utils.feature_utils import build_dataset_frame
from lerobot.utils.random_utils import set_seed

import lerobot_imagine  # noqa: F401  (registers the project's types, as plugin discovery does)
from lerobot_imagine.frozen_bases.loading import pretrained_policy_type, resolve_pretrained_path
from lerobot_imagine.recording.features import check_observation, with_torque_column

#: Policy types this server loads: LeRobot's action-chunking ones and the project's.
SERVED_POLICIES = (*SUPPORTED_POLICIES, "imagine_rl", "flow_base")

#: gRPC worker threads, as LeRobot's ``serve``.
SERVER_THREADS = 4

#: ``lerobot-eval``'s default seed, the default of ``--seed``.
EVAL_SEED = next(f.default for f in fields(EvalPipelineConfig) if f.name == "seed")


class RefusedInput(Exception):
    """A request the server refuses, with the gRPC status the client gets."""

    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(message)
        self.code = code


def unpickled(data: bytes, expected: type, what: str):
    """The object a client sent, refused unless it unpickles to an ``expected``."""
    try:
        sent = pickle.loads(data)  # nosec
    except Exception as error:
        raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                           f"{what} does not unpickle ({type(error).__name__}: {error}).") from None
    if not isinstance(sent, expected):
        raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                           f"{what} must be a {expected.__name__}, got {type(sent).__name__}.")
    return sent


def policy_observation(raw: dict, robot_features: dict[str, dict], input_features: dict) -> dict:
    """The batch (of one) a policy with ``input_features`` reads, from a raw robot observation
    as LeRobot's robot client sends it (``robot_features``: its ``observation.*`` dataset
    features, efforts already split into ``observation.torque``).  Images become float
    (1, C, H, W) in [0, 1] at the policy's size, vectors float32 (1, D), ``task`` a list of
    one string: what ``lerobot-eval`` hands the policy's preprocessor."""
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


@dataclass
class ServeConfig(PolicyServerConfig):
    """LeRobot's policy-server flags, and the seed of the chunks' randomness."""

    seed: int | None = field(default=EVAL_SEED, metadata={
        "help": "seeds torch when a client's policy is loaded (as lerobot-eval --seed); None: not seeded"})


class ImaginePolicyServer(PolicyServer):
    """LeRobot's ``PolicyServer`` serving :data:`SERVED_POLICIES` (see the module docstring)."""

    def __init__(self, config: ServeConfig):
        super().__init__(config)
        self._instructions_lock = threading.Lock()

    def _reset_server(self) -> None:
        super()._reset_server()
        self.last_processed_obs = None  # a new session never compares with the last one's

    # ---- the policy ---------------------------------------------------------------------------
    def SendPolicyInstructions(self, request, context):  # noqa: N802
        if not self.running:
            return super().SendPolicyInstructions(request, context)
        try:
            with self._instructions_lock:
                self._load_policy(request.data, context.peer())
        except RefusedInput as refused:
            self.logger.error(f"Refused policy instructions from {context.peer()}: {refused}")
            context.abort(refused.code, str(refused))
        return services_pb2.Empty()

    def _load_policy(self, data: bytes, client: str) -> None:
        """Load the policy a client asks for and swap it in only once all of it loaded."""
        specs = unpickled(data, RemotePolicyConfig, "Policy instructions")
        if specs.policy_type not in SERVED_POLICIES:
            raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                               f"Policy type {specs.policy_type!r} is not served; served types: {list(SERVED_POLICIES)}.")
        try:
            path = resolve_pretrained_path(specs.pretrained_name_or_path)
        except FileNotFoundError as error:
            raise RefusedInput(grpc.StatusCode.NOT_FOUND, str(error)) from None
        found = pretrained_policy_type(path)
        if found != specs.policy_type:
            raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                               f"The checkpoint {path} is a {found!r} policy, not {specs.policy_type!r}.")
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
        self.device, self.policy_type, self.actions_per_chunk = specs.device, specs.policy_type, specs.actions_per_chunk
        self.lerobot_features = robot_features
        self.policy, self.preprocessor, self.postprocessor = policy, preprocessor, postprocessor

    # ---- observations and actions -------------------------------------------------------------
    def SendObservations(self, request_iterator, context):  # noqa: N802
        try:
            self._require_policy()
            received = receive_bytes_in_chunks(request_iterator, None, self.shutdown_event, self.logger)
            if received is None:
                raise RefusedInput(grpc.StatusCode.INVALID_ARGUMENT,
                                   "The observation upload ended before its last chunk; nothing was queued.")
            observation = unpickled(received, TimedObservation, "An observation")
            policy_observation(observation.get_observation(), self.lerobot_features, self.policy.config.input_features)
        except RefusedInput as refused:
            self.logger.error(f"Refused an observation from {context.peer()}: {refused}")
            context.abort(refused.code, str(refused))
        self.fps_tracker.calculate_fps_metrics(observation.get_timestamp())
        self._enqueue_observation(observation)
        return services_pb2.Empty()

    def GetActions(self, request, context):  # noqa: N802
        try:
            self._require_policy()
        except RefusedInput as refused:
            context.abort(refused.code, str(refused))
        return super().GetActions(request, context)

    def _require_policy(self) -> None:
        if self.policy is None:
            raise RefusedInput(grpc.StatusCode.FAILED_PRECONDITION,
                               "No policy is loaded: send policy instructions first (a robot client that connected "
                               "before this server started must be restarted).")

    def _obs_sanity_checks(self, obs: TimedObservation, previous_obs: TimedObservation) -> bool:
        """Skip only an observation whose timestep was already answered.  LeRobot's server also
        skips one within 1 (joint-space norm) of the last one it answered, which on a slow
        dual-arm task is nearly every observation: the client then empties its action queue and
        waits a round trip for every chunk (``benchmarks/bench_serve.py``)."""
        with self._predicted_timesteps_lock:
            return obs.get_timestep() not in self._predicted_timesteps

    def _predict_action_chunk(self, observation_t: TimedObservation) -> list[TimedAction]:
        """The chunk for one observation: the policy's preprocessor, ``predict_action_chunk``
        cut to ``actions_per_chunk``, its postprocessor, timed from the observation on."""
        batch = policy_observation(observation_t.get_observation(), self.lerobot_features,
                                   self.policy.config.input_features)
        batch = self.preprocessor(batch)
        self.last_processed_obs = observation_t
        chunk = self._get_action_chunk(batch)
        actions = torch.stack([self.postprocessor(chunk[:, i]) for i in range(chunk.shape[1])], dim=1)
        return self._time_action_chunk(observation_t.get_timestamp(), list(actions.squeeze(0).detach().cpu()),
                                       observation_t.get_timestep())


def start_server(config: ServeConfig) -> tuple[grpc.Server, ImaginePolicyServer]:
    """The gRPC server LeRobot's ``serve`` starts, with :class:`ImaginePolicyServer` in it."""
    policy_server = ImaginePolicyServer(config)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=SERVER_THREADS))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(policy_server, server)
    if server.add_insecure_port(f"{config.host}:{config.port}") == 0:
        raise OSError(f"Cannot listen on {config.host}:{config.port} (in use, or not an address of this machine).")
    server.start()
    policy_server.logger.info(f"PolicyServer started on {config.host}:{config.port}")
    return server, policy_server
