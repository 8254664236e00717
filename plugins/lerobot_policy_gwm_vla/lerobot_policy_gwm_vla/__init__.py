"""GWM-VLA as a LeRobot policy plugin (type "gwm_vla").

LeRobot imports this package by its distribution name (lerobot.utils.import_utils.register_third_party_plugins);
importing it registers the config (`--policy.type=gwm_vla`) and the processor steps `gwm_vla_inputs` / `gwm_vla_observation`. The policy class lives in
modeling_gwm_vla and is imported by LeRobot's naming rule when a policy is built.
"""

from .configuration_gwm_vla import GwmVlaConfig
from .processor_gwm_vla import GwmVlaInputsStep, GwmVlaObservationStep, make_gwm_vla_pre_post_processors

__all__ = [
    "GwmVlaConfig",
    "GwmVlaInputsStep",
    "GwmVlaObservationStep",
    "make_gwm_vla_pre_post_processors",
]
