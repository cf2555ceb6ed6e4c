"""The small flow-matching base policy (LeRobot policy type ``flow_base``)."""

from .configuration_flow_base import FlowBaseConfig
from .modeling_flow_base import FlowBasePolicy, ObservationPrefix
from .processor_flow_base import make_flow_base_pre_post_processors

__all__ = ["FlowBaseConfig", "FlowBasePolicy", "ObservationPrefix", "make_flow_base_pre_post_processors"]
