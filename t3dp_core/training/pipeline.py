"""``t3dp train all``: stage I -> II -> III for one variant, in one run folder.

    RUN/behavior/best   stage I checkpoint (reused when present; only for the variants that align text to it)
    RUN/align_<variant>/best   stage II text checkpoint
    RUN/policy_<variant>/bundle   the deployable bundle

The experiment (:mod:`t3dp_sim.experiment`) calls the same function with its own folders: one stage I for every
seed and variant (``behavior_dir``), and ``runs/seed<k>/<variant>/{align,policy}`` (``align_dir``, ``policy_dir``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from t3dp_core.data import DemoDataset
from t3dp_core.models.condition import get_variant
from t3dp_core.training.align import AlignTrainConfig, train_align
from t3dp_core.training.behavior import BehaviorTrainConfig, train_behavior
from t3dp_core.training.loop import StageResult
from t3dp_core.training.policy import PolicyStageConfig, train_policy


class PipelineConfigError(ValueError):
    """A :class:`PipelineConfig` names an unknown variant or stage III option in ``policy_by_variant``."""


@dataclass
class PipelineConfig:
    behavior: BehaviorTrainConfig = field(default_factory=BehaviorTrainConfig)
    align: AlignTrainConfig = field(default_factory=AlignTrainConfig)
    policy: PolicyStageConfig = field(default_factory=PolicyStageConfig)
    #: Stage III options that differ for some variants: variant -> {PolicyStageConfig field: value}, applied over
    #: ``policy`` (e.g. ``{"spec": {"cond_noise": 0.0}}``: a condition that is already the exact target is not
    #: blurred). Everything else is the same for every variant.
    policy_by_variant: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from t3dp_core.config import unknown_keys
        from t3dp_core.models.variants import VARIANTS

        fields = [f.name for f in dataclasses.fields(PolicyStageConfig) if f.name not in ("variant", "seed")]
        problems = unknown_keys(self.policy_by_variant, VARIANTS, kind="variant")
        for variant, options in self.policy_by_variant.items():
            if not isinstance(options, dict):
                problems.append(f"{variant!r} must map to stage III options, got {type(options).__name__}")
            else:
                problems += [f"{variant}: {p}" for p in unknown_keys(options, fields, kind="stage III option")]
        if problems:
            raise PipelineConfigError("PipelineConfig.policy_by_variant: " + "; ".join(problems))
        for variant in self.policy_by_variant:  # each variant's stage III options are valid (PolicyStageConfig checks)
            self.policy_config(variant)

    def policy_config(self, variant: str) -> PolicyStageConfig:
        """Stage III's config for ``variant``: ``policy`` with that variant's ``policy_by_variant`` options (typed and
        checked as a YAML config is: a list for a tuple field is cast, a wrong type or range refused)."""
        from t3dp_core.config import ConfigError, config_to_dict, load_config

        options = self.policy_by_variant.get(variant)
        if not options:
            return replace(self.policy, variant=variant)
        try:
            return load_config(PolicyStageConfig, {**config_to_dict(self.policy), **options, "variant": variant})
        except ConfigError as exc:
            raise PipelineConfigError(f"PipelineConfig.policy_by_variant[{variant!r}]: {exc}") from None


def train_all(*, dataset: DemoDataset, out: str | Path, config: PipelineConfig, variant: str, seed: int | None = None,
              reuse_behavior: bool = True, resume: bool = False, progress: bool = True, behavior_dir: str | Path | None = None,
              align_dir: str | Path | None = None, policy_dir: str | Path | None = None) -> dict[str, StageResult | str]:
    """Stages I -> II -> III for ``variant`` in ``out`` (layout in the module doc; ``behavior_dir``, ``align_dir`` and
    ``policy_dir`` put a stage's folder elsewhere).

    Returns ``{"behavior" (absent when stage I was reused or not needed), "align", "policy"}``: each stage's
    :class:`~t3dp_core.training.loop.StageResult`, and ``"bundle"``: the path of the policy's bundle.

    ``resume``: each stage continues from its ``last`` checkpoint (weights, optimiser, schedule) where one exists;
    a finished stage I is reused either way (``reuse_behavior``)."""
    out = Path(out)
    b_cfg, a_cfg, p_cfg = config.behavior, replace(config.align, variant=variant), config.policy_config(variant)
    if seed is not None:
        b_cfg, a_cfg, p_cfg = replace(b_cfg, seed=seed), replace(a_cfg, seed=seed), replace(p_cfg, seed=seed)
    behavior_dir = Path(behavior_dir) if behavior_dir is not None else out / "behavior"
    align_dir = Path(align_dir) if align_dir is not None else out / f"align_{variant}"
    policy_dir = Path(policy_dir) if policy_dir is not None else out / f"policy_{variant}"
    results: dict[str, StageResult | str] = {}
    needed = get_variant(variant).needs_behavior  # none / raw / spec align nothing to it: no stage I
    if needed and not (reuse_behavior and (behavior_dir / "best" / "model.safetensors").is_file()):
        results["behavior"] = train_behavior(dataset=dataset, out=behavior_dir, config=b_cfg, resume=resume, progress=progress)
    align = train_align(dataset=dataset, behavior=behavior_dir / "best", out=align_dir, config=a_cfg, resume=resume,
                        progress=progress)
    policy = train_policy(dataset=dataset, text=align.best, out=policy_dir, config=p_cfg, resume=resume, progress=progress)
    results["align"], results["policy"] = align, policy
    results["bundle"] = str(policy_dir / "bundle")
    return results
