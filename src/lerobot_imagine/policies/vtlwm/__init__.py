"""VTLWM, the visual–torque latent world model (LeRobot policy type ``vtlwm``)."""

from .configuration_vtlwm import VTLWMConfig
from .modeling_vtlwm import VTLWMPolicy
from .processor_vtlwm import make_vtlwm_pre_post_processors

__all__ = ["VTLWMConfig", "VTLWMPolicy", "make_vtlwm_pre_post_processors"]
