"""Demonstration datasets: the on-disk format, samplers over episode boundaries and the normaliser."""

from t3dp_core.data.normalizer import MinMaxNormalizer, NormalizerError
from t3dp_core.data.samplers import SequenceSampler, WindowSample, WindowSampler
from t3dp_core.data.store import DatasetError, DemoDataset, DemoWriter, Episode, EpisodeMeta

__all__ = [
    "DatasetError",
    "DemoDataset",
    "DemoWriter",
    "Episode",
    "EpisodeMeta",
    "MinMaxNormalizer",
    "NormalizerError",
    "SequenceSampler",
    "WindowSample",
    "WindowSampler",
]
