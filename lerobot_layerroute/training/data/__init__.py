"""Training data: one LeRobot dataset or a multi-source ``--dataset.mixture`` (issues 13, 20-22).

One job per module; imports run down this list (no module imports one above it):

* :mod:`.stats`      statistics groups: merging their sources' statistics (``stats_merge``)
* :mod:`.checks`     pre-flight checks of a dataset folder (layout, statistics, files, tasks)
* :mod:`.spec`       the mixture file's schema (``MixtureConfig``) and its checks
* :mod:`.paths`      the sources' names, directories, probabilities and LeRobot metadata;
  :func:`~.paths.hub_offline`, the one reading of ``HF_HUB_OFFLINE``
* :mod:`.harmonise`  every source's features mapped onto one feature space
* :mod:`.metadata`   ``MixtureMetadata`` (``dataset.meta``): features, per-group statistics
* :mod:`.transform`  one source's frame -> a mixture frame (the dataset side of
  :mod:`lerobot_layerroute.batch_contract`)
* :mod:`.dataset`    ``MixtureDataset``: the sources end to end
* :mod:`.sampler`    seed-only, rank-sharded samplers (one dataset; a weighted mixture)
* :mod:`.loader`     the resumable loader and the resume check of a mixture's state
* :mod:`.preflight`  the data pre-flight, resume check included, before anything is built
* :mod:`.report`     the mixture's ``--dry-run`` report
* :mod:`.factory`    what the trainer calls: datasets, sampler, loader

The names below are the package's surface for the trainer, the CLI and scripts.
"""

from .dataset import MixtureDataset, build_mixture_dataset
from .factory import build_loader, build_sampler, data_seed, make_datasets
from .harmonise import Harmonised, harmonise
from .loader import SeededSamples, TrainLoader, check_resume_sources
from .metadata import MixtureMetadata, build_mixture_metadata
from .paths import hub_offline
from .preflight import check_dataset_available, check_mixture_files, check_resume_data
from .report import describe_mixture
from .sampler import MixtureSampler, SamplerPosition, ShardedEpisodeSampler
from .spec import MixtureConfig, MixtureError, MixtureFeatureError, MixtureSourceConfig, is_mixture

__all__ = [
    "Harmonised",
    "MixtureConfig",
    "MixtureDataset",
    "MixtureError",
    "MixtureFeatureError",
    "MixtureMetadata",
    "MixtureSampler",
    "MixtureSourceConfig",
    "SamplerPosition",
    "SeededSamples",
    "ShardedEpisodeSampler",
    "TrainLoader",
    "build_loader",
    "build_mixture_dataset",
    "build_mixture_metadata",
    "build_sampler",
    "check_dataset_available",
    "check_mixture_files",
    "check_resume_data",
    "check_resume_sources",
    "data_seed",
    "describe_mixture",
    "harmonise",
    "hub_offline",
    "is_mixture",
    "make_datasets",
]
