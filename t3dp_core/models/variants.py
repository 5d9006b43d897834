"""The variants' registry: what each condition uses and trains (the table in :mod:`t3dp_core.models.condition`).

Kept free of torch and transformers so the CLI can list the variant names without importing them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Variant:
    name: str
    uses_text: bool
    trains_text: bool
    local_loss: bool
    projected: bool
    #: The condition is the parsed specification (the oracle), not text.
    reads_spec: bool = False
    #: Stage II's L_global uses soft targets from the demonstrations' outcomes (``soft``; not in the paper).
    soft_targets: bool = False
    #: How the text encoder reads numerals (``TextEncoderConfig.numbers``; ``value`` for ``fine_num``, not in the
    #: paper); the variant's choice overrides the text config's.
    numbers: str = "tokens"
    #: The condition is the demonstrated outcome read out of the frozen text features by a linear map fitted in
    #: stage II (``readout``; :mod:`t3dp_core.models.readout`).
    reads_outcome: bool = False
    #: What that read-out's ridge reads (:data:`t3dp_core.models.readout.ReadoutFeatures`): the pooled tokens
    #: (``readout``) or each numeral's value with the word before it (``slots``).
    readout_features: str = "pooled"

    @property
    def reads_wording(self) -> bool:
        """Whether the variant reads an instruction's numbers in any wording that names them (``slots``), so its
        text side, not the task's template, decides which instructions it takes."""
        return self.reads_outcome and self.readout_features == "numeral_words"

    @property
    def needs_behavior(self) -> bool:
        """Whether stage II needs the stage I behaviour encoder (it aligns the text to it); only these variants
        train stage I."""
        return self.trains_text


VARIANTS: dict[str, Variant] = {
    "none": Variant("none", uses_text=False, trains_text=False, local_loss=False, projected=False),
    "raw": Variant("raw", uses_text=True, trains_text=False, local_loss=False, projected=False),
    "global": Variant("global", uses_text=True, trains_text=True, local_loss=False, projected=True),
    "fine": Variant("fine", uses_text=True, trains_text=True, local_loss=True, projected=True),
    # beyond the paper: fine whose global term pulls together instructions whose demonstrations ended near each
    # other (the text space inherits the distances between behaviours, so it can interpolate between them)
    "soft": Variant("soft", uses_text=True, trains_text=True, local_loss=True, projected=True, soft_targets=True),
    # beyond the paper: fine whose encoder reads each numeral as one placeholder token shifted by its value (after
    # xVal), so an unseen number is not an unseen token and the condition moves smoothly with it
    "fine_num": Variant("fine_num", uses_text=True, trains_text=True, local_loss=True, projected=True, numbers="value"),
    # beyond the paper: global with numerals read by value, the ablation of fine_num's local term (does the
    # token-by-segment alignment still matter once numbers are read by value?)
    "global_num": Variant("global_num", uses_text=True, trains_text=True, local_loss=False, projected=True, numbers="value"),
    # beyond the paper: raw with numerals read by value, nothing trained (the numbers' direction stays its seeded
    # initialisation): the ablation of all alignment once numbers are read by value
    "raw_num": Variant("raw_num", uses_text=True, trains_text=False, local_loss=False, projected=False, numbers="value"),
    # beyond the paper: raw_num's pooled tokens read out linearly into where the demonstrations ended (a ridge map
    # fitted in stage II), handed to the policy in the oracle's encoding; only language at run time
    "readout": Variant("readout", uses_text=True, trains_text=False, local_loss=False, projected=False, numbers="value",
                       reads_outcome=True),
    # beyond the paper: readout whose ridge reads each numeral's value with the word just before it, so the map
    # learns which word names which coordinate and reads the numbers in any order or wording that names them so;
    # it refuses instructions whose numbers other words name
    "slots": Variant("slots", uses_text=True, trains_text=False, local_loss=False, projected=False, numbers="value",
                     reads_outcome=True, readout_features="numeral_words"),
    "spec": Variant("spec", uses_text=False, trains_text=False, local_loss=False, projected=False, reads_spec=True),
}

__all__ = ["VARIANTS", "Variant"]
