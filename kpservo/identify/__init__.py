"""Configuration-space identification and input-map fitting (pure JAX; paper Section II-A)."""

from kpservo.identify.configspace import (
    CONFIG_DIM,
    DEFAULT_MIN_EXPLAINED,
    DEFAULT_NOISE_FLOOR_R_RAD,
    DEFAULT_NOISE_FLOOR_T_M,
    DEFAULT_RATIO_THRESHOLD,
    ROT_SLOTS,
    TRANS_SLOTS,
    ConfigSpace,
    discover_config_space,
)
from kpservo.identify.inputmap import (
    InputMapFit,
    analytic_input_map,
    embed_input_map,
    fit_input_map,
    fit_input_map_masked,
    fit_input_map_report,
)

__all__ = [
    "CONFIG_DIM",
    "DEFAULT_MIN_EXPLAINED",
    "DEFAULT_NOISE_FLOOR_R_RAD",
    "DEFAULT_NOISE_FLOOR_T_M",
    "DEFAULT_RATIO_THRESHOLD",
    "ROT_SLOTS",
    "TRANS_SLOTS",
    "ConfigSpace",
    "InputMapFit",
    "analytic_input_map",
    "discover_config_space",
    "embed_input_map",
    "fit_input_map",
    "fit_input_map_masked",
    "fit_input_map_report",
]
