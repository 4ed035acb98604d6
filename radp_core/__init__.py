"""radp_core: RA-DP's noise schedule, network, training, action-queue sampler and the DP baselines."""

from radp_core.baselines import DiffusionPolicySampler
from radp_core.encoder import PointCloudConfig, PointCloudEncoder
from radp_core.network import ConditionalUnet1D, UNetConfig
from radp_core.normalizer import MinMaxNormalizer
from radp_core.policy import Policy, PolicyConfig
from radp_core.queue import QueueSampler, StallConfig
from radp_core.samplers import (
    SAMPLERS,
    CandidatesConfig,
    SamplerConfig,
    SamplerName,
    make_sampler,
)
from radp_core.sampling import Sampler, SamplerBase, SamplerStats
from radp_core.schedule import NoiseSchedule, ScheduleConfig
from radp_core.training import SequenceDataset, TrainConfig, train

__all__ = [
    "ConditionalUnet1D", "DiffusionPolicySampler", "MinMaxNormalizer", "NoiseSchedule", "Policy",
    "PolicyConfig", "QueueSampler", "SAMPLERS", "ScheduleConfig", "SequenceDataset", "TrainConfig",
    "UNetConfig", "make_sampler", "SamplerConfig", "CandidatesConfig", "train", "Sampler", "SamplerBase",
    "SamplerName", "SamplerStats", "PointCloudConfig", "PointCloudEncoder", "StallConfig",
]
