"""Pipeline configuration: one frozen dataclass per stage, nested in :class:`PipelineConfig`.

:mod:`~caelo_graph.config.sections` holds the sections, each field with its default and its rule;
:mod:`~caelo_graph.config.rules` the rule types and the one validator that reads them;
:mod:`~caelo_graph.config.loading` the YAML file and ``--set`` overrides. ``configs/default.yaml``
is the output of ``caelo-graph dump-config`` (a test keeps it current). Every value is checked at
load, so a bad value fails before any frame is processed.
"""

from caelo_graph.config.loading import (
    config_to_dict,
    config_yaml,
    dump_config,
    explicit_vertical_correction,
    load_config,
    parse_set,
)
from caelo_graph.config.rules import (
    Ordered,
    Range,
    check_device,
    check_positive_float,
    check_positive_int,
    split_hint,
    validate_config,
)
from caelo_graph.config.sections import (
    BackendConfig,
    DataConfig,
    DescriptionConfig,
    DetectionConfig,
    KeyframeConfig,
    LoopConfig,
    MatchingConfig,
    ModelConfig,
    PipelineConfig,
    ProjectionConfig,
    RegistrationConfig,
    SyntheticConfig,
)
from caelo_graph.config.train import Cae2dTraining, Cae3dTraining, TrainConfig, train_config

__all__ = [
    "BackendConfig", "Cae2dTraining", "Cae3dTraining", "DataConfig", "DescriptionConfig", "DetectionConfig",
    "KeyframeConfig", "LoopConfig", "MatchingConfig", "ModelConfig", "Ordered", "PipelineConfig",
    "ProjectionConfig", "Range", "RegistrationConfig", "SyntheticConfig", "TrainConfig", "check_device",
    "check_positive_float", "check_positive_int", "config_to_dict", "config_yaml", "dump_config",
    "explicit_vertical_correction", "load_config", "parse_set", "split_hint", "train_config", "validate_config",
]
